from torchrl_maad.modules.normalizer import RunningObservationNorm

__all__ = ["RunningObservationNorm"]
