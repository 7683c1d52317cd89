# @package _global_
env:
  id: HalfCheetah-v5
  suite: gymnasium
  demos: demos/HalfCheetah-v5.npz
regularizer:
  coef: 10.0          # released Gym scripts
