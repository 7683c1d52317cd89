"""What every online trainer shares: the collect/update loop, evaluation, records and checkpoints."""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tensordict import TensorDictBase
from torch import nn
from tqdm import tqdm

from torchrl_maad.trainers import checkpoint as ckpt
from torchrl_maad.trainers.evaluation import evaluate_policy, normalized_return

__all__ = ["History", "OnlineTrainer", "episode_stats"]


@dataclass
class History:
    frames: list[int] = field(default_factory=list)
    mean_action_return: list[float] = field(default_factory=list)
    sampled_return: list[float] = field(default_factory=list)
    normalized_return: list[float] = field(default_factory=list)


def episode_stats(batch: TensorDictBase) -> dict[str, float]:
    """Mean return and length of the training episodes that end in ``batch`` (``RewardSum``)."""
    nxt = batch.get("next")
    done = nxt.get("done")
    if "episode_reward" not in nxt.keys() or not done.any():
        return {}
    logs = {"train/episode_return": nxt.get("episode_reward")[done].mean().item()}
    if "step_count" in nxt.keys():
        logs["train/episode_length"] = nxt.get("step_count")[done].float().mean().item()
    return logs


class OnlineTrainer:
    """The loop around a collector: ``for batch: _iteration(batch)``, then evaluate, log, checkpoint.

    Subclasses set the attributes below in ``__init__`` (via :meth:`_init_run`) and implement
    :meth:`_iteration`, :meth:`state_dict` and :meth:`load_state_dict`; :attr:`policy` is the
    module evaluated. ``config`` needs ``total_frames``, ``eval_every_frames``, ``eval_episodes``,
    ``final_eval_episodes``, ``eval_max_steps`` and ``checkpoint_every_frames``.

    Evaluation runs every ``eval_every_frames`` with the mean action and with sampled actions,
    writes ``eval.csv`` and ``learning_curve.png``, keeps ``best.pt`` (the best mean-action
    return: returns can fall late in training) and, at the end, ``final.json``. A crash or Ctrl-C
    leaves a resumable ``checkpoint.pt`` behind; :meth:`request_stop` stops between iterations.
    """

    #: (log key, bar label, format) shown in the progress bar.
    postfix_keys: tuple[tuple[str, str, str], ...] = (
        ("eval/return_mean_action", "eval", ".1f"),
        ("train/episode_return", "ret", ".1f"),
    )

    def _init_run(self, name, collector, config, *, eval_env, logger, output_dir, reference_returns, progress, title):
        self.name = name
        self.collector = collector
        self.config = config
        self.eval_env = eval_env
        self.logger = logger
        self.output_dir = Path(output_dir)
        self.reference_returns = reference_returns
        self.progress = progress
        self.title = title or name
        self.frames = 0
        self.iteration = 0
        self.elapsed = 0.0  # wall-clock seconds of training, summed over resumed sessions
        self.history = History()
        self._next_eval = config.eval_every_frames
        self._next_checkpoint = config.checkpoint_every_frames
        self._stop_reason: str | None = None

    def request_stop(self, reason: str = "stop requested") -> None:
        """Stop at the end of the current iteration: write the checkpoint, then raise ``KeyboardInterrupt(reason)``.

        Safe to call from a signal handler. Unlike an exception raised wherever the signal lands
        (possibly inside TorchRL or tensordict code that cannot unwind from it), the run stops
        between iterations, with its state complete.
        """
        self._stop_reason = reason

    @property
    def stop_requested(self) -> bool:
        """Whether :meth:`request_stop` was called."""
        return self._stop_reason is not None

    @property
    def policy(self) -> nn.Module:
        raise NotImplementedError

    def _iteration(self, batch: TensorDictBase) -> dict[str, float]:
        raise NotImplementedError

    def state_dict(self) -> dict:
        raise NotImplementedError

    def _summary(self) -> dict:
        """Extra entries of ``final.json``."""
        return {}

    # ------------------------------------------------------------------ the loop
    def train(self) -> History:
        cfg = self.config
        bar = tqdm(total=cfg.total_frames, initial=self.frames, unit="frames", disable=not self.progress,
                   dynamic_ncols=True, desc=self.name)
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
                if not self.stop_requested:  # evaluations can be long: a stop skips this one
                    self._maybe_evaluate(logs)
                self._log(logs)
                bar.update(batch.batch_size.numel())
                bar.set_postfix(self._postfix(logs, fps), refresh=False)
                if self.frames >= self._next_checkpoint:
                    self.save_checkpoint()
                    while self._next_checkpoint <= self.frames:
                        self._next_checkpoint += cfg.checkpoint_every_frames
                if self.stop_requested:
                    raise KeyboardInterrupt(self._stop_reason)  # the handler below writes the checkpoint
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
        """Returns with the mean action and with sampled actions (the released code evaluated sampled)."""
        cfg = self.config
        runs = {
            mode: evaluate_policy(self.eval_env, self.policy, episodes=episodes, deterministic=mode == "mean",
                                  max_steps=cfg.eval_max_steps)
            for mode in ("mean", "sampled")
        }
        mean_return, sampled_return = float(runs["mean"].mean()), float(runs["sampled"].mean())
        logs = {
            f"{prefix}/return_mean_action": mean_return,
            f"{prefix}/return_mean_action_std": float(runs["mean"].std()),
            f"{prefix}/return_sampled": sampled_return,
        }
        norm = math.nan
        if self.reference_returns is not None:
            norm = normalized_return(mean_return, *self.reference_returns)
            logs[f"{prefix}/normalized_return"] = norm
            logs[f"{prefix}/normalized_return_sampled"] = normalized_return(sampled_return, *self.reference_returns)
        if prefix == "eval":
            h = self.history
            h.frames.append(self.frames)
            h.mean_action_return.append(mean_return)
            h.sampled_return.append(sampled_return)
            h.normalized_return.append(norm)
            self._write_history()
            if mean_return >= max(h.mean_action_return):
                ckpt.save_atomic(self.state_dict(), self.output_dir / "best.pt")
        return logs

    def final_evaluation(self) -> dict[str, float]:
        if self.eval_env is None:
            return {}
        logs = self.evaluate(self.config.final_eval_episodes, prefix="final")
        self._log(logs)
        summary = {"frames": self.frames, "wall_clock_s": round(self.elapsed, 1), **self._summary(), **logs}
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

    # ------------------------------------------------------------------ records
    def _log(self, logs: dict[str, float]) -> None:
        if self.logger is None:
            return
        for name, value in logs.items():
            if value is not None and np.isfinite(value):
                self.logger.log_scalar(name, float(value), step=self.frames)

    def _postfix(self, logs: dict, fps: float) -> dict:
        post = {"fps": f"{fps:.0f}"}
        for key, name, fmt in self.postfix_keys:
            if key in logs:
                post[name] = f"{logs[key]:{fmt}}"
        return post

    def save_checkpoint(self) -> Path:
        return ckpt.save_atomic(self.state_dict(), self.output_dir / "checkpoint.pt")
