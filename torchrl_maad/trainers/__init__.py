from torchrl_maad.trainers.inverse_dynamics import (
    InverseDynamicsStats,
    InverseDynamicsTrainer,
    r2_score,
)

__all__ = ["InverseDynamicsStats", "InverseDynamicsTrainer", "r2_score"]
