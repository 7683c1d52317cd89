from torchrl_maad.modules.distributions import GaussianMixture
from torchrl_maad.modules.inverse_dynamics import InverseDynamicsModel, MixtureDensityNetwork
from torchrl_maad.modules.normalizer import RunningObservationNorm

__all__ = [
    "GaussianMixture",
    "InverseDynamicsModel",
    "MixtureDensityNetwork",
    "RunningObservationNorm",
]
