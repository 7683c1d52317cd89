from torchrl_maad.envs.transforms._adversarial import AdversarialRewardTransform

__all__ = ["AdversarialRewardTransform"]
