# @package _global_
method:
  name: maad-ail
