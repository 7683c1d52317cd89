# @package _global_
env:
  id: Hopper-v5
  suite: gymnasium
  demos: demos/Hopper-v5.npz
regularizer:
  coef: 10.0          # released Gym scripts
