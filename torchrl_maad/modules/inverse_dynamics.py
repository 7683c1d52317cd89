"""Mixture density network p(a | s, s') for the inverse dynamics of the simulator (paper §4.1)."""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import torch
from tensordict.nn import (
    InteractionType,
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
)
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP, IndependentNormal

from torchrl_maad.modules.distributions import GaussianMixture

StdMode = Literal["state_independent", "state_dependent", "fixed"]
_STD_MODES = ("state_independent", "state_dependent", "fixed")


class MixtureDensityNetwork(nn.Module):
    """Maps ``(s, s')`` to the parameters of a K-component diagonal Gaussian mixture over actions.

    Both states are normalised by ``normalizer`` (the running statistics the policy uses, clamped
    to ±5) before being concatenated. Returns ``(loc, scale)`` for ``K == 1`` (shapes ``[*B, A]``)
    and ``(logits, loc, scale)`` for ``K > 1`` (``[*B, K]``, ``[*B, K, A]``, ``[*B, K, A]``).

    Args:
        observation_dim (int): size of one (flat) state.
        action_dim (int): size of one action.

    Keyword Args:
        num_components (int): ``K``. Defaults to ``1`` (enough in the paper's experiments).
        num_cells (sequence of int): hidden layer sizes. Defaults to ``(128,)`` (paper's table).
        activation_class (type): hidden activation. Defaults to :class:`~torch.nn.ELU`, as in the
            released MDN.
        std_mode (str): ``"state_independent"`` (paper: a learnable log-std per component and
            action dim), ``"state_dependent"`` (a linear head on the hidden features) or
            ``"fixed"`` (the constant ``init_std``; the released scripts used 0.01).
        init_std (float): initial (or fixed) standard deviation. Defaults to ``1.0``.
        min_std (float): lower bound on the standard deviation. Defaults to ``1e-4``.
        normalizer (nn.Module, optional): callable applied to ``s`` and ``s'``, typically the shared
            :class:`~torchrl_maad.modules.RunningObservationNorm`. ``None`` means identity. It is
            held by reference, not registered as a submodule: it is not in ``state_dict()`` and
            ``.to()`` does not move it; whoever owns it saves and moves it.
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        *,
        num_components: int = 1,
        num_cells: Sequence[int] = (128,),
        activation_class: type[nn.Module] = nn.ELU,
        std_mode: StdMode = "state_independent",
        init_std: float = 1.0,
        min_std: float = 1e-4,
        normalizer: nn.Module | None = None,
    ) -> None:
        super().__init__()
        if std_mode not in _STD_MODES:
            raise ValueError(f"std_mode must be one of {_STD_MODES}, got {std_mode!r}.")
        if num_components < 1:
            raise ValueError(f"num_components must be >= 1, got {num_components}.")
        if not init_std > min_std > 0:
            raise ValueError(f"need init_std > min_std > 0, got {init_std=} and {min_std=}.")
        self.observation_dim = observation_dim
        self.action_dim = action_dim
        self.num_components = num_components
        self.std_mode = std_mode
        self.min_std = min_std
        # Held by reference, not registered: the training loop owns (moves, checkpoints) the one
        # normaliser every network shares, and functional copies made by losses must not snapshot it.
        self.__dict__["normalizer"] = normalizer
        hidden = num_cells[-1] if num_cells else 2 * observation_dim
        self.trunk = MLP(
            in_features=2 * observation_dim,
            out_features=hidden,
            num_cells=list(num_cells[:-1]),
            activation_class=activation_class,
            activate_last_layer=True,
        ) if num_cells else nn.Identity()
        k, a = num_components, action_dim
        self.loc_head = nn.Linear(hidden, k * a)
        self.logits_head = nn.Linear(hidden, k) if k > 1 else None
        # Pre-softplus parameterisation would change the fixed-std semantics; log-std keeps
        # init_std exact in every mode.
        log_std = torch.full((k, a), math.log(init_std))
        if std_mode == "state_independent":
            self.log_std = nn.Parameter(log_std)
        elif std_mode == "fixed":
            self.register_buffer("log_std", log_std)
        else:
            self.log_std_head = nn.Linear(hidden, k * a)
            nn.init.zeros_(self.log_std_head.weight)
            nn.init.constant_(self.log_std_head.bias, math.log(init_std))

    def _normalize(self, x: torch.Tensor) -> torch.Tensor:
        return x if self.normalizer is None else self.normalizer(x)

    def forward(self, observation: torch.Tensor, next_observation: torch.Tensor):
        if observation.shape[-1] != self.observation_dim or next_observation.shape != observation.shape:
            raise ValueError(
                f"expected s and s' of shape (..., {self.observation_dim}), got "
                f"{tuple(observation.shape)} and {tuple(next_observation.shape)}."
            )
        x = torch.cat([self._normalize(observation), self._normalize(next_observation)], -1)
        h = self.trunk(x)
        batch = h.shape[:-1]
        k, a = self.num_components, self.action_dim
        loc = self.loc_head(h).unflatten(-1, (k, a))
        if self.std_mode == "state_dependent":
            log_std = self.log_std_head(h).unflatten(-1, (k, a))
        else:
            log_std = self.log_std.expand(*batch, k, a)
        scale = log_std.exp().clamp_min(self.min_std)
        if k == 1:
            return loc.squeeze(-2), scale.squeeze(-2)
        return self.logits_head(h), loc, scale


class InverseDynamicsModel(ProbabilisticTensorDictSequential):
    """The MAAD inverse dynamics model p(a | s, s') as a probabilistic TensorDictModule.

    A :class:`MixtureDensityNetwork` writes the mixture parameters (``idm_loc``, ``idm_scale`` and,
    for ``K > 1``, ``idm_logits``) and a distribution module builds
    :class:`~torchrl.modules.IndependentNormal` (``K == 1``, so closed-form KLs to a Gaussian
    policy exist) or :class:`~torchrl_maad.modules.GaussianMixture` (``K > 1``) from them.
    ``get_dist(td)`` returns that ``torch.distributions`` object; calling the module writes a sample
    (or, under ``set_exploration_type(DETERMINISTIC)``, the mean of the most probable component) at
    ``out_key``, ``"idm_action"`` by default, so the ``"action"`` entry is never overwritten.

    Args:
        observation_dim (int): size of one (flat) state.
        action_dim (int): size of one action.

    Keyword Args:
        in_keys (pair of NestedKey): where ``s`` and ``s'`` are read. Defaults to
            ``("observation", ("next", "observation"))``.
        out_key (NestedKey): where a sampled action is written. Defaults to ``"idm_action"``.
        param_prefix (str): prefix of the parameter keys. Defaults to ``"idm"``.
        **network_kwargs: forwarded to :class:`MixtureDensityNetwork` (``num_components``,
            ``num_cells``, ``activation_class``, ``std_mode``, ``init_std``, ``min_std``,
            ``normalizer``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_maad.modules import InverseDynamicsModel, RunningObservationNorm
        >>> norm = RunningObservationNorm(4)
        >>> idm = InverseDynamicsModel(4, 2, num_components=3, normalizer=norm)
        >>> td = TensorDict({"observation": torch.randn(8, 4), "next": {"observation": torch.randn(8, 4)}}, [8])
        >>> dist = idm.get_dist(td)
        >>> dist.sample().shape, dist.log_prob(torch.zeros(8, 2)).shape
        (torch.Size([8, 2]), torch.Size([8]))
        >>> idm(td)["idm_action"].shape
        torch.Size([8, 2])
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        *,
        in_keys: Sequence[NestedKey] = ("observation", ("next", "observation")),
        out_key: NestedKey = "idm_action",
        param_prefix: str = "idm",
        **network_kwargs,
    ) -> None:
        in_keys = list(in_keys)
        if len(in_keys) != 2:
            raise ValueError(f"in_keys must name s and s' (two keys), got {in_keys}.")
        network = MixtureDensityNetwork(observation_dim, action_dim, **network_kwargs)
        names = ("loc", "scale") if network.num_components == 1 else ("logits", "loc", "scale")
        param_keys = [f"{param_prefix}_{name}" for name in names]
        if network.num_components == 1:
            distribution_class, distribution_kwargs = IndependentNormal, {"upscale": 1.0}
        else:
            distribution_class, distribution_kwargs = GaussianMixture, {}
        super().__init__(
            TensorDictModule(network, in_keys=in_keys, out_keys=param_keys),
            ProbabilisticTensorDictModule(
                in_keys=dict(zip(names, param_keys)),
                out_keys=[out_key],
                distribution_class=distribution_class,
                distribution_kwargs=distribution_kwargs,
                default_interaction_type=InteractionType.RANDOM,
            ),
        )
        self.network = network
        self.observation_key, self.next_observation_key = in_keys
        self.action_out_key = out_key

    @property
    def num_components(self) -> int:
        return self.network.num_components

    @property
    def normalizer(self) -> nn.Module | None:
        return self.network.normalizer

    @torch.no_grad()
    def predict(self, tensordict) -> torch.Tensor:
        """Posterior-mean action E[a | s, s'] (the MSE-optimal point prediction)."""
        return self.get_dist(tensordict).mean
