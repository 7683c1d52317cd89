"""Benchmark: collection throughput of ``make_env`` back-ends, to choose the vectorisation default.

A torchrl ``Collector`` (``frames_per_batch=2048``) drives envs built by
:func:`torchrl_maad.envs.make.make_env` with the recipes' Gaussian policy
(:func:`torchrl_maad.modules.policies.make_gaussian_actor`, MLP 128x128, shared normaliser).
One warm-up batch is discarded, then ``--batches`` batches are timed. Back-ends for
``num_envs > 1``: make_env's ``gym_sync`` (gymnasium ``SyncVectorEnv``), ``gym_async`` (gymnasium
``AsyncVectorEnv``), both with auto-reset disabled, torchrl ``SerialEnv`` and ``ParallelEnv``, and
torchrl's ``GymEnv(id, num_envs=N)`` (AsyncVectorEnv, NEXT_STEP auto-reset: measured for reference
only, as its terminal observations come back as zeros). The reference is raw
``gymnasium.make(id).step`` with random actions (resets included, no torch). dm_control rows
(``--dmc-env``) compare ``SerialEnv`` and ``ParallelEnv``.

Run from the repository root::

    python benchmarks/env_throughput.py                    # writes benchmarks/env_throughput.txt
    python benchmarks/env_throughput.py --batches 1 --num-envs 1 4 --output /tmp/env_throughput.txt
"""
from __future__ import annotations

import argparse
import datetime
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import torch  # noqa: E402

DEFAULT_OUTPUT = Path(__file__).resolve().with_name("env_throughput.txt")
FRAMES_PER_BATCH = 2048
LABELS = {
    "gym_sync": "gym_sync (SyncVectorEnv, 1 process)",
    "gym_async": "gym_async (AsyncVectorEnv, N procs)",
    "serial": "serial (SerialEnv)",
    "parallel": "parallel (ParallelEnv, N procs)",
    "torchrl_gymenv": "GymEnv(num_envs=N) [zero terminal obs]",
}


def raw_gym_fps(env_id: str, steps: int, seed: int = 0) -> float:
    """Steps per second of plain gymnasium stepping with random actions."""
    env = gym.make(env_id)
    env.action_space.seed(seed)
    env.reset(seed=seed)
    for _ in range(200):  # warm-up
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def torchrl_gymenv(env_id: str, num_envs: int):
    """``GymEnv(env_id, num_envs=N)`` (NEXT_STEP auto-reset AsyncVectorEnv) with make_env's transforms.

    Not offered by ``make_env``: its ``("next", "observation")`` at done steps is all zeros.
    """
    from torchrl.envs import ClipTransform, DoubleToFloat, GymEnv, InitTracker, RewardSum, StepCounter

    env = GymEnv(env_id, num_envs=num_envs)
    for t in (DoubleToFloat(in_keys=["observation"]), ClipTransform(in_keys_inv=["action"], low=-1.0, high=1.0)):
        env.append_transform(t)
    for t in (InitTracker(), StepCounter(), RewardSum()):
        env.append_transform(t)
    env.set_seed(0)
    return env


def collector_fps(env_id: str, num_envs: int, vectorization: str, batches: int) -> float:
    """Frames per second of a ``Collector`` on ``make_env(env_id, num_envs, vectorization)``."""
    from torchrl.collectors import Collector

    from torchrl_maad.envs.make import make_env
    from torchrl_maad.modules.normalizer import RunningObservationNorm
    from torchrl_maad.modules.policies import make_gaussian_actor

    if vectorization == "torchrl_gymenv":
        env = torchrl_gymenv(env_id, num_envs)
    else:
        env = make_env(env_id, num_envs=num_envs, seed=0, vectorization=vectorization)
    obs_dim = env.observation_spec["observation"].shape[-1]
    act_dim = env.action_spec.shape[-1]
    actor = make_gaussian_actor(obs_dim, act_dim, normalizer=RunningObservationNorm(obs_dim))
    collector = Collector(
        env, actor, frames_per_batch=FRAMES_PER_BATCH, total_frames=FRAMES_PER_BATCH * (batches + 1)
    )
    try:
        iterator = iter(collector)
        next(iterator)  # warm-up batch
        start = time.perf_counter()
        frames = sum(batch.numel() for batch in iterator)
        elapsed = time.perf_counter() - start
    finally:
        collector.shutdown()
        if not env.is_closed:
            env.close()
    return frames / elapsed


