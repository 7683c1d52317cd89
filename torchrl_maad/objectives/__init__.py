from torchrl_maad.objectives.adversarial import AdversarialDiscriminatorLoss, bernoulli_entropy_from_logits
from torchrl_maad.objectives.inverse_dynamics import InverseDynamicsLoss
from torchrl_maad.objectives.kl_inverse_model import KLToInverseModelLoss
from torchrl_maad.objectives.lean_ppo import LeanClipPPOLoss

__all__ = [
    "AdversarialDiscriminatorLoss",
    "bernoulli_entropy_from_logits",
    "InverseDynamicsLoss",
    "KLToInverseModelLoss",
    "LeanClipPPOLoss",
]
