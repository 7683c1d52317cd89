"""Soft Actor-Critic on the env reward: a second expert trainer, next to the PPO one.

PPO needs many millions of frames to reach expert returns on some dm_control tasks
(walker-walk, quadruped-walk, ...); SAC gets there in far fewer env interactions. The trainer
is TorchRL throughout: :class:`~torchrl.objectives.SACLoss` (v2: two Q nets, target Q nets,
automatic entropy tuning), :class:`~torchrl.objectives.SoftUpdate`, a
:class:`~torchrl.data.ReplayBuffer` on a :class:`~torchrl.data.LazyTensorStorage` and a
:class:`~torchrl.collectors.Collector`. Its outputs are the PPO trainer's (``eval.csv`` with the
same columns, ``best.pt``, ``checkpoint.pt``, ``learning_curve.png``, ``final.json``), so
``recipes/make_demos.py`` and the analysis tools read either.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torch import nn

from torchrl_maad.trainers import checkpoint as ckpt
from torchrl_maad.trainers.loop import History, OnlineTrainer, episode_stats

__all__ = ["SACConfig", "SACParts", "SACTrainer", "TRANSITION_KEYS"]

# What the replay buffer keeps of each collected step: s, a, r, s' and the end flags. SACLoss
# bootstraps through ("next", "terminated") only, so time-limit truncations keep their target.
TRANSITION_KEYS = (
    "observation",
    "action",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
    ("next", "truncated"),
)


@dataclass
class SACConfig:
    """The SAC loop's scalar settings (budgets in env interactions, all envs together).

    Attributes:
        total_frames: env interactions to train for.
        init_random_frames: no gradient step before the buffer holds this many transitions. In a
            fresh run the collector acts uniformly at random for these frames; after a resume
            (the buffer is not checkpointed) the current policy refills them.
        batch_size: transitions per gradient step.
        updates_per_batch: gradient steps after each collected batch; ``None`` is one per
            collected frame (update-to-data ratio 1).
        eval_every_frames, eval_episodes, final_eval_episodes, eval_max_steps: evaluation.
        checkpoint_every_frames: period of ``checkpoint.pt``.

    Examples:
        >>> SACConfig(total_frames=1_000_000).batch_size
        256
        >>> SACConfig(total_frames=0)
        Traceback (most recent call last):
        ...
        ValueError: total_frames and batch_size must be positive, got total_frames=0, batch_size=256.
    """

    total_frames: int
    init_random_frames: int = 10_000
    batch_size: int = 256
    updates_per_batch: int | None = None
    eval_every_frames: int = 50_000
    eval_episodes: int = 10
    final_eval_episodes: int = 50
    eval_max_steps: int = 1000
    checkpoint_every_frames: int = 100_000

    def __post_init__(self):
        if self.total_frames <= 0 or self.batch_size <= 0:
            raise ValueError(
                f"total_frames and batch_size must be positive, got total_frames={self.total_frames}, "
                f"batch_size={self.batch_size}."
            )
        if self.init_random_frames < 0 or (self.updates_per_batch is not None and self.updates_per_batch < 0):
            raise ValueError("init_random_frames and updates_per_batch must not be negative.")


@dataclass
class SACParts:
    """The actor, ``SACLoss`` (which holds the two Q nets, their targets and ``log_alpha``),
    the target updater, the three optimisers and the replay buffer."""

    actor: nn.Module
    loss: nn.Module
    target_updater: object
    actor_optimizer: torch.optim.Optimizer
    qvalue_optimizer: torch.optim.Optimizer
    alpha_optimizer: torch.optim.Optimizer
    replay_buffer: object


class SACTrainer(OnlineTrainer):
    """Collect a batch; store it in the replay buffer; ``updates_per_batch`` SAC steps; evaluate.

    Each gradient step samples ``batch_size`` transitions, backpropagates
    ``loss_actor + loss_qvalue + loss_alpha`` (the three terms touch disjoint parameters:
    SACLoss detaches the Q nets in the actor loss and the log-prob in the alpha loss), steps the
    three Adam optimisers and moves the target Q nets by ``SoftUpdate``.

    Evaluation, ``eval.csv``, ``best.pt``, the learning curve, ``final.json``, logging and the
    checkpoint cadence are those of :class:`~torchrl_maad.trainers.imitation.ImitationTrainer`.

    .. note:: The replay buffer is **not** checkpointed (up to millions of transitions, written
       every ``checkpoint_every_frames``). A resumed run starts with an empty buffer and makes no
       gradient step until the (current) policy has refilled ``init_random_frames`` transitions;
       those interactions count in ``frames``. Networks, target nets, ``log_alpha``, optimisers,
       counters, RNG states and the elapsed wall-clock are all restored.

    Args:
        collector: a TorchRL collector running ``parts.actor`` (``total_frames=-1``: the loop
            stops), with ``init_random_frames`` random frames for a fresh run.
        parts (SACParts): networks, loss, optimisers, replay buffer.
        config (SACConfig): budgets.

    Keyword Args:
        eval_env: env for evaluation rollouts; ``None`` skips evaluation.
        logger: a TorchRL logger (``log_scalar(name, value, step)``), or ``None``.
        output_dir (Path): checkpoints, ``eval.csv`` and the learning-curve PNG.
        reference_returns (tuple, optional): ``(expert, random)`` returns for normalisation.
        progress (bool): show a tqdm bar. Defaults to ``True``.
        title (str, optional): the learning-curve title. Defaults to ``"sac"``.

    Examples:
        >>> from torchrl_maad.trainers.sac import SACConfig
        >>> config = SACConfig(total_frames=400, init_random_frames=200, updates_per_batch=4)
        >>> config.updates_per_batch
        4

        The recipe builds everything from a config (``recipes/builders.py``, ``build_sac_trainer``):
        ``python recipes/train.py method=sac env=walker-walk``.
    """

    method_name = "sac"

    def __init__(
        self,
        collector,
        parts: SACParts,
        config: SACConfig,
        *,
        eval_env=None,
        logger=None,
        output_dir: str | Path = ".",
        reference_returns: tuple[float, float] | None = None,
        progress: bool = True,
        title: str | None = None,
    ) -> None:
        self._init_run(self.method_name, collector, config, eval_env=eval_env, logger=logger, output_dir=output_dir,
                       reference_returns=reference_returns, progress=progress, title=title)
        self.parts = parts
        self.updates = 0  # gradient steps, summed over resumed sessions

    postfix_keys = OnlineTrainer.postfix_keys + (("sac/alpha", "alpha", ".3f"), ("time/updates_per_s", "upd/s", ".0f"))

    @property
    def policy(self) -> nn.Module:
        return self.parts.actor

    def _summary(self) -> dict:
        return {"updates": self.updates}

    # ------------------------------------------------------------------ one iteration
    def _iteration(self, batch: TensorDictBase) -> dict[str, float]:
        self.iteration += 1
        self.frames += batch.batch_size.numel()
        logs = episode_stats(batch)
        tic = time.perf_counter()
        buffer = self.parts.replay_buffer
        buffer.extend(batch.select(*TRANSITION_KEYS).reshape(-1))
        logs["time/extend"] = time.perf_counter() - tic
        logs["buffer/size"] = len(buffer)
        if len(buffer) >= max(self.config.init_random_frames, 1):
            n = self.config.updates_per_batch
            n = batch.batch_size.numel() if n is None else n
            tic = time.perf_counter()
            logs.update(self._update(n))
            update_time = time.perf_counter() - tic
            logs["time/update"] = update_time
            if n:
                logs["time/updates_per_s"] = n / max(update_time, 1e-9)
        logs["sac/updates"] = self.updates
        return logs

    def _update(self, num_updates: int) -> dict[str, float]:
        """``num_updates`` SAC gradient steps; the mean of the loss outputs (one synchronisation)."""
        p = self.parts
        optimizers = (p.actor_optimizer, p.qvalue_optimizer, p.alpha_optimizer)
        sums: dict[str, torch.Tensor] = {}
        for _ in range(num_updates):
            out = p.loss(p.replay_buffer.sample(self.config.batch_size))
            loss = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
            for opt in optimizers:
                opt.zero_grad(set_to_none=True)
            loss.backward()
            for opt in optimizers:
                opt.step()
            p.target_updater.step()
            self.updates += 1
            for key, value in out.items():
                value = value.detach()
                sums[key] = sums[key] + value if key in sums else value
        return {f"sac/{k}": v.item() / num_updates for k, v in sums.items()}

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        """Everything but the replay buffer (see the class note)."""
        p = self.parts
        return {
            "method": self.method_name,
            "frames": self.frames,
            "iteration": self.iteration,
            "updates": self.updates,
            "elapsed": self.elapsed,
            "next_eval": self._next_eval,
            "next_checkpoint": self._next_checkpoint,
            "history": asdict(self.history),
            "config": asdict(self.config),
            "normalizer": None,  # SAC reads raw observations
            "actor": p.actor.state_dict(),
            # Q nets, their targets, log_alpha and the target entropy live in the loss module.
            "loss": p.loss.state_dict(),
            "alpha": float(p.loss.log_alpha.detach().exp()),
            "actor_optimizer": p.actor_optimizer.state_dict(),
            "qvalue_optimizer": p.qvalue_optimizer.state_dict(),
            "alpha_optimizer": p.alpha_optimizer.state_dict(),
            "rng": ckpt.rng_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        if state.get("method") != self.method_name:
            raise ValueError(f"checkpoint is a {state.get('method')!r} run, this is {self.method_name!r}.")
        p = self.parts
        self.frames, self.iteration = state["frames"], state["iteration"]
        self.updates, self.elapsed = state["updates"], state.get("elapsed", 0.0)
        self._next_eval, self._next_checkpoint = state["next_eval"], state["next_checkpoint"]
        self.history = History(**state["history"])
        p.loss.load_state_dict(state["loss"])  # also the actor's parameters (the same tensors)
        p.actor.load_state_dict(state["actor"])
        p.actor_optimizer.load_state_dict(state["actor_optimizer"])
        p.qvalue_optimizer.load_state_dict(state["qvalue_optimizer"])
        p.alpha_optimizer.load_state_dict(state["alpha_optimizer"])
        ckpt.set_rng_state(state["rng"])
