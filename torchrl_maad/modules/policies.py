"""Gaussian policy and value network of MAAD's PPO, reading the shared observation normaliser.

The policy is the paper's: an MLP gives the mean of a diagonal Gaussian whose log-std is a
learnable, state-independent vector, with **no tanh squashing**, so the closed-form KL to the
inverse dynamics model's Gaussian works. Actions are clipped by the env only
(:func:`torchrl_maad.envs.make.make_env` with ``clip_actions=True``), so the rollout stores the
unclipped sample that ``action_log_prob`` belongs to.

Both networks standardise their input with the ONE
:class:`~torchrl_maad.modules.normalizer.RunningObservationNorm` of the training loop, held by
reference through :class:`NormalizedInput` (not registered: it is in no ``state_dict`` and
``.to()`` does not move it, the training loop owns it).
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.utils import ExplorationType
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator

from torchrl_maad.modules.normalizer import RunningObservationNorm

__all__ = ["NormalizedInput", "make_gaussian_actor", "make_mlp", "make_value_network"]


def _orthogonal_(linear: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(linear.weight, gain=gain)
    nn.init.zeros_(linear.bias)
    return linear


def make_mlp(
    in_features: int,
    out_features: int,
    *,
    num_cells: Sequence[int] = (128, 128),
    activation_class: type[nn.Module] = nn.Tanh,
    layer_norm: bool = False,
    init_gain: float = 1.0,
    head_gain: float | None = None,
    device: torch.device | str | None = None,
) -> nn.Sequential:
    """The paper's MLP: hidden ``Linear [-> LayerNorm] -> activation`` blocks, then a linear head.

    With ``layer_norm=True`` each hidden block is ``Linear -> LayerNorm -> activation``, the
    released MAAD code's ordering. Weights are orthogonally initialised, biases start at zero.

    Args:
        in_features: input size.
        out_features: output size.

    Keyword Args:
        num_cells: hidden widths. Defaults to ``(128, 128)`` (the paper's 2 layers of 128).
        activation_class: hidden activation. Defaults to ``nn.Tanh``.
        layer_norm: insert a ``LayerNorm`` after each hidden ``Linear``. Defaults to ``False``.
        init_gain: orthogonal-init gain of the hidden layers. Defaults to ``1.0``.
        head_gain: orthogonal-init gain of the head. Defaults to ``init_gain``.
        device: where the parameters live.

    Returns:
        An ``nn.Sequential``; element 0 is the first ``Linear``.

    Examples:
        >>> import torch
        >>> mlp = make_mlp(11, 3, layer_norm=True)
        >>> [type(m).__name__ for m in mlp][:3]
        ['Linear', 'LayerNorm', 'Tanh']
        >>> mlp(torch.randn(5, 11)).shape
        torch.Size([5, 3])
    """
    head_gain = init_gain if head_gain is None else head_gain
    layers: list[nn.Module] = []
    width = in_features
    for cells in num_cells:
        layers.append(_orthogonal_(nn.Linear(width, cells, device=device), init_gain))
        if layer_norm:
            layers.append(nn.LayerNorm(cells, device=device))
        layers.append(activation_class())
        width = cells
    layers.append(_orthogonal_(nn.Linear(width, out_features, device=device), head_gain))
    return nn.Sequential(*layers)


class NormalizedInput(nn.Module):
    """Apply the shared observation normaliser, held by reference, before ``module``.

    Args:
        module: the wrapped network.
        normalizer: the shared running normaliser, or ``None`` for the identity. It is NOT a
            registered submodule (no ``state_dict`` entry, not moved by ``.to()``), so every
            network wrapping the same object reads the same live statistics and TorchRL's
            functional parameter copies never freeze a snapshot of them.

    Examples:
        >>> import torch
        >>> norm = RunningObservationNorm(2)
        >>> net = NormalizedInput(nn.Identity(), norm)
        >>> norm.update(torch.tensor([[0.0, 0.0], [2.0, 4.0]]))
        >>> net(torch.tensor([[1.0, 2.0]]))
        tensor([[0., 0.]])
        >>> list(net.state_dict())
        []
    """

    def __init__(self, module: nn.Module, normalizer: RunningObservationNorm | None = None) -> None:
        super().__init__()
        self.module = module
        self.__dict__["normalizer"] = normalizer

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.normalizer is not None:
            x = self.normalizer(x)
        return self.module(x)


def _check_normalizer(normalizer: RunningObservationNorm | None, observation_dim: int) -> None:
    if normalizer is not None and normalizer.shape != (observation_dim,):
        raise ValueError(
            f"normalizer has shape {normalizer.shape}, expected ({observation_dim},) for the observations."
        )


def make_gaussian_actor(
    observation_dim: int,
    action_dim: int,
    *,
    num_cells: Sequence[int] = (128, 128),
    activation_class: type[nn.Module] = nn.Tanh,
    layer_norm: bool = False,
    init_std: float = 0.5,
    std_min: float = 1e-4,
    init_gain: float = 1.0,
    head_gain: float = 0.01,
    normalizer: RunningObservationNorm | None = None,
    observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
    spec=None,
    device: torch.device | str | None = None,
) -> ProbabilisticActor:
    """MAAD's Gaussian policy: MLP mean, state-independent learnable std, no tanh.

    The actor reads ``observation_key``, writes ``"loc"``, ``"scale"``, the sample at
    ``action_key`` and its log-probability at ``"action_log_prob"`` (``return_log_prob=True``).
    The distribution is :class:`~torchrl.modules.IndependentNormal` (a diagonal Gaussian with
    analytic entropy and closed-form KL). The default interaction type is RANDOM (sampling), as
    in the paper's rollouts and evaluations; use ``set_exploration_type(ExplorationType.DETERMINISTIC)``
    for the mean.

    The std is ``exp(log_std)`` (floored at ``std_min``) with ``log_std`` initialised to
    ``log(init_std)``. The default ``init_std=0.5`` explores enough for PPO from scratch on
    ``[-1, 1]`` action boxes without saturating the env's clipping; the released MAAD code used
    ``0.01`` (pass ``init_std=0.01`` for parity), sota TorchRL PPO uses ``1.0``.

    Args:
        observation_dim: observation size.
        action_dim: action size.

    Keyword Args:
        num_cells: hidden widths of the mean MLP. Defaults to ``(128, 128)``.
        activation_class: hidden activation. Defaults to ``nn.Tanh``.
        layer_norm: ``Linear -> LayerNorm -> activation`` blocks. Defaults to ``False``.
        init_std: initial standard deviation (same for every dimension). Defaults to ``0.5``.
        std_min: floor on the standard deviation. Defaults to ``1e-4``.
        init_gain: orthogonal-init gain of the hidden layers. Defaults to ``1.0``.
        head_gain: orthogonal-init gain of the mean head; the small default ``0.01`` starts
            the mean near zero. Defaults to ``0.01``.
        normalizer: the shared running normaliser, held by reference, or ``None``.
        observation_key: input entry. Defaults to ``"observation"``.
        action_key: output entry of the sample. Defaults to ``"action"``.
        spec: optional action spec, stored on the actor (it does not clip samples).
        device: where the parameters live.

    Returns:
        A :class:`~torchrl.modules.ProbabilisticActor`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = make_gaussian_actor(11, 3)
        >>> td = actor(TensorDict({"observation": torch.randn(4, 11)}, [4]))
        >>> td["action"].shape, td["action_log_prob"].shape
        (torch.Size([4, 3]), torch.Size([4]))
        >>> round(td["scale"][0, 0].item(), 4)
        0.5
    """
    if init_std <= 0 or std_min <= 0:
        raise ValueError(f"init_std and std_min must be positive, got {init_std=} and {std_min=}.")
    if init_std < std_min:
        raise ValueError(f"init_std={init_std} is below std_min={std_min}.")
    _check_normalizer(normalizer, observation_dim)
    mlp = make_mlp(
        observation_dim,
        action_dim,
        num_cells=num_cells,
        activation_class=activation_class,
        layer_norm=layer_norm,
        init_gain=init_gain,
        head_gain=head_gain,
        device=device,
    )
    scale = AddStateIndependentNormalScale(
        action_dim, scale_mapping="exp", scale_lb=std_min, init_value=math.log(init_std), device=device
    )
    net = nn.Sequential(NormalizedInput(mlp, normalizer), scale)
    module = TensorDictModule(net, in_keys=[observation_key], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        out_keys=[action_key],
        spec=spec,
        distribution_class=IndependentNormal,
        return_log_prob=True,
        default_interaction_type=ExplorationType.RANDOM,
    )


def make_value_network(
    observation_dim: int,
    *,
    num_cells: Sequence[int] = (128, 128),
    activation_class: type[nn.Module] = nn.Tanh,
    layer_norm: bool = False,
    init_gain: float = 1.0,
    head_gain: float = 1.0,
    normalizer: RunningObservationNorm | None = None,
    observation_key: NestedKey = "observation",
    device: torch.device | str | None = None,
) -> ValueOperator:
    """State-value network V(s), writing ``"state_value"`` (shape ``[..., 1]``).

    Args:
        observation_dim: observation size.

    Keyword Args:
        num_cells: hidden widths. Defaults to ``(128, 128)``.
        activation_class: hidden activation. Defaults to ``nn.Tanh``.
        layer_norm: ``Linear -> LayerNorm -> activation`` blocks. Defaults to ``False``.
        init_gain: orthogonal-init gain of the hidden layers. Defaults to ``1.0``.
        head_gain: orthogonal-init gain of the head. Defaults to ``1.0``.
        normalizer: the shared running normaliser, held by reference, or ``None``.
        observation_key: input entry. Defaults to ``"observation"``.
        device: where the parameters live.

    Returns:
        A :class:`~torchrl.modules.ValueOperator`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> value = make_value_network(11)
        >>> value(TensorDict({"observation": torch.randn(4, 11)}, [4]))["state_value"].shape
        torch.Size([4, 1])
    """
    _check_normalizer(normalizer, observation_dim)
    mlp = make_mlp(
        observation_dim,
        1,
        num_cells=num_cells,
        activation_class=activation_class,
        layer_norm=layer_norm,
        init_gain=init_gain,
        head_gain=head_gain,
        device=device,
    )
    return ValueOperator(NormalizedInput(mlp, normalizer), in_keys=[observation_key])
