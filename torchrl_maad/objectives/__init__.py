from torchrl_maad.objectives.inverse_dynamics import InverseDynamicsLoss
from torchrl_maad.objectives.kl_inverse_model import KLToInverseModelLoss

__all__ = ["InverseDynamicsLoss", "KLToInverseModelLoss"]
