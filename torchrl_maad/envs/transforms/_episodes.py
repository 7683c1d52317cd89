"""Whole-episode rewards on collector batches: the mechanism shared by the TM and OT rewards.

Trajectory-level rewards (trajectory matching, optimal transport) need an episode's states from
its first step to its last before any of its rewards can be written. Collector batches cut
episodes at arbitrary points, so :class:`EpisodeRewardTransform` keeps the unfinished end of each
env row until the rest of that episode arrives, and emits complete episodes only.
"""
from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform

from torchrl_maad.envs.transforms._utils import eval_mode

__all__ = ["EpisodeRewardTransform"]

_MODES = ("episodes", "chunk")
_STATE_VERSION = 1


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def _has(td: TensorDictBase, key: NestedKey) -> bool:
    return td.get(key, None) is not None


class EpisodeRewardTransform(Transform):
    r"""Base class of rewards computed from whole episodes of collector batches.

    It follows TorchRL's :class:`~torchrl.envs.transforms.Reward2GoTransform` pattern: the work
    happens in the inverse path, so use it as ``Collector(..., postproc=t.inv)`` or call
    ``batch = t.inv(batch)`` in the training loop (``postproc=t`` would silently do nothing:
    :meth:`forward` is the identity). Putting it in an env raises a ``ValueError``.

    **Input.** Collector batches ``[T]`` (one env) or ``[N, T]`` (vectorised envs, one row per
    env; time is the last batch dim) holding ``done_key`` and, when available, the step counter
    (``step_count_key``, from :class:`~torchrl.envs.StepCounter`) and the trajectory ids
    (``traj_key``). Row ``i`` of every batch must come from the same env ``i``.

    **Episode mode** (``mode="episodes"``, the default). Each row is split into episodes at the
    done flags. An episode that ends in this batch is emitted whole, including its frames from
    earlier batches: the unfinished end ("tail") of every row is kept, per row index, and put in
    front of that row in the next batch. A tail is only joined to a row that continues it (same
    trajectory id, consecutive step count, and the tail's last ``("next", "observation")``
    equal to the row's first ``"observation"``, for each of these entries that is present);
    otherwise, e.g. after a collector reset, the stale tail is dropped with a warning.

    The output is a flat ``[M]`` TensorDict: the complete episodes of the batch, concatenated
    (row by row, episodes in time order, each ending with ``done=True``), with the reward at
    ``("next", out_key)``, shaped like ``("next", "reward")`` (``[M, 1]``). **M varies from batch
    to batch**: frames of unfinished episodes are delayed to a later batch, never lost
    (``frames emitted so far + num_pending_frames == frames collected``), and a batch in which no
    episode ends gives ``M = 0``. Train on whatever comes out (PPO on all complete episodes);
    GAE runs on the flat concatenation because the done flags separate the episodes (GAE on
    ``[M]`` equals GAE per episode). Skip empty batches (``if len(batch) == 0: continue``; note that
    ``TensorDict.numel()`` is 1, not 0, for an empty batch).

    Episodes whose start this transform never saw (the first batch after it was created mid-run
    without a checkpoint, or after a stale tail was dropped) are emitted from where they were
    seen; subclasses that index by step read the step counter, so they stay aligned.

    **Chunk mode** (``mode="chunk"``, the released MAAD code's behaviour): every row of the batch
    is one "trajectory", whatever its episode boundaries; nothing is held back and the output
    has the input's shape. Step-indexed rewards then use the row index (``t = 0..T-1``).

    **Scale.** Subclasses compute unit-scale rewards; they are multiplied by ``scale``. With
    ``auto_scale=target`` (ROT-style), the first batch that yields at least one episode sets
    ``scale = target / mean_k |R_k|`` (``R_k`` the unit-scale total reward of episode or chunk
    ``k`` of that batch), which is then frozen; that batch already uses it.

    **Checkpointing.** The pending tails are part of :meth:`state_dict` (as ``_extra_state``,
    a dict of plain tensors that ``torch.load(weights_only=True)`` reads), as are the ``scale``
    and ``scale_frozen`` buffers: ``load_state_dict`` restores a run exactly where it stopped.

    Subclasses implement :meth:`_episode_rewards`, which gets every episode of a batch at once
    (so it can batch over them) and may add diagnostics to :attr:`last_info`.

    Keyword Args:
        out_key (NestedKey): where the reward goes, relative to ``"next"``. Defaults to
            ``"imitation_reward"``.
        mode (str): ``"episodes"`` or ``"chunk"``, see above. Defaults to ``"episodes"``.
        scale (float): reward multiplier. Defaults to ``1.0``.
        auto_scale (float, optional): target mean absolute total reward per episode of the first
            batch; sets and freezes ``scale``. Defaults to ``None`` (fixed ``scale``).
        done_key (NestedKey): episode ends. Defaults to ``("next", "done")``.
        step_count_key (NestedKey): the step counter. A root key (``"step_count"``, the default)
            holds the 0-based index of each transition in its episode; a key under ``"next"``
            counts the steps after the transition, so 1 is subtracted.
        traj_key (NestedKey): trajectory ids, used to check continuity. Defaults to
            ``("collector", "traj_ids")``.
        max_episode_steps (int, optional): an episode that runs longer without ending raises a
            ``ValueError`` instead of being held forever. Defaults to ``100_000``.

    Attributes:
        last_info (dict): diagnostics of the last call: ``num_episodes``, ``episode_lengths``
            and ``episode_returns`` (scaled total reward of each emitted episode, a tensor),
            ``mean_reward`` (per step), ``scale``, plus what the subclass adds.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> class MinusOne(EpisodeRewardTransform):
        ...     def _episode_rewards(self, episodes):
        ...         return [-torch.ones(len(ep)) for ep in episodes]
        >>> t = MinusOne()
        >>> def batch(done_at):
        ...     done = torch.zeros(6, 1, dtype=torch.bool)
        ...     done[done_at] = True
        ...     return TensorDict({"next": {"done": done}}, [6])
        >>> t.inv(batch([1])).batch_size, t.num_pending_frames  # 2 frames out, 4 held
        (torch.Size([2]), 4)
        >>> out = t.inv(batch([3]))  # the held 4 frames + 4 new ones form one episode
        >>> out.batch_size, out["next", "imitation_reward"].sum().item(), t.num_pending_frames
        (torch.Size([8]), -8.0, 2)
    """

    ENV_ERR = (
        "{name} computes rewards from whole episodes of collected batches and cannot be put in an "
        "env: use it as Collector(..., postproc=transform.inv) or call batch = transform.inv(batch)."
    )

    def __init__(
        self,
        *,
        out_key: NestedKey = "imitation_reward",
        mode: Literal["episodes", "chunk"] = "episodes",
        scale: float = 1.0,
        auto_scale: float | None = None,
        done_key: NestedKey = ("next", "done"),
        step_count_key: NestedKey = "step_count",
        traj_key: NestedKey = ("collector", "traj_ids"),
        max_episode_steps: int | None = 100_000,
    ) -> None:
        if mode not in _MODES:
            raise ValueError(f"mode must be one of {_MODES}, got {mode!r}.")
        if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be a positive finite number, got {scale!r}.")
        if auto_scale is not None and not (math.isfinite(auto_scale) and auto_scale > 0):
            raise ValueError(f"auto_scale must be a positive finite number or None, got {auto_scale!r}.")
        if max_episode_steps is not None and max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1 or None, got {max_episode_steps!r}.")
        out = ("next", *_as_tuple(out_key))
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=[done_key], out_keys_inv=[out])
        self.out_key = out
        self.mode = mode
        self.auto_scale = None if auto_scale is None else float(auto_scale)
        self.done_key = done_key
        self.step_count_key = step_count_key
        self.traj_key = traj_key
        self.max_episode_steps = max_episode_steps
        self.register_buffer("scale", torch.tensor(float(scale), dtype=torch.float64))
        self.register_buffer("scale_frozen", torch.tensor(auto_scale is None))
        self._pending: dict[int, TensorDictBase] = {}
        self.last_info: dict = {}

    # ------------------------------------------------------------------ subclass hook
    def _episode_rewards(self, episodes: list[TensorDictBase]) -> list[Tensor]:
        """Unit-scale rewards ``[T_k]`` of each episode ``[T_k]`` (called under ``no_grad``)."""
        raise NotImplementedError

    def _episode_steps(self, episode: TensorDictBase) -> Tensor:
        """0-based step of each transition within its episode, ``[T_k]`` int64.

        From the step counter in episode mode (the row position when it is absent), the row
        position in chunk mode.
        """
        n = len(episode)
        device = episode.get(self.done_key).device
        if self.mode == "chunk" or not _has(episode, self.step_count_key):
            return torch.arange(n, device=device)
        steps = episode.get(self.step_count_key).reshape(n).long()
        if _as_tuple(self.step_count_key)[0] == "next":
            steps = steps - 1
        return steps

    # ------------------------------------------------------------------ Transform plumbing
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.parent is not None:
            raise ValueError(self.ENV_ERR.format(name=type(self).__name__))
        rows = self._rows(tensordict)
        if self.mode == "chunk":
            return self._chunk_call(tensordict, rows)
        episodes = []
        for index, row in enumerate(rows):
            episodes.extend(self._split_row(index, row))
        if not episodes:
            empty = rows[0][:0].clone()
            empty.set(self.out_key, torch.zeros(0, *self._reward_shape(empty), device=self._device(empty)))
            self.last_info = self._summary([], [])
            return empty
        rewards = self._rewards(episodes)
        out = torch.cat(episodes) if len(episodes) > 1 else episodes[0].clone()
        out.set(self.out_key, torch.cat(rewards))
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Identity: the reward is written by :meth:`inv` (``postproc=t.inv``)."""
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise ValueError(self.ENV_ERR.format(name=type(self).__name__))

    def set_container(self, container: Transform | EnvBase) -> None:
        if isinstance(container, EnvBase) or (
            isinstance(container, Transform) and container.parent is not None
        ):
            raise ValueError(self.ENV_ERR.format(name=type(self).__name__))
        super().set_container(container)

    # ------------------------------------------------------------------ batch layout
    def _rows(self, tensordict: TensorDictBase) -> list[TensorDictBase]:
        """The env rows ``[T]`` of a ``[T]``, ``[N, T]`` or ``[..., T]`` batch."""
        if tensordict.batch_dims < 1:
            raise ValueError(
                f"expected a batch with a time dimension, got batch_size {tensordict.batch_size}."
            )
        names = tensordict.names
        if "time" in names and names[-1] != "time":
            raise ValueError(f"time must be the last batch dimension, got dims named {names}.")
        if not _has(tensordict, self.done_key):
            raise KeyError(f"{type(self).__name__} needs the done flags at {self.done_key!r}.")
        if tensordict.batch_dims == 1:
            return [tensordict]
        return list(tensordict.reshape(-1, tensordict.batch_size[-1]).unbind(0))

    def _split_row(self, index: int, row: TensorDictBase) -> list[TensorDictBase]:
        """Complete episodes of one row (the held tail first); holds the row's new tail."""
        tail = self._pending.pop(index, None)
        if tail is not None and not self._continues(tail, row):
            warnings.warn(
                f"{type(self).__name__}: the {len(tail)} held frames of env row {index} are not "
                "continued by the new batch (collector reset?); they are dropped.",
                stacklevel=3,
            )
            tail = None
        ends = (row.get(self.done_key).reshape(len(row)).nonzero().squeeze(-1) + 1).tolist()
        starts = [0, *ends]
        episodes = [row[start:end] for start, end in zip(starts, ends)]
        if tail is not None and episodes:
            episodes[0] = torch.cat([tail, episodes[0]])
            tail = None
        rest = row[starts[-1] :]
        rest = torch.cat([tail, rest]) if tail is not None else rest.clone()
        if len(rest):
            self._check_length(index, len(rest))
            self._pending[index] = rest
        return episodes

    def _continues(self, tail: TensorDictBase, row: TensorDictBase) -> bool:
        if len(row) == 0:
            return True
        checks = []
        if _has(tail, self.traj_key) and _has(row, self.traj_key):
            checks.append(bool((tail.get(self.traj_key)[-1] == row.get(self.traj_key)[0]).all()))
        if _has(tail, self.step_count_key) and _has(row, self.step_count_key):
            last, first = tail.get(self.step_count_key)[-1], row.get(self.step_count_key)[0]
            checks.append(bool((first == last + 1).all()))
        if _has(tail, ("next", "observation")) and _has(row, "observation"):
            checks.append(torch.equal(tail.get(("next", "observation"))[-1], row.get("observation")[0]))
        return all(checks)

    def _check_length(self, index: int, length: int) -> None:
        if self.max_episode_steps is not None and length > self.max_episode_steps:
            raise ValueError(
                f"{type(self).__name__}: the episode of env row {index} has run {length} steps without "
                f"ending, more than max_episode_steps={self.max_episode_steps}. Make the env end its "
                "episodes (e.g. StepCounter(max_steps=...)) or raise max_episode_steps."
            )

    def _chunk_call(self, tensordict: TensorDictBase, rows: list[TensorDictBase]) -> TensorDictBase:
        rewards = self._rewards(rows)
        shape = (*tensordict.batch_size, *self._reward_shape(tensordict))
        tensordict.set(self.out_key, torch.stack(rewards).reshape(shape))
        return tensordict

    # ------------------------------------------------------------------ rewards
    def _rewards(self, episodes: list[TensorDictBase]) -> list[Tensor]:
        """Scaled rewards of each episode, shaped like its ``("next", "reward")``."""
        self.last_info = {}
        with torch.no_grad():
            raw = self._episode_rewards(episodes)
        if len(raw) != len(episodes) or any(r.numel() != len(ep) for r, ep in zip(raw, episodes)):
            raise RuntimeError(
                f"{type(self).__name__}._episode_rewards must return one [T_k] tensor per episode."
            )
        self._maybe_freeze_scale(raw)
        scale = float(self.scale)
        rewards = [
            (r.detach().to(device=self._device(ep), dtype=torch.float32) * scale).reshape(
                len(ep), *self._reward_shape(ep)
            )
            for r, ep in zip(raw, episodes)
        ]
        self.last_info.update(self._summary(episodes, rewards))
        return rewards

    def _maybe_freeze_scale(self, raw: list[Tensor]) -> None:
        if bool(self.scale_frozen) or not raw:
            return
        magnitude = torch.stack([r.double().sum().abs().cpu() for r in raw]).mean()
        if not (torch.isfinite(magnitude) and magnitude > 0):
            warnings.warn(
                f"{type(self).__name__}: zero total reward, the auto scale waits for the next batch.",
                stacklevel=4,
            )
            return
        self.scale.fill_(self.auto_scale / float(magnitude))
        self.scale_frozen.fill_(True)

    def _summary(self, episodes: list[TensorDictBase], rewards: list[Tensor]) -> dict:
        returns = torch.stack([r.sum().cpu() for r in rewards]) if rewards else torch.zeros(0)
        steps = sum(len(ep) for ep in episodes)
        return {
            "num_episodes": len(episodes),
            "episode_lengths": [len(ep) for ep in episodes],
            "episode_returns": returns,
            "mean_reward": float(returns.sum() / steps) if steps else float("nan"),
            "scale": float(self.scale),
        }

    def _reward_shape(self, td: TensorDictBase) -> tuple[int, ...]:
        if _has(td, ("next", "reward")):
            return tuple(td.get(("next", "reward")).shape[td.batch_dims :])
        return (1,)

    def _device(self, td: TensorDictBase) -> torch.device:
        return td.get(self.done_key).device

    # ------------------------------------------------------------------ pending frames
    @property
    def num_pending_frames(self) -> int:
        """Frames held back: the unfinished episode of every row, waiting for its end."""
        return sum(len(tail) for tail in self._pending.values())

    @property
    def pending(self) -> dict[int, TensorDictBase]:
        """The held tails, by env row index (a shallow copy)."""
        return dict(self._pending)

    def clear_pending(self) -> None:
        """Forget the held tails (e.g. after resetting the collector)."""
        self._pending.clear()

    def clone(self) -> EpisodeRewardTransform:
        """A copy with no parent and its own copy of the pending tails."""
        copy = super().clone()
        copy._pending = dict(self._pending)
        copy.last_info = {}
        return copy

    def get_extra_state(self) -> dict:
        return {
            "version": _STATE_VERSION,
            "pending": {
                index: {"length": len(tail), "data": tail.to_dict()} for index, tail in self._pending.items()
            },
        }

    def set_extra_state(self, state: dict) -> None:
        if not isinstance(state, dict) or state.get("version") != _STATE_VERSION:
            raise ValueError(f"{type(self).__name__}: unrecognised extra state {state!r:.80}.")
        self._pending = {
            int(index): TensorDict(entry["data"], batch_size=[entry["length"]])
            for index, entry in state["pending"].items()
        }

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(out_key={self.out_key}, mode={self.mode!r}, "
            f"scale={float(self.scale):.4g}, auto_scale={self.auto_scale}, "
            f"pending_frames={self.num_pending_frames})"
        )


