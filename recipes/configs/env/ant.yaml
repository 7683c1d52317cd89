# @package _global_
env:
  id: Ant-v5
  suite: gymnasium
  demos: demos/Ant-v5.npz
regularizer:
  coef: 10.0          # released Gym scripts
