# @package _global_
method:
  name: sac
# A Soft Actor-Critic expert on the env reward (torchrl_maad.trainers.sac.SACTrainer), for tasks
# where PPO is too slow to reach the expert targets (walker-walk, quadruped-walk, ...). It uses the
# `sac:` block of config.yaml and the shared collector.total_frames, eval, checkpoint and logger
# keys; `policy`, `ppo` and `collector.frames_per_batch/num_envs` are not read. Demos are written
# from its run directory by recipes/make_demos.py, exactly as for a PPO expert.
