# @package _global_
method:
  name: bco
