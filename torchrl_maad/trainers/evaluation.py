"""Evaluation rollouts and normalised returns."""
from __future__ import annotations

import math

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type


def normalized_return(value: float, expert_return: float, random_return: float) -> float:
    """``(R - R_random) / (R_expert - R_random)``: 0 for the random policy, 1 for the expert."""
    span = expert_return - random_return
    if not math.isfinite(span) or abs(span) < 1e-8:
        raise ValueError(f"expert ({expert_return}) and random ({random_return}) returns must differ.")
    return (value - random_return) / span


@torch.no_grad()
def evaluate_policy(
    env: EnvBase,
    policy: TensorDictModuleBase,
    *,
    episodes: int = 10,
    deterministic: bool = True,
    max_steps: int = 1000,
) -> np.ndarray:
    """Returns of ``episodes`` full episodes of ``policy`` on ``env`` (mean action if ``deterministic``).

    ``env`` may be batched (``[N]``): episodes are then collected ``N`` at a time, counting each
    sub-env's first episode (the rollout runs ``max_steps`` steps, resetting finished sub-envs).
    """
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    n_env = max(1, env.batch_size.numel())
    returns: list[float] = []
    with set_exploration_type(mode):
        while len(returns) < episodes:
            rollout = env.rollout(max_steps, policy, break_when_any_done=n_env == 1)
            returns.extend(_first_episode_returns(rollout, n_env))
    return np.asarray(returns[:episodes])


def _first_episode_returns(rollout, n_env: int) -> list[float]:
    reward = rollout.get(("next", "reward")).reshape(n_env, -1)
    done = rollout.get(("next", "done")).reshape(n_env, -1)
    # Sum rewards up to (and including) each env's first done; after it, the env was not reset.
    first = done.float().cumsum(-1)
    before_end = (first - done.float()) < 1
    return (reward * before_end).sum(-1).tolist()
