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

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn
from tqdm import tqdm

from torchrl_maad.trainers import checkpoint as ckpt
from torchrl_maad.trainers.evaluation import evaluate_policy, normalized_return
from torchrl_maad.trainers.imitation import History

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


class SACTrainer:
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
        self.collector = collector
        self.parts = parts
        self.config = config
        self.eval_env = eval_env
        self.logger = logger
        self.output_dir = Path(output_dir)
        self.reference_returns = reference_returns
        self.progress = progress
        self.title = title or self.method_name
        self.frames = 0
        self.iteration = 0
        self.updates = 0  # gradient steps, summed over resumed sessions
        self.elapsed = 0.0  # wall-clock seconds of training, summed over resumed sessions
        self.history = History()
        self._next_eval = config.eval_every_frames
        self._next_checkpoint = config.checkpoint_every_frames

    # ------------------------------------------------------------------ the loop
    def train(self) -> History:
        cfg = self.config
        bar = tqdm(total=cfg.total_frames, initial=self.frames, unit="frames", disable=not self.progress,
                   dynamic_ncols=True, desc=self.method_name)
        if self.frames == 0 and self.eval_env is not None:
            self._log(self.evaluate(cfg.eval_episodes))  # the starting point of the curve
        start, start_frames, start_elapsed = time.perf_counter(), self.frames, self.elapsed
        collect_start = start
        try:
            for batch in self.collector:
                collect_time = time.perf_counter() - collect_start
                logs = self._iteration(batch)
                logs["time/collect"] = collect_time
                self.elapsed = start_elapsed + time.perf_counter() - start
                fps = (self.frames - start_frames) / max(time.perf_counter() - start, 1e-9)
                logs["time/fps"] = fps
                self._maybe_evaluate(logs)
                self._log(logs)
                bar.update(batch.batch_size.numel())
                bar.set_postfix(self._postfix(logs, fps), refresh=False)
                if self.frames >= self._next_checkpoint:
                    self.save_checkpoint()
                    while self._next_checkpoint <= self.frames:
                        self._next_checkpoint += cfg.checkpoint_every_frames
                if self.frames >= cfg.total_frames:
                    break
                collect_start = time.perf_counter()
        except BaseException:
            # Keep what was learned: a crash or Ctrl-C leaves a resumable checkpoint behind.
            self.save_checkpoint()
            raise
        finally:
            bar.close()
        self.save_checkpoint()
        self.final_evaluation()
        return self.history

    def _iteration(self, batch: TensorDictBase) -> dict[str, float]:
        self.iteration += 1
        self.frames += batch.batch_size.numel()
        logs = _episode_stats(batch)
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

    # ------------------------------------------------------------------ evaluation
    def _maybe_evaluate(self, logs: dict) -> None:
        if self.eval_env is None or self.frames < self._next_eval:
            return
        while self._next_eval <= self.frames:
            self._next_eval += self.config.eval_every_frames
        tic = time.perf_counter()
        logs.update(self.evaluate(self.config.eval_episodes))
        logs["time/eval"] = time.perf_counter() - tic

    def evaluate(self, episodes: int, prefix: str = "eval") -> dict[str, float]:
        """Returns with the deterministic action ``tanh(loc)`` and with sampled actions."""
        actor, cfg = self.parts.actor, self.config
        mean_ret = evaluate_policy(self.eval_env, actor, episodes=episodes, deterministic=True, max_steps=cfg.eval_max_steps)
        sampled = evaluate_policy(self.eval_env, actor, episodes=episodes, deterministic=False, max_steps=cfg.eval_max_steps)
        logs = {
            f"{prefix}/return_mean_action": float(mean_ret.mean()),
            f"{prefix}/return_mean_action_std": float(mean_ret.std()),
            f"{prefix}/return_sampled": float(sampled.mean()),
        }
        norm = math.nan
        if self.reference_returns is not None:
            norm = normalized_return(float(mean_ret.mean()), *self.reference_returns)
            logs[f"{prefix}/normalized_return"] = norm
            logs[f"{prefix}/normalized_return_sampled"] = normalized_return(float(sampled.mean()), *self.reference_returns)
        if prefix == "eval":
            h = self.history
            h.frames.append(self.frames)
            h.mean_action_return.append(float(mean_ret.mean()))
            h.sampled_return.append(float(sampled.mean()))
            h.normalized_return.append(norm)
            self._write_history()
            if float(mean_ret.mean()) >= max(h.mean_action_return):
                ckpt.save_atomic(self.state_dict(), self.output_dir / "best.pt")
        return logs

    def final_evaluation(self) -> dict[str, float]:
        if self.eval_env is None:
            return {}
        logs = self.evaluate(self.config.final_eval_episodes, prefix="final")
        self._log(logs)
        summary = {"frames": self.frames, "wall_clock_s": round(self.elapsed, 1), "updates": self.updates, **logs}
        (self.output_dir / "final.json").write_text(json.dumps(summary, indent=2))
        return logs

    def _write_history(self) -> None:
        from torchrl_maad.analysis.plots import plot_learning_curve

        h = self.history
        self.output_dir.mkdir(parents=True, exist_ok=True)
        rows = ["frames,return_mean_action,return_sampled,normalized_return"]
        rows += [f"{f},{m},{s},{n}" for f, m, s, n in zip(h.frames, h.mean_action_return, h.sampled_return, h.normalized_return)]
        (self.output_dir / "eval.csv").write_text("\n".join(rows) + "\n")
        plot_learning_curve(h, self.output_dir / "learning_curve.png", title=self.title,
                            reference_returns=self.reference_returns)

    # ------------------------------------------------------------------ logging
    def _log(self, logs: dict[str, float]) -> None:
        if self.logger is None:
            return
        for name, value in logs.items():
            if value is not None and np.isfinite(value):
                self.logger.log_scalar(name, float(value), step=self.frames)

    @staticmethod
    def _postfix(logs: dict, fps: float) -> dict:
        post = {"fps": f"{fps:.0f}"}
        for key, name, fmt in (
            ("eval/return_mean_action", "eval", ".1f"),
            ("train/episode_return", "ret", ".1f"),
            ("sac/alpha", "alpha", ".3f"),
            ("time/updates_per_s", "upd/s", ".0f"),
        ):
            if key in logs:
                post[name] = f"{logs[key]:{fmt}}"
        return post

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

    def save_checkpoint(self) -> Path:
        return ckpt.save_atomic(self.state_dict(), self.output_dir / "checkpoint.pt")


def _episode_stats(batch: TensorDictBase) -> dict[str, float]:
    """Mean return and length of the training episodes that end in ``batch`` (``RewardSum``)."""
    nxt = batch.get("next")
    done = nxt.get("done")
    if "episode_reward" not in nxt.keys() or not done.any():
        return {}
    logs = {"train/episode_return": nxt.get("episode_reward")[done].mean().item()}
    if "step_count" in nxt.keys():
        logs["train/episode_length"] = nxt.get("step_count")[done].float().mean().item()
    return logs
