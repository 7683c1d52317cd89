"""Benchmark: OT rewards of one 1000-step episode against 16 1000-step demos.

Compares ``ot_rewards(..., backend="torch")`` (one batched solve over the 16 pairs) with
the POT reference loop (``ot.dist`` + ``ot.sinkhorn`` per pair, float64), both with
cosine cost, ``reg=0.01`` and 100 iterations. States are Hopper-v5 observations (dim 11)
from random-action rollouts; as random-action episodes end after a few dozen steps, each
1000-step "episode" concatenates consecutive episodes (reset on termination) of one seed.

Run from the repository root::

    python benchmarks/ot_reward.py            # writes benchmarks/ot_reward.txt
    python benchmarks/ot_reward.py --repeats 3 --output /tmp/ot_reward.txt
"""
from __future__ import annotations

import argparse
import datetime
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import ot
import torch

from torchrl_maad.ot import ot_rewards

DEFAULT_OUTPUT = Path(__file__).resolve().with_name("ot_reward.txt")


def hopper_states(seed: int, steps: int) -> np.ndarray:
    """``steps`` Hopper-v5 observations under uniform random actions, resetting on episode end."""
    env = gym.make("Hopper-v5")
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    states = [obs]
    while len(states) < steps:
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        states.append(obs)
        if terminated or truncated:
            obs, _ = env.reset()
            if len(states) < steps:
                states.append(obs)
    env.close()
    return np.asarray(states[:steps], dtype=np.float64)


def timed(fns: dict, repeats: int) -> dict:
    """Times each callable ``repeats`` times, interleaved (one call of each per round), so
    that load from other processes on the shared cores hits all of them alike; returns
    ``{name: (median, all times, last output)}``."""
    times: dict = {name: [] for name in fns}
    outs: dict = {}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            outs[name] = fn()
            times[name].append(time.perf_counter() - start)
    return {name: (statistics.median(ts), ts, outs[name]) for name, ts in times.items()}


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def nproc() -> str:
    try:
        return subprocess.run(["nproc"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return str(os.cpu_count())


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--demos", type=int, default=16)
    parser.add_argument("--reg", type=float, default=0.01)
    parser.add_argument("--iters", type=int, default=100)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    agent_np = hopper_states(seed=0, steps=args.steps)
    experts_np = np.stack(
        [hopper_states(seed=100 + k, steps=args.steps) for k in range(args.demos)]
    )
    agent, experts = torch.from_numpy(agent_np), torch.from_numpy(experts_np)
    kwargs = dict(reg=args.reg, num_iters=args.iters, metric="cosine")

    kw1 = dict(kwargs, num_iters=1)
    fns = {
        "ours": lambda: ot_rewards(agent, experts, backend="torch", **kwargs),
        "pot": lambda: ot_rewards(agent, experts, backend="pot", **kwargs),
        # the same calls with a single iteration: (t - t1) * iters / (iters - 1) estimates
        # the time of the iterations alone, the rest is cost matrices, kernels, reductions
        "ours1": lambda: ot_rewards(agent, experts, backend="torch", **kw1),
        "pot1": lambda: ot_rewards(agent, experts, backend="pot", **kw1),
    }
    load_start = os.getloadavg()
    timed(fns, 1)  # warm-up (allocations, lazy imports)
    res = timed(fns, args.repeats)
    (t_ours, all_ours, r_ours), (t_pot, all_pot, r_pot) = res["ours"], res["pot"]
    t_ours1, t_pot1 = res["ours1"][0], res["pot1"][0]
    per_iter = lambda t, t1: (t - t1) / max(args.iters - 1, 1)  # noqa: E731
    load_end = os.getloadavg()
    diff = (r_ours - r_pot).abs().max().item()
    rel = diff / r_pot.abs().max().item()

    command = " ".join(shlex.quote(a) for a in [os.path.relpath(sys.executable), *sys.argv])
    fmt = lambda ts: ", ".join(f"{t * 1e3:.0f}" for t in ts)  # noqa: E731
    lines = [
        "OT reward benchmark: one episode vs demos, cosine cost, entropic Sinkhorn",
        f"command : {command}",
        f"date    : {datetime.datetime.now().astimezone().isoformat(timespec='seconds')}",
        f"machine : nproc={nproc()}, CPU: {cpu_model()}, {platform.platform()}",
        f"load    : 1/5/15-min load average {'/'.join(f'{x:.2f}' for x in load_start)} at start, "
        f"{'/'.join(f'{x:.2f}' for x in load_end)} at end (the 2 cores are shared)",
        f"versions: python {platform.python_version()}, torch {torch.__version__}, "
        f"POT {ot.__version__}, numpy {np.__version__}, gymnasium {gym.__version__}",
        f"threads : torch.set_num_threads({args.threads}); numpy/POT BLAS at its default "
        f"(OMP/OPENBLAS/MKL_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}/"
        f"{os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}/"
        f"{os.environ.get('MKL_NUM_THREADS', 'unset')})",
        f"data    : Hopper-v5 random-action rollouts (obs dim {agent.shape[-1]}), each "
        f"{args.steps}-step trajectory = consecutive episodes of one seed concatenated; "
        f"agent seed 0, demo seeds 100..{100 + args.demos - 1}",
        f"problem : 1 x {args.steps} agent steps vs {args.demos} x {args.steps} demo steps, "
        f"reg={args.reg}, {args.iters} iterations, float64",
        "ours    : ot_rewards(backend='torch'), one batched call "
        "(auto domain -> standard-domain float64 bmm), includes cost matrices",
        f"POT     : ot_rewards(backend='pot'): {args.demos} x (ot.dist + ot.sinkhorn("
        f"numItermax={args.iters}, stopThr=0)), includes cost matrices",
        "timing  : repeats interleaved (one call of each variant per round), after one warm-up "
        "round",
        "",
        f"ours median : {t_ours * 1e3:8.1f} ms   (repeats, ms: {fmt(all_ours)})",
        f"POT  median : {t_pot * 1e3:8.1f} ms   (repeats, ms: {fmt(all_pot)})",
        f"speed-up    : {t_pot / t_ours:8.2f} x (ratio of medians; of the fastest repeats: "
        f"{min(all_pot) / min(all_ours):.2f} x)",
        f"breakdown   : {args.iters} iterations ~ ours "
        f"{per_iter(t_ours, t_ours1) * args.iters * 1e3:.0f} ms"
        f" / POT {per_iter(t_pot, t_pot1) * args.iters * 1e3:.0f} ms; everything else ~ ours "
        f"{(t_ours1 - per_iter(t_ours, t_ours1)) * 1e3:.0f} ms / POT "
        f"{(t_pot1 - per_iter(t_pot, t_pot1)) * 1e3:.0f} ms (from medians with num_iters=1)",
        f"max |r_ours - r_pot| : {diff:.3e}   (relative to max |r|: {rel:.3e})",
        f"target (>= 10x, diff < 1e-6): speed {'met' if t_pot / t_ours >= 10 else 'NOT met'}, "
        f"accuracy {'met' if diff < 1e-6 else 'NOT met'}",
        "note    : both sides spend their iterations in float64 matrix-vector products over the",
        "          same 16 x 8 MB of kernels (memory-bound on CPU), so on an idle 2-core CPU the",
        "          batched solve mainly saves POT's per-call overhead; the ratio moves with the",
        "          load of the shared cores (see load above and the spread of the repeats).",
        "",
    ]
    text = "\n".join(lines)
    print(text)
    args.output.write_text(text)
    return text


if __name__ == "__main__":
    main()
