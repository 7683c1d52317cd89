"""Adversarial-imitation discriminators D(s, s') (GAIfO, MAAD-AIL) and D(s, a) (GAIL-BC)."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn

from torchrl_maad.modules.normalizer import RunningObservationNorm

__all__ = ["Discriminator", "DiscriminatorNet"]


def _is_action_key(key: NestedKey) -> bool:
    last = key if isinstance(key, str) else key[-1]
    return last == "action"


class DiscriminatorNet(nn.Module):
    """The plain-tensor network behind :class:`Discriminator`.

    It takes one tensor per input (``forward(*inputs)``), normalises the inputs flagged in
    ``normalize`` with the shared :class:`~torchrl_maad.modules.normalizer.RunningObservationNorm`,
    concatenates them along the last dimension and returns one logit per sample (shape ``[..., 1]``).
    The hidden ``Linear`` layers are optionally spectral-normalised; the head is a plain ``Linear``,
    as in the released MAAD code.

    Args:
        in_features (sequence of int): feature size of each input, in call order.

    Keyword Args:
        num_cells (sequence of int): hidden widths. Defaults to ``(128, 128)``.
        activation_class (type of nn.Module): hidden activation. Defaults to ``nn.LeakyReLU``.
        activation_kwargs (dict, optional): keyword arguments of the activation. Defaults to
            ``{"negative_slope": 0.1}`` for ``nn.LeakyReLU`` and ``{}`` otherwise.
        spectral_norm (bool): wrap the hidden ``Linear`` layers in
            :func:`torch.nn.utils.parametrizations.spectral_norm`. Defaults to ``True``.
        normalizer (RunningObservationNorm, optional): shared running normaliser, or ``None``
            for the identity.
        normalize (sequence of bool, optional): which inputs go through ``normalizer``.
            Defaults to all of them.
        init_gain (float): gain of the orthogonal initialisation (biases start at zero).
            Defaults to ``1.0``.
        device (torch.device, optional): where the parameters live.

    Examples:
        >>> import torch
        >>> net = DiscriminatorNet([3, 3], num_cells=(16, 16))
        >>> net(torch.randn(5, 3), torch.randn(5, 3)).shape
        torch.Size([5, 1])
    """

    def __init__(
        self,
        in_features: Sequence[int],
        *,
        num_cells: Sequence[int] = (128, 128),
        activation_class: type[nn.Module] = nn.LeakyReLU,
        activation_kwargs: dict | None = None,
        spectral_norm: bool = True,
        normalizer: RunningObservationNorm | None = None,
        normalize: Sequence[bool] | None = None,
        init_gain: float = 1.0,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        self.in_features = [int(f) for f in in_features]
        if normalize is None:
            normalize = [True] * len(self.in_features)
        if len(normalize) != len(self.in_features):
            raise ValueError(f"normalize has {len(normalize)} flags for {len(self.in_features)} inputs.")
        self.normalize = [bool(n) for n in normalize]
        if normalizer is not None:
            for size, flag in zip(self.in_features, self.normalize):
                if flag and normalizer.shape != (size,):
                    raise ValueError(
                        f"an input of size {size} is normalised with a normaliser of shape {normalizer.shape}."
                    )
        # Held by reference, not registered: the training loop owns (moves, checkpoints) the one
        # normaliser that every network shares, and functional copies of this module's state made
        # by losses must not freeze a snapshot of its statistics.
        self.__dict__["normalizer"] = normalizer
        if activation_kwargs is None:
            activation_kwargs = {"negative_slope": 0.1} if activation_class is nn.LeakyReLU else {}
        self.spectral_norm = spectral_norm

        layers: list[nn.Module] = []
        width = sum(self.in_features)
        for cells in num_cells:
            linear = self._init_linear(nn.Linear(width, cells, device=device), init_gain)
            if spectral_norm:
                linear = nn.utils.parametrizations.spectral_norm(linear)
            layers += [linear, activation_class(**activation_kwargs)]
            width = cells
        layers.append(self._init_linear(nn.Linear(width, 1, device=device), init_gain))
        self.mlp = nn.Sequential(*layers)

    @staticmethod
    def _init_linear(linear: nn.Linear, gain: float) -> nn.Linear:
        nn.init.orthogonal_(linear.weight, gain=gain)
        nn.init.zeros_(linear.bias)
        return linear

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        if len(inputs) != len(self.in_features):
            raise ValueError(f"expected {len(self.in_features)} inputs, got {len(inputs)}.")
        dtype = self.mlp[-1].weight.dtype
        features = []
        for x, flag in zip(inputs, self.normalize):
            x = x.to(dtype)
            if flag and self.normalizer is not None:
                x = self.normalizer(x)
            features.append(x)
        return self.mlp(torch.cat(features, dim=-1))

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, normalize={self.normalize}, spectral_norm={self.spectral_norm}"


class Discriminator(TensorDictModule):
    """Discriminator of adversarial imitation, as a :class:`~tensordict.nn.TensorDictModule`.

    Reads its inputs at ``in_keys`` (concatenated in that order) and writes the **logit** of
    "this sample is from the expert" at ``out_key`` (shape ``[..., 1]``). The defaults give the
    state-transition discriminator D(s, s') of GAIfO / MAAD-AIL; ``in_keys=["observation",
    "action"]`` gives the D(s, a) of GAIL-BC. Architecture defaults follow the paper (MLP[128, 128])
    and the released code (LeakyReLU(0.1), spectral-normalised hidden layers, plain linear head,
    orthogonal init; the code's Gym runs used width 100).

    The inputs are the RAW tensordict entries: observation-like inputs are standardised inside
    the network with the shared ``normalizer`` so that expert and agent data go through the same,
    current statistics.

    Args:
        in_features (int or sequence of int): feature size of each in_key. A single int is used
            for every key (e.g. ``obs_dim`` for (s, s')).

    Keyword Args:
        in_keys (sequence of NestedKey, optional): inputs. Defaults to
            ``["observation", ("next", "observation")]``.
        out_key (NestedKey): where the logit is written. Defaults to ``"d_logits"``.
        num_cells (sequence of int): hidden widths. Defaults to ``(128, 128)``.
        activation_class (type of nn.Module): hidden activation. Defaults to ``nn.LeakyReLU``
            (with ``negative_slope=0.1`` unless ``activation_kwargs`` says otherwise).
        activation_kwargs (dict, optional): keyword arguments of the activation.
        spectral_norm (bool): spectral-normalise the hidden layers. Defaults to ``True``.
        normalizer (RunningObservationNorm, optional): the shared running normaliser, ``None``
            for the identity. It is held by reference (not a registered submodule), so it is not
            part of this module's ``state_dict`` and ``.to()`` does not move it.
        normalize_keys (sequence of NestedKey, optional): the in_keys passed through
            ``normalizer``. Defaults to every in_key whose last element is not ``"action"``.
        init_gain (float): orthogonal-initialisation gain. Defaults to ``1.0``.
        device (torch.device, optional): where the parameters live.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_maad.modules.normalizer import RunningObservationNorm
        >>> norm = RunningObservationNorm(4)
        >>> disc = Discriminator(4, normalizer=norm)
        >>> td = TensorDict(
        ...     {"observation": torch.randn(8, 4), ("next", "observation"): torch.randn(8, 4)}, [8]
        ... )
        >>> disc(td)["d_logits"].shape
        torch.Size([8, 1])
        >>> gail_bc = Discriminator([4, 2], in_keys=["observation", "action"], normalizer=norm)
        >>> gail_bc.module.normalize
        [True, False]
    """

    def __init__(
        self,
        in_features: int | Sequence[int],
        *,
        in_keys: Sequence[NestedKey] | None = None,
        out_key: NestedKey = "d_logits",
        num_cells: Sequence[int] = (128, 128),
        activation_class: type[nn.Module] = nn.LeakyReLU,
        activation_kwargs: dict | None = None,
        spectral_norm: bool = True,
        normalizer: RunningObservationNorm | None = None,
        normalize_keys: Sequence[NestedKey] | None = None,
        init_gain: float = 1.0,
        device: torch.device | str | None = None,
    ) -> None:
        if in_keys is None:
            in_keys = ["observation", ("next", "observation")]
        in_keys = list(in_keys)
        if isinstance(in_features, int):
            in_features = [in_features] * len(in_keys)
        if len(in_features) != len(in_keys):
            raise ValueError(f"got {len(in_features)} feature sizes for {len(in_keys)} in_keys.")
        if normalize_keys is None:
            normalize_keys = [key for key in in_keys if not _is_action_key(key)]
        normalize_keys = [_as_tuple(key) for key in normalize_keys]
        unknown = [key for key in normalize_keys if key not in [_as_tuple(k) for k in in_keys]]
        if unknown:
            raise ValueError(f"normalize_keys {unknown} are not among the in_keys {in_keys}.")
        net = DiscriminatorNet(
            in_features,
            num_cells=num_cells,
            activation_class=activation_class,
            activation_kwargs=activation_kwargs,
            spectral_norm=spectral_norm,
            normalizer=normalizer,
            normalize=[_as_tuple(key) in normalize_keys for key in in_keys],
            init_gain=init_gain,
            device=device,
        )
        super().__init__(net, in_keys=in_keys, out_keys=[out_key])

    @property
    def normalizer(self) -> RunningObservationNorm | None:
        return self.module.normalizer


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)
