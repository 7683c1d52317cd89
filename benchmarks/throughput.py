"""End-to-end throughput on Hopper-v5: raw stepping, TorchRL collection, plain PPO and MAAD-AIL.

    python benchmarks/throughput.py [--iterations 5] [--output benchmarks/throughput.txt]

All four are measured in ONE run on the same machine, at the paper's PPO settings (2048 frames per
batch, 10 epochs x 32 minibatches of 64), so their ratios are comparable even on a shared machine.
PPO and MAAD-AIL go through the recipe wiring (recipes/train.py's ``build_trainer``), evaluation off.
"""
from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "recipes"))
sys.path.insert(0, str(ROOT / "benchmarks"))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from env_throughput import raw_gym_fps  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402

ENV = "Hopper-v5"
PAPER_PPO = ["ppo.epochs=10", "ppo.minibatch_size=64", "collector.frames_per_batch=2048"]


class _Capture:
    """A logger that keeps every scalar, to read the loop's own timings."""

    def __init__(self):
        self.rows: list[dict] = []

    def log_scalar(self, name, value, step=None):
        if not self.rows or self.rows[-1].get("_step") != step:
            self.rows.append({"_step": step})
        self.rows[-1][name] = value


def _cfg(method: str, demos: Path, out: Path, iterations: int, extra=()):
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "configs"), version_base="1.3"):
        return compose(
            config_name="config",
            overrides=[
                f"method={method}", "env=hopper", f"demos={demos}", f"output_dir={out}",
                f"collector.total_frames={2048 * (iterations + 1)}", "logger.backend=none", "progress=false",
                "checkpoint.every_frames=100_000_000", *PAPER_PPO, *extra,
            ],
        )


def collection_fps(cfg, iterations: int) -> float:
    import builders

    torch.manual_seed(0)
    probe = builders.make_env(cfg.env.id)
    obs_dim, act_dim = builders.env_dims(probe)
    probe.close()
    _, actor, _ = builders.build_networks(cfg, obs_dim, act_dim, "cpu")
    collector, _ = builders.build_collector(cfg, actor, "cpu")
    it = iter(collector)
    next(it)  # warm-up
    start = time.perf_counter()
    frames = sum(next(it).batch_size.numel() for _ in range(iterations))
    elapsed = time.perf_counter() - start
    collector.shutdown()
    return frames / elapsed


def trainer_fps(cfg) -> tuple[float, dict]:
    import train

    torch.manual_seed(0)
    if cfg.speedups:
        from torchrl_maad import speedups

        speedups.enable()
    trainer, closers = train.build_trainer(cfg, Path(cfg.output_dir), evaluate=False)
    capture = _Capture()
    trainer.logger = capture
    try:
        trainer.train()
    finally:
        for close in closers:
            close()
    rows = capture.rows[1:]  # the first iteration is the warm-up
    seconds = {k: float(np.mean([r[k] for r in rows if k in r])) for k in rows[0] if k.startswith("time/")}
    total = sum(v for k, v in seconds.items() if k != "time/fps")
    return 2048 / total, seconds


def ensure_demos(path: Path | None, tmp: Path) -> Path:
    """Real expert demos if shipped; otherwise 16,000 random-policy transitions (speed is the same)."""
    if path is not None and path.exists():
        return path
    from torchrl_maad.data import ExpertDemos
    from torchrl_maad.envs import make_env

    env = make_env(ENV, seed=0)
    episodes, frames = [], 0
    with torch.no_grad():
        while frames < 16_000:
            ep = env.rollout(1000, break_when_any_done=True)
            episodes.append(ep)
            frames += ep.batch_size.numel()
    env.close()
    demos = ExpertDemos.from_episodes(episodes, env_id=ENV, suite="gymnasium", random_returns=[0.0])
    return demos.save(tmp / "random_hopper.npz")


def main(argv=None) -> str:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--iterations", type=int, default=5, help="timed PPO iterations (after one warm-up)")
    p.add_argument("--num-envs", type=int, default=None, help="override collector.num_envs")
    p.add_argument("--output", type=Path, default=ROOT / "benchmarks" / "throughput.txt")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    extra = [f"collector.num_envs={args.num_envs}"] if args.num_envs else []
    load_start = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        demos = ensure_demos(ROOT / "demos" / f"{ENV}.npz", tmp)
        raw = raw_gym_fps(ENV, 20_000)
        collect = collection_fps(_cfg("ppo", demos, tmp / "c", args.iterations, extra), args.iterations)
        ppo, ppo_t = trainer_fps(_cfg("ppo", demos, tmp / "ppo", args.iterations, extra))
        ail, ail_t = trainer_fps(_cfg("maad-ail", demos, tmp / "ail", args.iterations, extra))
    cfg = _cfg("maad-ail", demos, Path("."), args.iterations, extra)
    lines = [
        "Throughput on Hopper-v5 (frames = env interactions, all envs together)",
        f"command : python benchmarks/throughput.py {' '.join(argv or sys.argv[1:])}".rstrip(),
        f"date    : {datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')}",
        f"machine : nproc={os.cpu_count()}, {platform.processor() or platform.machine()}, "
        f"load avg {load_start[0]:.2f} at start, {os.getloadavg()[0]:.2f} at end (shared cores)",
        f"versions: torch {torch.__version__}, torch threads 1, numpy {np.__version__}",
        f"settings: {cfg.collector.num_envs} envs (make_env default vectorisation), 2048 frames/batch, "
        f"{cfg.ppo.epochs} epochs x {2048 // cfg.ppo.minibatch_size} minibatches of {cfg.ppo.minibatch_size}; "
        f"MAAD-AIL: IDM until convergence (patience {cfg.idm.patience}), KL on {cfg.regularizer.batch_size} "
        f"expert transitions per minibatch, {cfg.discriminator.epochs} D pass over the subsampled demos; "
        f"demos: {'shipped expert file' if 'random_hopper' not in str(demos) else 'random-policy stand-in'}",
        "",
        f"{'setting':<40}{'frames/s':>10}{'x raw':>8}",
        f"{'raw gymnasium step, random actions':<40}{raw:>10.0f}{1.0:>8.3f}",
        f"{'TorchRL collection alone':<40}{collect:>10.0f}{collect / raw:>8.3f}",
        f"{'ppo (end to end)':<40}{ppo:>10.0f}{ppo / raw:>8.3f}",
        f"{'maad-ail (end to end)':<40}{ail:>10.0f}{ail / raw:>8.3f}",
        "",
        f"MAAD extras on top of plain ppo: {ppo / ail - 1:+.1%} time per frame",
        "seconds per 2048-frame iteration: "
        + "; ".join(f"ppo {k[5:]} {v:.2f}" for k, v in ppo_t.items() if k != "time/fps")
        + " | " + "; ".join(f"maad-ail {k[5:]} {v:.2f}" for k, v in ail_t.items() if k != "time/fps"),
        f"targets: maad-ail >= 0.2 x raw ({'met' if ail / raw >= 0.2 else 'NOT met'}); "
        f"extras <= 30% ({'met' if ppo / ail - 1 <= 0.3 else 'NOT met'})",
    ]
    text = "\n".join(lines) + "\n"
    args.output.write_text(text)
    print(text)
    return text


if __name__ == "__main__":
    main()
