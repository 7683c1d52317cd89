from torchrl_maad.trainers.evaluation import evaluate_policy, normalized_return
from torchrl_maad.trainers.imitation import (
    AdversarialParts,
    ImitationTrainer,
    PPOParts,
    RegularizerParts,
    TrainerConfig,
)
from torchrl_maad.trainers.inverse_dynamics import (
    InverseDynamicsStats,
    InverseDynamicsTrainer,
    r2_score,
)
from torchrl_maad.trainers.loop import History, OnlineTrainer, episode_stats
from torchrl_maad.trainers.methods import METHODS, Method, get_method
from torchrl_maad.trainers.offline import behavior_cloning, relabel_with_inverse_model
from torchrl_maad.trainers.sac import SACConfig, SACParts, SACTrainer

__all__ = [
    "AdversarialParts",
    "History",
    "ImitationTrainer",
    "InverseDynamicsStats",
    "InverseDynamicsTrainer",
    "METHODS",
    "OnlineTrainer",
    "Method",
    "PPOParts",
    "RegularizerParts",
    "SACConfig",
    "SACParts",
    "SACTrainer",
    "TrainerConfig",
    "behavior_cloning",
    "episode_stats",
    "evaluate_policy",
    "get_method",
    "normalized_return",
    "r2_score",
    "relabel_with_inverse_model",
]
