"""The trajectory-matching reward of MAAD-TM / TMO, on whole episodes of collector batches."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor, nn

from torchrl_maad.envs.transforms._episodes import EpisodeRewardTransform, _DemoFeatures

__all__ = ["TrajectoryMatchingRewardTransform"]

# Elements of one [demos, frames, features] difference block: larger batches are processed in
# groups of demos so that memory stays bounded.
_MAX_BLOCK_ELEMENTS = 2**24


class TrajectoryMatchingRewardTransform(_DemoFeatures, EpisodeRewardTransform):
    r"""Trajectory-matching reward ``r_t = -scale * || f(x_t) - f(x^e_t) ||_2``.

    ``t`` is the step **within the episode**, read from the step counter (see
    :class:`~torchrl_maad.envs.transforms._episodes.EpisodeRewardTransform`): after an early
    termination the next episode starts again at expert step 0, and an episode split across
    batches gets the rewards it would get in one piece. In ``mode="chunk"`` (the released
    code's behaviour) ``t`` is the row index of the batch instead.

    **Which state.** ``x_t`` is read at ``observation_key`` on both sides: by default
    ``("next", "observation")`` = ``s_{t+1}``, the state the action ``a_t`` produced, so the
    reward of step ``t`` credits that action; on the expert side it is the demo's
    ``("next", "observation")`` at step ``t``, so both sequences are ``s_1, s_2, ...``. Pass
    ``observation_key="observation"`` for the released code's ``s_t`` (``s_0, s_1, ...``).

    **Beyond the expert's length** (an agent step ``t >= T_e``, e.g. against a failed 37-step
    demo): the state is compared with the demo's last state ``x^e_{T_e - 1}``.

    **Features.** ``f(x) = feature_module(normalizer(x))``, each optional: by default (both
    ``None``) the raw states; with the shared
    :class:`~torchrl_maad.modules.normalizer.RunningObservationNorm` the normalised states (the
    current statistics, for agent and expert alike). The released code used the policy's first
    layer on raw states: ``feature_module=policy_first_layer, normalizer=None``. Both are held by
    reference (not saved or moved with the transform) and evaluated in eval mode under
    ``no_grad``, on the feature module's (else the normaliser's) device.

    **Several demos.** For each agent episode the demo with the highest total reward over that
    episode is used (as the released code), computed for all demos and all episodes of the batch
    at once. :attr:`last_info` records ``matched_demo`` (index per emitted episode) and the
    scaled ``demo_returns`` ``[episodes, demos]``.

    Args:
        demos (ExpertDemos or list of Tensor): an
            :class:`~torchrl_maad.data.demos.ExpertDemos` (its observation-only ``episodes()``
            are read at ``observation_key``), or a list of ``[T_e, obs_dim]`` tensors taken as
            the expert's ``x^e_0, x^e_1, ...`` directly.

    Keyword Args:
        observation_key (NestedKey): the compared state. Defaults to ``("next", "observation")``.
        normalizer (nn.Module, optional): the shared running normaliser. Defaults to ``None``.
        feature_module (nn.Module, optional): maps ``[..., obs_dim]`` to ``[..., F]``.
            Defaults to ``None``.
        scale (float): defaults to ``20.0``, the paper's value (the released Gym scripts used
            200; pass it for parity). Ignored once ``auto_scale`` has set the scale.
        **kwargs: ``out_key``, ``mode``, ``auto_scale``, ``done_key``, ``step_count_key``,
            ``traj_key``, ``max_episode_steps`` of :class:`EpisodeRewardTransform`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> demo = torch.arange(4.0).unsqueeze(-1)  # expert states 0, 1, 2, 3
        >>> t = TrajectoryMatchingRewardTransform([demo], scale=1.0)
        >>> states = torch.tensor([[1.0], [3.0], [0.0], [1.0], [5.0]])
        >>> done = torch.tensor([[False], [True], [False], [False], [False]])
        >>> steps = torch.tensor([[0], [1], [0], [1], [2]])  # a StepCounter's "step_count"
        >>> batch = TensorDict({"step_count": steps,
        ...     "next": {"observation": states, "done": done}}, [5])
        >>> out = t.inv(batch)  # the first episode ends at row 1; rows 2-4 are held
        >>> out["next", "imitation_reward"].squeeze(-1).tolist()  # |1 - 0|, |3 - 1|
        [-1.0, -2.0]
        >>> t.num_pending_frames
        3
    """

    def __init__(
        self,
        demos,
        *,
        observation_key: NestedKey = ("next", "observation"),
        normalizer: nn.Module | None = None,
        feature_module: nn.Module | None = None,
        scale: float = 20.0,
        **kwargs,
    ) -> None:
        super().__init__(scale=scale, **kwargs)
        self._init_features(demos, observation_key, normalizer, feature_module)

    def _episode_rewards(self, episodes: list[TensorDictBase]) -> list[Tensor]:
        feats, lengths = self._agent_features(episodes)
        device = feats.device
        steps = torch.cat([self._episode_steps(ep).to(device) for ep in episodes])
        segment = torch.repeat_interleave(
            torch.arange(len(episodes), device=device), torch.as_tensor(lengths, device=device)
        )
        dist = self._distances(feats, steps.clamp_min(0))  # [E, M]
        totals = torch.zeros(dist.shape[0], len(episodes), dtype=dist.dtype, device=device)
        totals.index_add_(1, segment, -dist)
        best = totals.argmax(0)  # [K]
        rewards = -dist[best[segment], torch.arange(feats.shape[0], device=device)]
        self.last_info["matched_demo"] = best.cpu()
        self.last_info["demo_returns"] = totals.T.double().cpu() * float(self.scale)
        return list(rewards.split(lengths))

    def _distances(self, feats: Tensor, steps: Tensor) -> Tensor:
        """``|| f(x_m) - f(x^e_{min(t_m, T_e - 1)}) ||`` for every demo ``e`` and frame ``m``."""
        experts = self._padded_experts(feats.device)  # [E, T_max, F]
        index = steps.clamp_max(experts.shape[1] - 1)
        per_block = max(1, _MAX_BLOCK_ELEMENTS // max(1, feats.numel()))
        blocks = [
            (feats.unsqueeze(0) - experts[start : start + per_block, index]).norm(dim=-1)
            for start in range(0, experts.shape[0], per_block)
        ]
        return torch.cat(blocks)

    def _padded_experts(self, device: torch.device) -> Tensor:
        """Demo features ``[E, T_max, F]``, each padded by repeating its last state, so that
        any step past a demo's end reads that demo's last state."""
        experts = self._expert_features(device)
        longest = max(len(x) for x in experts)
        return torch.stack([torch.cat([x, x[-1:].expand(longest - len(x), -1)]) for x in experts])
