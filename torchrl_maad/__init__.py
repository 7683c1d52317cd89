"""torchrl_maad: MAAD and imitation-learning-from-observation baselines as TorchRL components."""
from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("torchrl_maad")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0+unknown"
