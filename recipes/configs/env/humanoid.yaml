# @package _global_
env:
  id: Humanoid-v5
  suite: gymnasium
  demos: demos/Humanoid-v5.npz
regularizer:
  coef: 10.0          # released Gym scripts
