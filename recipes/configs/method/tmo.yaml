# @package _global_
method:
  name: tmo
