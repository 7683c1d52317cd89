"""One running observation normaliser shared by policy, value, discriminator and IDM."""
from __future__ import annotations

import torch
from torch import nn


class RunningObservationNorm(nn.Module):
    """Running mean / std of observations, applied as ``clamp((x - mean) / std, -clip, clip)``.

    MAAD standardises every network input (policy, value, discriminator, inverse dynamics model) and
    the expert states with *one* set of statistics. Create one instance in the training loop, hand
    the same object to every module that reads states, and call :meth:`update` on agent batches
    only. Change the statistics only through :meth:`update` or ``load_state_dict`` (the cast
    copies used by :meth:`forward` are refreshed then). The statistics are merged exactly (Chan et al.'s parallel variance) in float64, so the
    result does not depend on how the data was split into batches.

    Args:
        shape (int or tuple of int): shape of one observation.

    Keyword Args:
        std_min (float): floor on the standard deviation. Defaults to ``0.1``, the released MAAD
            code's value: dimensions that barely move are not blown up.
        clip (float): normalised values are clamped to ``[-clip, clip]``. Defaults to ``5.0``.
        device (torch.device, optional): where the statistics live.

    Examples:
        >>> import torch
        >>> norm = RunningObservationNorm(3)
        >>> norm.update(torch.randn(1000, 3) * 4 + 2)
        >>> y = norm(torch.randn(10, 3))
        >>> y.shape, bool(y.abs().max() <= 5)
        (torch.Size([10, 3]), True)
    """

    def __init__(
        self,
        shape: int | tuple[int, ...],
        *,
        std_min: float = 0.1,
        clip: float = 5.0,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        shape = (shape,) if isinstance(shape, int) else tuple(shape)
        if std_min <= 0 or clip <= 0:
            raise ValueError(f"std_min and clip must be positive, got {std_min=} and {clip=}.")
        self.shape = shape
        self.std_min = float(std_min)
        self.clip = float(clip)
        self.register_buffer("count", torch.zeros((), dtype=torch.float64, device=device))
        self.register_buffer("mean", torch.zeros(shape, dtype=torch.float64, device=device))
        self.register_buffer("m2", torch.zeros(shape, dtype=torch.float64, device=device))
        self._cache: tuple | None = None  # (dtype, device, loc, scale), dropped when stats change

    @property
    def loc(self) -> torch.Tensor:
        return self.mean

    @property
    def scale(self) -> torch.Tensor:
        if self.count < 2:
            return torch.ones_like(self.mean)
        return (self.m2 / self.count).sqrt().clamp_min(self.std_min)

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Merge a batch of observations (any leading dims) into the statistics."""
        if x.shape[-len(self.shape) :] != torch.Size(self.shape):
            raise ValueError(f"expected observations of shape (..., {self.shape}), got {tuple(x.shape)}.")
        x = x.reshape(-1, *self.shape).to(self.mean.device, torch.float64)
        n = x.shape[0]
        if n == 0:
            return
        batch_mean = x.mean(0)
        batch_m2 = ((x - batch_mean) ** 2).sum(0)
        total = self.count + n
        delta = batch_mean - self.mean
        self.mean += delta * (n / total)
        self.m2 += batch_m2 + delta**2 * (self.count * n / total)
        self.count.copy_(total)
        self._cache = None

    def _load_from_state_dict(self, *args, **kwargs):
        self._cache = None
        super()._load_from_state_dict(*args, **kwargs)

    def _apply(self, fn, recurse=True):
        self._cache = None
        return super()._apply(fn, recurse)

    def _loc_scale(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # Every network normalises its inputs at every call; the statistics only change in
        # update() / load_state_dict() / .to(), so their cast copies are kept until then.
        cache = self._cache
        if cache is None or cache[0] != like.dtype or cache[1] != like.device:
            loc = self.loc.to(like.device, like.dtype)
            scale = self.scale.to(like.device, like.dtype)
            cache = self._cache = (like.dtype, like.device, loc, scale)
        return cache[2], cache[3]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        loc, scale = self._loc_scale(x)
        return ((x - loc) / scale).clamp(-self.clip, self.clip)

    def extra_repr(self) -> str:
        return f"shape={self.shape}, std_min={self.std_min}, clip={self.clip}"
