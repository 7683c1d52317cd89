# @package _global_
method:
  name: bc
