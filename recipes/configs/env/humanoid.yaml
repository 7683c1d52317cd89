# @package _global_
env:
  id: Humanoid-v5
  suite: gymnasium
  demos: demos/Humanoid-v5.npz
  # The observation is the state itself, qpos (without x, y) and qvel: 45 numbers instead of v5's
  # default 348. The other 303 (body inertias, velocities, actuator and contact forces) are functions
  # of this state; leaving them out keeps the 16 demos ~3 MB instead of ~16 MB compressed.
  kwargs:
    include_cinert_in_observation: false
    include_cvel_in_observation: false
    include_qfrc_actuator_in_observation: false
    include_cfrc_ext_in_observation: false
regularizer:
  coef: 10.0          # released Gym scripts
