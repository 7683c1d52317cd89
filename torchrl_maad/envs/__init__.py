from torchrl_maad.envs.transforms import AdversarialRewardTransform

__all__ = ["AdversarialRewardTransform"]