# ---------------------------------------------------------------------- demo features
def _demo_states(demos, key: NestedKey) -> list[Tensor]:
    """``[T_e, obs_dim]`` states of every demo: ``key`` of each ``ExpertDemos`` episode, or the
    given tensors as they are."""
    if hasattr(demos, "episodes"):
        states = [ep.get(key) for ep in demos.episodes()]
    elif isinstance(demos, Sequence) and not isinstance(demos, Tensor):
        states = [torch.as_tensor(d) for d in demos]
    else:
        raise ValueError("demos must be an ExpertDemos or a list of [T_e, obs_dim] tensors.")
    if not states:
        raise ValueError("at least one demo is needed.")
    for index, s in enumerate(states):
        if s.ndim != 2 or s.shape[0] == 0:
            raise ValueError(f"demo {index} must be a non-empty [T_e, obs_dim] tensor, got {tuple(s.shape)}.")
        if s.shape[-1] != states[0].shape[-1]:
            raise ValueError(f"demo {index} has {s.shape[-1]} state dims, demo 0 has {states[0].shape[-1]}.")
    return [s.detach().float().cpu() for s in states]


class _DemoFeatures:
    """Mixin: the feature map ``f`` applied to agent and expert states.

    ``f(x) = feature_module(normalizer(x))``, each part optional (both ``None``: raw states).
    Both are held by reference, not registered, so the transform neither saves nor moves them:
    they belong to the training loop (the shared normaliser, the live policy's first layer).
    """

    def _init_features(
        self, demos, key: NestedKey, normalizer: nn.Module | None, feature_module: nn.Module | None
    ) -> None:
        self.observation_key = key
        self.__dict__["normalizer"] = normalizer
        self.__dict__["feature_module"] = feature_module
        self.__dict__["_demo_states"] = _demo_states(demos, key)

    @property
    def num_demos(self) -> int:
        return len(self._demo_states)

    @property
    def demo_lengths(self) -> list[int]:
        return [len(s) for s in self._demo_states]

    def _feature_device(self, fallback: torch.device) -> torch.device:
        for module in (self.feature_module, self.normalizer):
            if module is not None:
                for tensor in (*module.parameters(), *module.buffers()):
                    return tensor.device
        return fallback

    def _features(self, states: Tensor, device: torch.device) -> Tensor:
        params = [] if self.feature_module is None else list(self.feature_module.parameters())
        dtype = next((p.dtype for p in params if p.is_floating_point()), torch.float32)
        x = states.to(device=device, dtype=dtype)
        with eval_mode(self.feature_module):
            if self.normalizer is not None:
                x = self.normalizer(x)
            if self.feature_module is not None:
                x = self.feature_module(x)
        return x

    def _agent_features(self, episodes: list[TensorDictBase]) -> tuple[Tensor, list[int]]:
        """Features of all episodes' states, concatenated ``[M, F]``, and the episode lengths."""
        states = torch.cat([ep.get(self.observation_key) for ep in episodes])
        device = self._feature_device(states.device)
        return self._features(states.reshape(-1, states.shape[-1]), device), [len(ep) for ep in episodes]

    def _expert_features(self, device: torch.device) -> list[Tensor]:
        """Features of every demo (recomputed each call: the normaliser and features move)."""
        states = torch.cat(self._demo_states).to(device)
        return list(self._features(states, device).split(self.demo_lengths))
