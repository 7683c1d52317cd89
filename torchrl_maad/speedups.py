"""Opt-in, behaviour-preserving speed-ups for the TorchRL 0.14 / tensordict 0.14 stack.

``tensordict.TensorDictBase.from_any`` runs ``importlib.util.find_spec("pandas")`` (a file-system
search) on every call that gets a plain tensor, and every ``TensorDictModule`` output goes through
it: about 10 % of a MAAD iteration on a CPU. :func:`enable` short-cuts plain tensors, which that
function returns unchanged anyway (a tensor is never a DataFrame). Recipes call it; library code
does not.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

_original_from_any = None


def enable() -> None:
    """Install the short-cut (idempotent)."""
    global _original_from_any
    if _original_from_any is not None:
        return
    _original_from_any = TensorDictBase.__dict__["from_any"].__func__

    def from_any(cls, obj, **kwargs):
        if type(obj) is torch.Tensor or type(obj) is torch.nn.Parameter:
            return obj
        return _original_from_any(cls, obj, **kwargs)

    TensorDictBase.from_any = classmethod(from_any)


def disable() -> None:
    """Restore tensordict's own ``from_any``."""
    global _original_from_any
    if _original_from_any is None:
        return
    TensorDictBase.from_any = classmethod(_original_from_any)
    _original_from_any = None
