from torchrl_maad.modules.discriminator import Discriminator, DiscriminatorNet
from torchrl_maad.modules.distributions import GaussianMixture
from torchrl_maad.modules.inverse_dynamics import InverseDynamicsModel, MixtureDensityNetwork
from torchrl_maad.modules.normalizer import RunningObservationNorm
from torchrl_maad.modules.policies import (
    NormalizedInput,
    make_gaussian_actor,
    make_mlp,
    make_value_network,
)
from torchrl_maad.modules.sac import QValueNet, make_q_network, make_tanh_gaussian_actor

__all__ = [
    "Discriminator",
    "DiscriminatorNet",
    "GaussianMixture",
    "InverseDynamicsModel",
    "MixtureDensityNetwork",
    "NormalizedInput",
    "QValueNet",
    "RunningObservationNorm",
    "make_gaussian_actor",
    "make_mlp",
    "make_q_network",
    "make_tanh_gaussian_actor",
    "make_value_network",
]
