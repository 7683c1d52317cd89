"""End-to-end throughput on Hopper-v5: raw stepping, TorchRL collection, plain PPO and MAAD-AIL.

    python benchmarks/throughput.py [--iterations 5] [--rounds 3] [--num-envs N] [--override KEY=VALUE]

All settings are measured in ONE run on the same machine, at the paper's PPO settings (2048 frames per
batch, 10 epochs x 32 minibatches of 64), so their ratios are comparable even on a shared machine.
PPO and MAAD-AIL go through the recipe wiring (recipes/train.py's ``build_trainer``), evaluation off,
at the recipes' defaults, and for comparison without compilation, with a KL batch of 64 and with 16 envs.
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


# The trainer settings timed in every round: key, label, method, extra overrides. First the recipes'
# defaults, then variants that show what compilation, the KL batch and the env count each change.
SETTINGS = (
    ("ppo", "ppo (end to end)", "ppo", ()),
    ("ail", "maad-ail (end to end)", "maad-ail", ()),
    ("ppo_eager", "ppo, compile=false", "ppo", ("compile=false",)),
    ("ail_eager", "maad-ail, compile=false", "maad-ail", ("compile=false",)),
    ("ail_kl64", "maad-ail, regularizer.batch_size=64", "maad-ail", ("regularizer.batch_size=64",)),
    ("ppo_16", "ppo, collector.num_envs=16", "ppo", ("collector.num_envs=16",)),
    ("ail_16", "maad-ail, collector.num_envs=16", "maad-ail", ("collector.num_envs=16",)),
)


def _median(values) -> float:
    return float(np.median(values))


def main(argv=None) -> str:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--iterations", type=int, default=5, help="timed PPO iterations per run (after one warm-up)")
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds of all four settings; medians reported")
    p.add_argument("--num-envs", type=int, default=None, help="collector.num_envs of both (default: maad-ail's)")
    p.add_argument("--override", action="append", default=[], help="extra Hydra override for ppo and maad-ail")
    p.add_argument("--output", type=Path, default=ROOT / "benchmarks" / "throughput.txt")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    if args.num_envs is None:  # maad-ail's default, for both: the ppo recipe pins its experts' 8
        args.num_envs = _cfg("maad-ail", Path("demos.npz"), Path("."), 1).collector.num_envs
    extra = [f"collector.num_envs={args.num_envs}", *args.override]
    load_start = os.getloadavg()
    runs: dict[str, list[float]] = {k: [] for k in ("raw", "collect", *(s[0] for s in SETTINGS))}
    timings: dict[str, list[dict]] = {s[0]: [] for s in SETTINGS}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        demos = ensure_demos(ROOT / "demos" / f"{ENV}.npz", tmp)
        # Interleaved, so that a slow spell of the shared machine hits every setting alike.
        for r in range(args.rounds):
            runs["raw"].append(raw_gym_fps(ENV, 20_000))
            runs["collect"].append(collection_fps(_cfg("ppo", demos, tmp / f"c{r}", args.iterations, extra), args.iterations))
            for key, _, method, more in SETTINGS:
                fps, seconds = trainer_fps(_cfg(method, demos, tmp / f"{key}{r}", args.iterations, [*extra, *more]))
                runs[key].append(fps)
                timings[key].append(seconds)
    cfg = _cfg("maad-ail", demos, Path("."), args.iterations, extra)
    raw, collect, ppo, ail = (_median(runs[k]) for k in ("raw", "collect", "ppo", "ail"))

    def ratio_per_round(num_key, den_key):
        """Frames/s of ``num_key`` over ``den_key``, round by round (both measured in the same round)."""
        return [n / d for n, d in zip(runs[num_key], runs[den_key])]

    def extras_of(ppo_key, ail_key):  # time per frame added on top of ppo: fps ratio minus one
        return _median([r - 1 for r in ratio_per_round(ppo_key, ail_key)])

    def speedup(slow_key, fast_key):
        return _median(ratio_per_round(fast_key, slow_key))

    extras = [r - 1 for r in ratio_per_round("ppo", "ail")]
    ratios = ratio_per_round("ail", "raw")
    ppo_t, ail_t = ({k: _median([t[k] for t in timings[m]]) for k in timings[m][0]} for m in ("ppo", "ail"))
    ppo_total = ppo_t["time/ppo"] + ppo_t["time/collect"]
    added = sum(ail_t.get(k, 0.0) for k in ("time/idm", "time/reward", "time/discriminator"))
    attributed = (added + ail_t["time/ppo"] - ppo_t["time/ppo"]) / ppo_total
    lines = [
        "Throughput on Hopper-v5 (frames = env interactions, all envs together)",
        f"command : python benchmarks/throughput.py {' '.join(argv or sys.argv[1:])}".rstrip(),
        f"date    : {datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')}",
        f"machine : nproc={os.cpu_count()}, {platform.processor() or platform.machine()}, "
        f"load avg {load_start[0]:.2f} at start, {os.getloadavg()[0]:.2f} at end (shared cores)",
        f"versions: torch {torch.__version__}, torch threads 1, numpy {np.__version__}; "
        f"defaults: compile={cfg.compile}, the first (compiling) iteration untimed",
        f"settings: {cfg.collector.num_envs} envs (make_env default vectorisation), 2048 frames/batch, "
        f"{cfg.ppo.epochs} epochs x {2048 // cfg.ppo.minibatch_size} minibatches of {cfg.ppo.minibatch_size}; "
        f"MAAD-AIL: IDM until convergence (patience {cfg.idm.patience}), KL on {cfg.regularizer.batch_size} "
        f"expert transitions per minibatch, {cfg.discriminator.epochs} D pass over the subsampled demos; "
        f"demos: {'shipped expert file' if 'random_hopper' not in str(demos) else 'random-policy stand-in'}",
        "",
        f"medians over {args.rounds} interleaved rounds of {args.iterations} timed iterations each; "
        f"overrides: {' '.join(extra) or 'none'}",
        "",
        f"{'setting':<40}{'frames/s':>10}{'x raw':>8}   per round (frames/s)",
        *(
            f"{name:<40}{v:>10.0f}{v / raw:>8.3f}   " + " ".join(f"{x:.0f}" for x in runs[k])
            for name, k, v in (
                ("raw gymnasium step, random actions", "raw", raw),
                ("TorchRL collection alone", "collect", collect),
                *((label, key, _median(runs[key])) for key, label, _, _ in SETTINGS),
            )
        ),
        "",
        f"MAAD extras on top of plain ppo: {_median(extras):+.1%} time per frame (median of the rounds: "
        + ", ".join(f"{e:+.1%}" for e in extras) + ")",
        # The same split from the loop's own phase timings: collection does identical work in both,
        # so what maad-ail adds is its IDM, reward and discriminator phases plus the KL inside PPO's.
        f"MAAD extras from the phase timings (less sensitive to the machine's noise): {attributed:+.1%} "
        f"(IDM {ail_t.get('time/idm', 0):.2f} s + reward {ail_t.get('time/reward', 0):.2f} s + discriminator "
        f"{ail_t.get('time/discriminator', 0):.2f} s + KL inside PPO {ail_t['time/ppo'] - ppo_t['time/ppo']:.2f} s, "
        f"over ppo's {ppo_total:.2f} s per iteration)",
        "variants (medians of the per-round ratios): "
        f"compile=true is {speedup('ail_eager', 'ail'):.2f}x as fast as compile=false for maad-ail and "
        f"{speedup('ppo_eager', 'ppo'):.2f}x for ppo (extras with compile=false: {extras_of('ppo_eager', 'ail_eager'):+.1%}); "
        f"{args.num_envs} envs are {speedup('ail_16', 'ail'):.2f}x as fast as 16 for maad-ail, "
        f"{speedup('ppo_16', 'ppo'):.2f}x for ppo; "
        f"extras with regularizer.batch_size=64: {extras_of('ppo', 'ail_kl64'):+.1%} end to end, "
        f"maad-ail at {_median(ratio_per_round('ail_kl64', 'raw')):.3f}x raw",
        "maad-ail / raw per round: " + ", ".join(f"{x:.3f}" for x in ratios),
        "seconds per 2048-frame iteration: "
        + "; ".join(f"ppo {k[5:]} {v:.2f}" for k, v in ppo_t.items() if k != "time/fps")
        + " | " + "; ".join(f"maad-ail {k[5:]} {v:.2f}" for k, v in ail_t.items() if k != "time/fps"),
        f"targets (on the medians): maad-ail >= 0.2 x raw ({'met' if ail / raw >= 0.2 else 'NOT met'}); "
        f"extras <= 30% (end to end: {'met' if _median(extras) <= 0.3 else 'NOT met'}; "
        f"by phase timings: {'met' if attributed <= 0.3 else 'NOT met'})",
    ]
    text = "\n".join(lines) + "\n"
    args.output.write_text(text)
    print(text)
    return text


if __name__ == "__main__":
    main()
