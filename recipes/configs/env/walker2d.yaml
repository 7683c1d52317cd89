# @package _global_
env:
  id: Walker2d-v5
  suite: gymnasium
  demos: demos/Walker2d-v5.npz
regularizer:
  coef: 10.0          # released Gym scripts
