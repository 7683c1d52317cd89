# @package _global_
method:
  name: tmo
collector:
  num_envs: 16      # whole-episode rewards: PPO waits for episodes to end, and with 32 envs of 64 steps
                    # the fixed 1000-step DMC episodes all end together only every 32k frames (the
                    # 5-seed check of 32 envs, benchmarks/learning_check_5seeds.md, covered maad-ail)
