# @package _global_
method:
  name: ppo
collector:
  num_envs: 8       # every expert in demos/ was trained with 8 envs
# The PPO expert trainer uses the shared PPO settings of config.yaml (the paper's table: lr 1e-4,
# 9 epochs, clip 0.2, minibatch 64, rollout 2048, initial std 0.5): every expert in demos/ was
# trained with exactly these.
