"""Soft Actor-Critic networks: a tanh-squashed Gaussian actor and Q(s, a) critics.

These are the networks of the SAC *expert* trainer (:class:`~torchrl_maad.trainers.sac.SACTrainer`),
built like TorchRL's ``sota-implementations/sac``: ReLU MLPs of 2 x 256, a state-dependent std
(:class:`~tensordict.nn.NormalParamExtractor` with a biased softplus) and a
:class:`~torchrl.modules.TanhNormal` bounded by the action spec. They read the raw
``"observation"`` (no normaliser: SAC does not need one).

MAAD's own policy (:func:`~torchrl_maad.modules.policies.make_gaussian_actor`, no tanh) is left
untouched: a SAC expert is only used to write demos.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.utils import ExplorationType
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator

__all__ = ["QValueNet", "make_q_network", "make_tanh_gaussian_actor"]


def make_tanh_gaussian_actor(
    observation_dim: int,
    action_dim: int,
    *,
    action_spec,
    num_cells: Sequence[int] = (256, 256),
    activation_class: type[nn.Module] = nn.ReLU,
    default_scale: float = 1.0,
    scale_lb: float = 0.1,
    observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
    device: torch.device | str | None = None,
) -> ProbabilisticActor:
    """SAC's actor: an MLP gives ``loc`` and a state-dependent ``scale`` of a ``TanhNormal``.

    The MLP outputs ``2 * action_dim`` values, split by
    :class:`~tensordict.nn.NormalParamExtractor` into ``loc`` and
    ``scale = biased_softplus_{default_scale}(.) `` (at least ``scale_lb``). The sample is
    ``tanh`` squashed and affinely mapped onto ``[low, high]`` of ``action_spec``, so it is
    always a valid action. Under ``ExplorationType.DETERMINISTIC`` the actor returns the
    squashed mean ``tanh(loc)`` (rescaled), the action used for evaluation and demos; the
    default (``RANDOM``) samples.

    Args:
        observation_dim: observation size.
        action_dim: action size.

    Keyword Args:
        action_spec: the env's (unbatched) action spec; its bounds bound the ``TanhNormal``, and
            the actor keeps it (``actor.spec``), which ``SACLoss`` reads for its target entropy.
        num_cells: hidden widths. Defaults to ``(256, 256)``.
        activation_class: hidden activation. Defaults to ``nn.ReLU``.
        default_scale: the std at a zero pre-activation (the softplus bias). Defaults to ``1.0``.
        scale_lb: floor on the std. Defaults to ``0.1`` (TorchRL's sota SAC).
        observation_key: input entry. Defaults to ``"observation"``.
        action_key: output entry of the action. Defaults to ``"action"``.
        device: where the parameters live.

    Returns:
        A :class:`~torchrl.modules.ProbabilisticActor` writing ``"loc"``, ``"scale"`` and the
        action (no log-probability: SACLoss recomputes it).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl.envs import ExplorationType, set_exploration_type
        >>> spec = Bounded(-2.0, 2.0, shape=(3,))
        >>> actor = make_tanh_gaussian_actor(11, 3, action_spec=spec)
        >>> td = actor(TensorDict({"observation": torch.randn(4, 11)}, [4]))
        >>> td["action"].shape, bool(td["action"].abs().max() <= 2.0)
        (torch.Size([4, 3]), True)
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     mean = actor(td.clone())["action"]
        >>> torch.testing.assert_close(mean, 2.0 * td["loc"].tanh())
    """
    if default_scale <= 0 or scale_lb <= 0:
        raise ValueError(f"default_scale and scale_lb must be positive, got {default_scale=} and {scale_lb=}.")
    space = action_spec.space
    low, high = torch.as_tensor(space.low).float(), torch.as_tensor(space.high).float()
    if low.shape[-1:] != (action_dim,):
        raise ValueError(f"action_spec has bounds of shape {tuple(low.shape)}, expected ({action_dim},).")
    net = nn.Sequential(
        MLP(
            in_features=observation_dim,
            out_features=2 * action_dim,
            num_cells=list(num_cells),
            activation_class=activation_class,
            device=device,
        ),
        NormalParamExtractor(scale_mapping=f"biased_softplus_{default_scale}", scale_lb=scale_lb),
    )
    module = TensorDictModule(net, in_keys=[observation_key], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        out_keys=[action_key],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": low.to(device), "high": high.to(device), "tanh_loc": False},
        return_log_prob=False,
        default_interaction_type=ExplorationType.RANDOM,
    )


class QValueNet(nn.Module):
    """``Q(s, a)``: an MLP on the concatenation ``[s, a]``, output of shape ``[..., 1]``.

    Args:
        observation_dim: observation size.
        action_dim: action size.

    Keyword Args:
        num_cells: hidden widths. Defaults to ``(256, 256)``.
        activation_class: hidden activation. Defaults to ``nn.ReLU``.
        device: where the parameters live.

    Examples:
        >>> import torch
        >>> QValueNet(11, 3)(torch.randn(5, 11), torch.randn(5, 3)).shape
        torch.Size([5, 1])
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        *,
        num_cells: Sequence[int] = (256, 256),
        activation_class: type[nn.Module] = nn.ReLU,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        self.mlp = MLP(
            in_features=observation_dim + action_dim,
            out_features=1,
            num_cells=list(num_cells),
            activation_class=activation_class,
            device=device,
        )

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([observation, action], dim=-1))


def make_q_network(
    observation_dim: int,
    action_dim: int,
    *,
    num_cells: Sequence[int] = (256, 256),
    activation_class: type[nn.Module] = nn.ReLU,
    observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
    device: torch.device | str | None = None,
) -> ValueOperator:
    """A Q-value network reading ``(observation, action)`` and writing ``"state_action_value"``.

    ``SACLoss(actor, q, num_qvalue_nets=2)`` makes the two independently initialised critics
    (and their target copies) out of this one module.

    Args:
        observation_dim: observation size.
        action_dim: action size.

    Keyword Args:
        num_cells: hidden widths. Defaults to ``(256, 256)``.
        activation_class: hidden activation. Defaults to ``nn.ReLU``.
        observation_key: observation entry. Defaults to ``"observation"``.
        action_key: action entry. Defaults to ``"action"``.
        device: where the parameters live.

    Returns:
        A :class:`~torchrl.modules.ValueOperator`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> q = make_q_network(11, 3)
        >>> td = TensorDict({"observation": torch.randn(4, 11), "action": torch.rand(4, 3)}, [4])
        >>> q(td)["state_action_value"].shape
        torch.Size([4, 1])
    """
    net = QValueNet(observation_dim, action_dim, num_cells=num_cells, activation_class=activation_class, device=device)
    return ValueOperator(net, in_keys=[observation_key, action_key], out_keys=["state_action_value"])
