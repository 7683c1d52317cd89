# @package _global_
method:
  name: ppo
# PPO expert trainer on the env reward (standard MuJoCo PPO settings: lr 3e-4, 10 epochs).
policy:
  lr: 3.0e-4
  critic_lr: 3.0e-4
  init_std: 1.0
ppo:
  epochs: 10
