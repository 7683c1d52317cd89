from torchrl_maad.envs.make import (
    PAPER_ENVS,
    VECTORIZATION_MODES,
    ActionBoundsClip,
    EnvInfo,
    dmc_observation_keys,
    make_env,
    make_env_fn,
    suite_of,
)
from torchrl_maad.envs.transforms import (
    AdversarialRewardTransform,
    EpisodeRewardTransform,
    OptimalTransportRewardTransform,
    TrajectoryMatchingRewardTransform,
)

__all__ = [
    "PAPER_ENVS",
    "VECTORIZATION_MODES",
    "ActionBoundsClip",
    "AdversarialRewardTransform",
    "EnvInfo",
    "EpisodeRewardTransform",
    "OptimalTransportRewardTransform",
    "TrajectoryMatchingRewardTransform",
    "dmc_observation_keys",
    "make_env",
    "make_env_fn",
    "suite_of",
]
