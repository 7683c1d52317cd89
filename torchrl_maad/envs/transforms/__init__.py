from torchrl_maad.envs.transforms._adversarial import AdversarialRewardTransform
from torchrl_maad.envs.transforms._episodes import EpisodeRewardTransform
from torchrl_maad.envs.transforms._optimal_transport import OptimalTransportRewardTransform
from torchrl_maad.envs.transforms._trajectory_matching import TrajectoryMatchingRewardTransform

__all__ = [
    "AdversarialRewardTransform",
    "EpisodeRewardTransform",
    "OptimalTransportRewardTransform",
    "TrajectoryMatchingRewardTransform",
]