def environment_lines(argv: list[str]) -> list[str]:
    from importlib.metadata import version

    import mujoco
    import tensordict
    import torchrl

    cpu = "unknown"
    if Path("/proc/cpuinfo").exists():
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    nproc = subprocess.run(["nproc"], capture_output=True, text=True).stdout.strip()
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    return [
        f"command: python {shlex.join(argv)}",
        f"date: {datetime.datetime.now().astimezone().isoformat(timespec='seconds')}",
        f"nproc: {nproc}; cpu: {cpu}; load average at start (1/5/15 min): {load}",
        f"python {platform.python_version()}, torch {torch.__version__} (threads={torch.get_num_threads()}), "
        f"torchrl {torchrl.__version__}, tensordict {tensordict.__version__}, gymnasium {gym.__version__}, "
        f"mujoco {mujoco.__version__}, dm_control {version('dm_control')}",
    ]


def run(args: argparse.Namespace) -> list[str]:
    rows: list[tuple[str, int, str, float]] = []
    raw = raw_gym_fps(args.env, args.raw_steps)
    rows.append((args.env, 1, "raw gymnasium.make().step, random actions", raw))
    print(f"raw: {raw:.0f} steps/s", flush=True)
    configs = [(args.env, 1, "auto")]
    configs += [(args.env, n, mode) for n in args.num_envs if n > 1 for mode in args.modes]
    if args.dmc_env:
        configs += [(args.dmc_env, 1, "auto")]
        configs += [(args.dmc_env, n, mode) for n in args.dmc_num_envs for mode in ("serial", "parallel")]
    for env_id, n, mode in configs:
        fps = collector_fps(env_id, n, mode, args.batches)
        label = "single env" if n == 1 else LABELS[mode]
        rows.append((env_id, n, f"Collector, {label}", fps))
        print(f"{env_id} num_envs={n} {label}: {fps:.0f} frames/s", flush=True)
    lines = [f"{'env':<15} {'num_envs':>8}  {'setting':<48} {'frames/s':>9} {'ratio to raw':>12}"]
    for env_id, n, label, fps in rows:
        ratio = f"{fps / raw:.3f}" if env_id == args.env else "-"
        lines.append(f"{env_id:<15} {n:>8}  {label:<48} {fps:>9.0f} {ratio:>12}")
    return lines


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--num-envs", type=int, nargs="+", default=[1, 4, 8, 16])
    parser.add_argument(
        "--modes", nargs="+", default=["gym_sync", "gym_async", "serial", "parallel", "torchrl_gymenv"],
        help="make_env vectorization modes, plus 'torchrl_gymenv' for GymEnv(id, num_envs=N)",
    )
    parser.add_argument("--batches", type=int, default=2, help="timed batches of 2048 frames after warm-up")
    parser.add_argument("--raw-steps", type=int, default=20_000)
    parser.add_argument("--dmc-env", default="cheetah-run", help="'' to skip the dm_control rows")
    parser.add_argument("--dmc-num-envs", type=int, nargs="+", default=[4])
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT)
    return parser.parse_args(argv)


def main(argv: list[str]) -> None:
    torch.set_num_threads(1)
    args = parse_args(argv[1:])
    header = environment_lines(argv)
    table = run(args)
    load_end = " ".join(f"{x:.2f}" for x in os.getloadavg())
    notes = [
        "",
        f"frames/s: {args.batches} timed Collector batches of {FRAMES_PER_BATCH} frames after one warm-up batch.",
        "policy = make_gaussian_actor (MLP 128x128, Tanh, shared RunningObservationNorm); env = make_env(...)",
        "with all its transforms. raw = gymnasium.make(env).step with action_space.sample(), resets included.",
        "The cores are shared with other jobs: figures are indicative (tens of percent between runs).",
        f"load average at end (1/5/15 min): {load_end}",
        "GymEnv(num_envs=N) (AsyncVectorEnv, NEXT_STEP auto-reset) returns all-zero ('next', 'observation') at",
        "done steps with gymnasium 1.4, so make_env does not use it; gym_sync / gym_async disable auto-reset.",
    ]
    text = "\n".join(header + [""] + table + notes) + "\n"
    args.output.write_text(text)
    print(text)


if __name__ == "__main__":
    main(sys.argv)
