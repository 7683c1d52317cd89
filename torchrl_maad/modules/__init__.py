from torchrl_maad.modules.discriminator import Discriminator, DiscriminatorNet
from torchrl_maad.modules.distributions import GaussianMixture
from torchrl_maad.modules.inverse_dynamics import InverseDynamicsModel, MixtureDensityNetwork
from torchrl_maad.modules.normalizer import RunningObservationNorm

__all__ = [
    "Discriminator",
    "DiscriminatorNet",
    "GaussianMixture",
    "InverseDynamicsModel",
    "MixtureDensityNetwork",
    "RunningObservationNorm",
]
