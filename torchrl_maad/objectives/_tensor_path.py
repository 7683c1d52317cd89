"""Evaluate a two-stage probabilistic actor on tensors, without intermediate TensorDicts."""
from __future__ import annotations

import torch
from tensordict.nn import ProbabilisticTensorDictModule, ProbabilisticTensorDictSequential, TensorDictModule
from tensordict.utils import NestedKey
from torch import distributions as D
from torchrl.modules import IndependentNormal


def two_stage_actor(module) -> tuple[TensorDictModule, ProbabilisticTensorDictModule] | None:
    """The (parameter module, distribution module) pair of a two-stage probabilistic actor.

    Such an actor (a ``TensorDictModule`` writing the distribution's parameters, then the
    distribution) can be evaluated on tensors, without building intermediate TensorDicts.
    Returns ``None`` for any other structure.
    """
    if not isinstance(module, ProbabilisticTensorDictSequential) or len(module.module) != 2:
        return None
    first, last = module.module
    if type(first) is not TensorDictModule or not isinstance(last, ProbabilisticTensorDictModule):
        return None
    if not set(last.in_keys) <= set(first.out_keys) or len(first.in_keys) != 1:
        return None
    return first, last


def build_distribution(module: ProbabilisticTensorDictModule, lookup) -> D.Distribution:
    """``module``'s distribution from its parameters, read with ``lookup(key)``."""
    kwargs = {
        (name[-1] if isinstance(name, tuple) else name): lookup(key)
        for name, key in zip(module.dist_keys, module.in_keys)
    }
    return module.distribution_class(**kwargs, **module.distribution_kwargs)


def diagonal_normal_keys(module: ProbabilisticTensorDictModule) -> tuple[NestedKey, NestedKey] | None:
    """The (loc, scale) input keys of a plain ``IndependentNormal`` distribution module, else ``None``."""
    kwargs = module.distribution_kwargs
    if module.distribution_class is not IndependentNormal or set(kwargs) - {"upscale", "tanh_loc"}:
        return None
    if kwargs.get("tanh_loc", False):  # upscale only matters with tanh_loc
        return None
    keys = dict(zip(module.dist_keys, module.in_keys))
    if set(keys) != {"loc", "scale"}:
        return None
    return keys["loc"], keys["scale"]


def diagonal_normal_params(
    params: TensorDictModule, keys: tuple[NestedKey, NestedKey], observation: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(loc, scale)`` written by a two-stage actor's parameter module, on a plain tensor."""
    out = params.module(observation)
    values = dict(zip(params.out_keys, out if isinstance(out, tuple) else (out,)))
    return values[keys[0]], values[keys[1]]
