"""Helpers shared by the reward transforms."""
from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from torch import nn


@contextmanager
def eval_mode(module: nn.Module | None) -> Iterator[None]:
    """Eval mode for every submodule (no spectral-norm power iteration, no dropout), each
    submodule's own ``training`` flag restored afterwards; ``None`` does nothing."""
    if module is None:
        yield
        return
    modes = [(sub, sub.training) for sub in module.modules()]
    module.eval()
    try:
        yield
    finally:
        for sub, mode in modes:
            sub.training = mode
