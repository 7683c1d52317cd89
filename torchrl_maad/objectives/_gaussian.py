"""Closed forms of the diagonal Gaussian (``IndependentNormal``) on tensors, for the tensor paths."""
from __future__ import annotations

import math

import torch

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def diagonal_normal_log_prob(value: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """``IndependentNormal(loc, scale).log_prob(value)`` without building the distribution."""
    return (-((value - loc) ** 2) / (2 * scale.pow(2)) - scale.log() - _HALF_LOG_2PI).sum(-1)


def diagonal_normal_entropy(scale: torch.Tensor) -> torch.Tensor:
    """``IndependentNormal(loc, scale).entropy()``."""
    return (0.5 + _HALF_LOG_2PI + scale.log()).sum(-1)


def diagonal_normal_kl(
    p_loc: torch.Tensor, p_scale: torch.Tensor, q_loc: torch.Tensor, q_scale: torch.Tensor
) -> torch.Tensor:
    """``kl_divergence(IndependentNormal(p_loc, p_scale), IndependentNormal(q_loc, q_scale))``."""
    var_ratio = (p_scale / q_scale).pow(2)
    mean_term = ((p_loc - q_loc) / q_scale).pow(2)
    return (0.5 * (var_ratio + mean_term - 1 - var_ratio.log())).sum(-1)
