"""The optimal-transport reward of MAAD-OT / OTO, on whole episodes of collector batches."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor, nn

from torchrl_maad.envs.transforms._episodes import EpisodeRewardTransform, _DemoFeatures
from torchrl_maad.ot.sinkhorn import METRICS, ot_rewards

__all__ = ["OptimalTransportRewardTransform"]

# The batched solver holds about three [B, E, n, m] float64 arrays (cost, kernel, plan).
_ARRAYS_PER_PROBLEM = 3


class OptimalTransportRewardTransform(_DemoFeatures, EpisodeRewardTransform):
    r"""Entropic optimal-transport reward ``r_i = -scale * sum_j P_ij C_ij``.

    For an agent episode ``x_0..x_{n-1}`` and a demo ``y_0..y_{m-1}`` (feature states),
    ``C_ij = cost(f(x_i), f(y_j))`` (cosine ``1 - cos`` by default) and ``P`` is the Sinkhorn
    plan with uniform marginals (``1/n``, ``1/m``) after ``num_iters`` iterations at
    regularisation ``reg``. Each episode is matched against every demo and the demo with the
    highest total reward wins (as the released code); :attr:`last_info` records
    ``matched_demo`` and the scaled ``demo_returns`` ``[episodes, demos]``.

    Note that the rows of ``P`` sum to ``1/n``: the total reward of an episode is ``-scale``
    times its mean transport cost, whatever its length, and per-step rewards shrink as ``1/n``.
    The released code always had ``n = 1000`` (chunk mode).

    **Which state.** ``observation_key`` is read on both sides; ``("next", "observation")``
    (``s_{t+1}``, credits the action that produced it) by default, ``"observation"`` for
    ``s_t``. **Features**: as in
    :class:`~torchrl_maad.envs.transforms._trajectory_matching.TrajectoryMatchingRewardTransform`,
    ``f(x) = feature_module(normalizer(x))`` (raw states by default), held by reference and
    evaluated on the feature module's (else the normaliser's) device, under ``no_grad``.

    **Batching.** All (episode, demo) pairs go through the batched torch Sinkhorn of
    :func:`torchrl_maad.ot.sinkhorn.ot_rewards`. The demos are zero-padded to the longest one
    with zero weight on the padding, which is exact (a failed 37-step demo is transported as
    on its own). Episodes are not padded: in that solver a padded agent row still takes part in
    the first iteration (the initial scaling is uniform over all rows), which changes the plan
    after a finite number of iterations. So episodes are grouped by length: every group of equal
    length is one solver call against all demos, split further if its arrays would exceed
    ``max_batch_bytes``. ``backend="pot"`` runs POT's ``ot.sinkhorn`` pair by pair (reference).

    Args:
        demos (ExpertDemos or list of Tensor): an
            :class:`~torchrl_maad.data.demos.ExpertDemos` (its observation-only ``episodes()``
            read at ``observation_key``) or a list of ``[T_e, obs_dim]`` expert state tensors.

    Keyword Args:
        observation_key (NestedKey): defaults to ``("next", "observation")``.
        normalizer (nn.Module, optional): the shared running normaliser. Defaults to ``None``.
        feature_module (nn.Module, optional): maps ``[..., obs_dim]`` to ``[..., F]``.
        metric (str): ``"cosine"`` (default), ``"euclidean"`` or ``"sqeuclidean"``.
        reg (float): entropic regularisation (epsilon). Defaults to ``0.01``.
        num_iters (int): Sinkhorn iterations. Defaults to ``100``.
        backend (str): ``"torch"`` (batched, default) or ``"pot"``.
        dtype (torch.dtype): solver dtype of the torch backend. Defaults to ``torch.float64``.
        max_batch_bytes (int): memory bound of one solver call (which holds at least one
            episode). Defaults to 256 MiB.
        scale (float): defaults to ``20.0``, the value of the paper's hyperparameter table, which
            the project follows where paper and code differ; the released Gym scripts used 200
            (pass it for parity). Replaced by the frozen value when ``auto_scale`` is given.
        **kwargs: ``out_key``, ``mode``, ``auto_scale``, ``done_key``, ``step_count_key``,
            ``traj_key``, ``max_episode_steps`` of :class:`EpisodeRewardTransform`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> g = torch.Generator().manual_seed(0)
        >>> demos = [torch.randn(30, 3, generator=g), torch.randn(37, 3, generator=g)]
        >>> t = OptimalTransportRewardTransform(demos, auto_scale=10.0)
        >>> done = torch.zeros(2, 20, 1, dtype=torch.bool)
        >>> done[0, 9] = done[0, 19] = done[1, 14] = True
        >>> batch = TensorDict({"next": {"observation": torch.randn(2, 20, 3, generator=g),
        ...     "done": done}}, [2, 20])
        >>> out = t.inv(batch)  # episodes of 10, 10 and 15 steps; 5 frames of row 1 held
        >>> out.batch_size, t.num_pending_frames, t.last_info["matched_demo"].shape
        (torch.Size([35]), 5, torch.Size([3]))
        >>> round(t.last_info["episode_returns"].abs().mean().item(), 4)  # auto-scaled
        10.0
    """

    def __init__(
        self,
        demos,
        *,
        observation_key: NestedKey = ("next", "observation"),
        normalizer: nn.Module | None = None,
        feature_module: nn.Module | None = None,
        metric: str = "cosine",
        reg: float = 0.01,
        num_iters: int = 100,
        backend: str = "torch",
        dtype: torch.dtype = torch.float64,
        max_batch_bytes: int = 2**28,
        scale: float = 20.0,
        **kwargs,
    ) -> None:
        if metric not in METRICS:
            raise ValueError(f"metric must be one of {METRICS}, got {metric!r}.")
        if backend not in ("torch", "pot"):
            raise ValueError(f"backend must be 'torch' or 'pot', got {backend!r}.")
        if not reg > 0:
            raise ValueError(f"reg must be positive, got {reg!r}.")
        if int(num_iters) != num_iters or num_iters < 1:
            raise ValueError(f"num_iters must be a positive integer, got {num_iters!r}.")
        if max_batch_bytes < 1:
            raise ValueError(f"max_batch_bytes must be positive, got {max_batch_bytes!r}.")
        super().__init__(scale=scale, **kwargs)
        self._init_features(demos, observation_key, normalizer, feature_module)
        self.metric, self.reg, self.num_iters = metric, float(reg), int(num_iters)
        self.backend, self.dtype, self.max_batch_bytes = backend, dtype, int(max_batch_bytes)

    def _episode_rewards(self, episodes: list[TensorDictBase]) -> list[Tensor]:
        feats, lengths = self._agent_features(episodes)
        agents = list(feats.split(lengths))
        experts, expert_lengths = self._padded_experts(feats.device)
        rewards: list[Tensor | None] = [None] * len(episodes)
        totals = torch.zeros(len(episodes), experts.shape[0], dtype=torch.float64)
        for group in self._groups(lengths, experts.shape[0], experts.shape[1]):
            group_rewards = self._solve([agents[k] for k in group], experts, expert_lengths)  # [B, E, n]
            group_totals = group_rewards.sum(-1)
            best = group_totals.argmax(-1)
            for row, k in enumerate(group):
                rewards[k] = group_rewards[row, best[row]]
                totals[k] = group_totals[row].double().cpu()
        self.last_info["matched_demo"] = totals.argmax(-1)
        self.last_info["demo_returns"] = totals * float(self.scale)
        return rewards

    def _solve(self, agents: list[Tensor], experts: Tensor, expert_lengths: list[int] | None) -> Tensor:
        """Rewards ``[B, E, n]`` of ``B`` episodes of one length ``n`` against all demos."""
        return ot_rewards(
            torch.stack(agents),
            experts,
            reg=self.reg,
            num_iters=self.num_iters,
            metric=self.metric,
            backend=self.backend,
            expert_lengths=expert_lengths,
            dtype=self.dtype,
        )

    def _groups(self, lengths: list[int], num_demos: int, demo_length: int) -> list[list[int]]:
        """Episode indices per solver call: equal lengths together, longest first, each call's
        arrays within ``max_batch_bytes``."""
        itemsize = torch.empty((), dtype=self.dtype).element_size()
        groups: list[list[int]] = []
        for length in sorted(set(lengths), reverse=True):
            members = [k for k, n in enumerate(lengths) if n == length]
            problem = num_demos * length * demo_length * itemsize * _ARRAYS_PER_PROBLEM
            size = max(1, self.max_batch_bytes // problem)
            groups.extend(members[i : i + size] for i in range(0, len(members), size))
        return groups

    def _padded_experts(self, device: torch.device) -> tuple[Tensor, list[int] | None]:
        """Zero-padded demo features ``[E, m, F]`` and their lengths (``None`` if all equal)."""
        experts = self._expert_features(device)
        lengths = [len(x) for x in experts]
        padded = torch.nn.utils.rnn.pad_sequence(experts, batch_first=True)
        return padded, None if len(set(lengths)) == 1 else lengths
