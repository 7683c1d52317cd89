# @package _global_
method:
  name: oto
