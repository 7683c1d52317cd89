# @package _global_
method:
  name: gail-bc
bc:
  loss: l2            # the released GAIL-BC: squared error to the true expert actions
