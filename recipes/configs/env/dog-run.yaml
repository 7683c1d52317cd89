# @package _global_
env:
  id: dog-run
  suite: dm_control
  demos: demos/dog-run.npz
regularizer:
  coef: 1.0           # released DMC scripts
policy:
  num_cells: [256, 256]
trajectory:
  auto_scale: 100.0   # released DMC TM/OT: scale set once so the first episodes' return has magnitude 100
