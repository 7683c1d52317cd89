# The README's main job: MAAD-AIL on InvertedPendulum-v5 with the demos shipped in demos/,
# a few minutes on a 2-core CPU; prints the final normalised return, writes learning_curve.png.
defaults:
  - config
  - override method: maad-ail
  - override env: inverted-pendulum
  - _self_

experiment: quickstart_${method.name}_${env.id}_s${seed}
collector:
  total_frames: 61_440
  frames_per_batch: 2048
  num_envs: 8                 # as measured in the README
eval:
  every_frames: 10_240
  episodes: 10
  final_episodes: 50
checkpoint:
  every_frames: 20_480
logger:
  backend: csv
