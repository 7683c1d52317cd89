# @package _global_
method:
  name: gaifo
