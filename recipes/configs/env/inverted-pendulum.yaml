# @package _global_
env:
  id: InvertedPendulum-v5
  suite: gymnasium
  demos: demos/InvertedPendulum-v5.npz
regularizer:
  coef: 10.0          # released Gym scripts
