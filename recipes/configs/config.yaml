# Shared defaults of every recipe: pick a method and an env, override anything from the command line:
#   python recipes/train.py method=maad-ail env=hopper seed=1 collector.total_frames=2_000_000
# Values marked (paper) come from the paper's hyper-parameter table (appendix).
defaults:
  - _self_            # first: the method and env files below override these shared values
  - method: maad-ail
  - env: hopper

seed: 0
device: cpu            # cpu | cuda: the learner (networks, losses, Sinkhorn) on the GPU, MuJoCo on the CPU
resume: null           # path to a run directory or checkpoint.pt to continue
init_policy: null      # an exported PPO expert (demos/<env>.expert.pt) to start policy + normaliser from
output_dir: null       # null: Hydra's run directory (outputs/<experiment>/<date>)
demos: ${env.demos}    # expert demo file (torchrl_maad.data format); unused by `ppo`

env:                   # the env file (env/<name>.yaml) sets id, suite and demos
  kwargs: {}           # more make_env arguments (gymnasium.make / DMControlEnv), e.g. env/humanoid.yaml's;
                       # add one from the command line with +env.kwargs.<name>=<value>
experiment: ${method.name}_${env.id}_s${seed}
progress: true
speedups: true         # torchrl_maad.speedups: skip a per-call file-system search in tensordict
compile: true          # torch.compile PPO's minibatch objective (+ KL-to-IDM): same math, ~25% faster
                       # updates after ~10 s of compilation; needs a C++ compiler (falls back to eager)
num_threads: 1         # torch intra-op threads (small MLPs: 1 is fastest, and runs can share cores)

collector:
  total_frames: 1_000_000     # env interactions, all envs together
  frames_per_batch: 2048      # rollout length (paper)
  num_envs: 32                # envs stepped together (64 steps each per rollout): collection is ~10% faster
                              # than 16, ~40% faster than 8, and learning matched 16 in 5 seeds (benchmarks/)

policy:
  num_cells: [128, 128]       # (paper: {[128,128], [256,256]})
  activation: tanh            # (paper)
  layer_norm: false
  init_std: 0.5
  lr: 1.0e-4                  # (paper)
  critic_lr: 1.0e-4

ppo:
  epochs: 9                   # "pi updates" (paper: {3, 6, 9})
  minibatch_size: 64          # (paper)
  clip_epsilon: 0.2           # (paper: {0.1, 0.2})
  gamma: 0.99                 # (paper)
  gae_lambda: 0.95            # (paper)
  critic_coeff: 0.5
  entropy_coeff: 0.0          # (paper: GAIL lambda_entropy 0)
  max_grad_norm: 0.5          # (paper)
  anneal_lr: true
  standardize_advantage: true
  recompute_advantage: true   # GAE before every epoch; false: once per rollout (the released code)
  clip_value: null            # e.g. 0.2 for the released code's value clipping

sac:                          # method=sac only: an off-policy expert on the env reward (TorchRL sota SAC)
  num_envs: 4                 # envs stepped together by the collector
  frames_per_batch: 1000      # env frames per collector batch, all envs together
  init_random_frames: 10_000  # uniform random actions first; no gradient step before the buffer holds these
  buffer_size: 1_000_000      # replay capacity (FIFO); not checkpointed, refilled on resume
  batch_size: 256
  updates_per_batch: null     # gradient steps per batch; null: one per collected frame (UTD 1)
  lr: 3.0e-4                  # Adam, for the actor, the Q nets and alpha
  tau: 0.005                  # SoftUpdate of the target Q nets
  gamma: 0.99
  num_cells: [256, 256]       # actor and Q nets (ReLU MLPs)
  alpha_init: 1.0             # initial entropy coefficient (tuned to the target entropy -|A|)
  loss_function: l2           # Q regression loss: l2 | smooth_l1 | l1
  scale_lb: 0.1               # floor on the actor's std (TanhNormal before squashing)

idm:
  num_components: 1           # K (paper)
  num_cells: [128]            # (paper)
  std_mode: state_independent # | state_dependent | fixed (released scripts: fixed 0.01)
  init_std: 1.0
  lr: 1.0e-4                  # (paper)
  capacity: 100_000           # (paper)
  batch_size: 64
  patience: 10
  max_steps: 10_000
  loss_type: nll              # | mse (released scripts)

regularizer:
  coef: 10.0                  # lambda_reg (paper: {1, 10}); the env file sets the suite's value
  weight: policy_variance     # | none (the paper's plain KL); see README
  direction: forward          # | reverse
  num_samples: 1              # Monte-Carlo samples when no closed form exists
  batch_size: 256             # expert transitions per PPO minibatch (null: the whole set, as released)

discriminator:
  num_cells: [128, 128]       # (paper)
  lr: 1.0e-4                  # (paper)
  epochs: 1                   # D updates per iteration (paper)
  batch_size: 64
  spectral_norm: true
  entropy_coeff: 0.001
  gp_lambda: 10.0             # (paper)
  gradient_penalty: wgan-gp   # | r1 | null
  subsample: 20               # expert subsampling rate for AIL (paper)

trajectory:
  scale: 20.0                 # (paper's OT scale; also used for TM). The released Gym OT used 200
  auto_scale: null            # ROT-style: a target |episode return| set from the first batch
  metric: cosine              # OT cost (paper); TM is always the euclidean distance
  features: normalized        # normalized | raw
  sinkhorn_reg: 0.01          # (paper)
  sinkhorn_iters: 100         # (paper)

bc:
  epochs: 200                 # (paper)
  batch_size: 64
  lr: 1.0e-3
  patience: 10
  loss: nll                   # nll | l2
  coef: 1.0                   # GAIL-BC's lambda_reg on the BC term

bco:
  frames: 50_000              # agent interactions used to train the IDM, per iteration
  iterations: 2

eval:
  every_frames: 50_000
  episodes: 10
  num_envs: 10                # eval episodes run side by side in one vectorised env
  final_episodes: 50
  max_steps: 1000

checkpoint:
  every_frames: 100_000

logger:
  backend: wandb              # wandb | csv | tensorboard | none
  project: torchrl_maad
  mode: offline               # W&B never needs the network; `wandb sync <run dir>/wandb/...` later
  group: null

hydra:
  run:
    dir: outputs/${experiment}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.override_dirname}
  job:
    chdir: false
