"""Roll out a trained expert into the demo format: ``python recipes/make_demos.py <ppo or sac run dir>``.

Writes ``N`` episodes (default 16 x up to 1000 steps) of the expert, plus the return of a uniform
random policy over ``random_episodes`` episodes, into one ``torchrl_maad.data`` file.

    python recipes/make_demos.py outputs/ppo_Hopper-v5_s0/<date> --out demos/Hopper-v5.npz
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402
from torchrl.envs import ExplorationType, set_exploration_type  # noqa: E402
from torchrl.modules import RandomPolicy  # noqa: E402
from tqdm import tqdm  # noqa: E402

import builders  # noqa: E402
from torchrl_maad.data import ExpertDemos  # noqa: E402
from torchrl_maad.trainers import checkpoint as ckpt  # noqa: E402


def checkpoint_file(run_dir: Path, which: str) -> Path:
    """``best.pt`` (the best evaluated policy) when asked for and present, else ``checkpoint.pt``."""
    best = run_dir / "best.pt"
    return best if which == "best" and best.exists() else run_dir / "checkpoint.pt"


def is_sac(state: dict) -> bool:
    """Whether a checkpoint comes from the SAC expert trainer (``method=sac``)."""
    return state.get("method") == "sac"


def load_expert(run_dir: Path, state: dict, device="cpu"):
    """The run's config and its actor with the checkpoint's weights (a PPO or a SAC expert).

    A SAC actor is the tanh-Gaussian of ``cfg.sac`` (no normaliser); its deterministic action,
    used for mean-action demos, is the squashed mean ``tanh(loc)``.
    """
    cfg = OmegaConf.load(run_dir / "config.yaml")
    cfg.training = {"frames": state["frames"], "wall_clock_s": state.get("elapsed")}
    env = builders.make_recipe_env(cfg)
    obs_dim, act_dim = builders.env_dims(env)
    action_spec = env.action_spec_unbatched
    env.close()
    if is_sac(state):
        actor = builders.build_sac_actor(cfg, obs_dim, act_dim, action_spec, device)
        actor.load_state_dict(state["actor"])
        return cfg, actor
    normalizer, actor, _ = builders.build_networks(cfg, obs_dim, act_dim, device)
    normalizer.load_state_dict(state["normalizer"])
    actor.load_state_dict(state["actor"])
    return cfg, actor


@torch.no_grad()
def rollout_episodes(env, policy, episodes: int, max_steps: int, deterministic: bool, desc: str):
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    low, high = env.action_spec.space.low, env.action_spec.space.high
    out = []
    with set_exploration_type(mode):
        for _ in tqdm(range(episodes), desc=desc):
            ep = env.rollout(max_steps, policy, break_when_any_done=True)
            ep.set("action", ep.get("action").clamp(low, high))  # what the env executed
            out.append(ep)
    return out


def export_policy(run_dir: Path, state: dict, path: Path, demos: ExpertDemos) -> Path:
    """The expert's weights, its normaliser and the network settings: a small, self-contained file."""
    cfg = OmegaConf.load(run_dir / "config.yaml")
    m = demos.metadata
    if is_sac(state):
        s = cfg.sac
        return ckpt.save_atomic(
            {
                "env_id": cfg.env.id,
                "env_kwargs": m.env_kwargs,
                "method": "sac",
                # Rebuild with torchrl_maad.modules.make_tanh_gaussian_actor(obs_dim, act_dim,
                # action_spec=env.action_spec_unbatched, num_cells=..., scale_lb=...): ReLU MLP, TanhNormal.
                "policy": {"kind": "tanh_gaussian", "num_cells": list(s.num_cells), "scale_lb": s.scale_lb},
                "actor": state["actor"],
                "normalizer": None,  # SAC reads raw observations
                "frames": state["frames"],
                "expert_return_mean": m.expert_return_mean,
                "expert_return_std": m.expert_return_std,
            },
            path,
        )
    return ckpt.save_atomic(
        {
            "env_id": cfg.env.id,
            "env_kwargs": m.env_kwargs,
            "policy": OmegaConf.to_container(cfg.policy, resolve=True),
            "actor": state["actor"],
            "normalizer": state["normalizer"],
            "frames": state["frames"],
            "expert_return_mean": m.expert_return_mean,
            "expert_return_std": m.expert_return_std,
        },
        path,
    )


def main(argv=None) -> Path:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="a ppo or sac run directory (config.yaml + checkpoint.pt)")
    p.add_argument("--out", type=Path, default=None, help="demo file (default demos/<env id>.npz)")
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--max-steps", type=int, default=1000)
    p.add_argument("--random-episodes", type=int, default=10)
    p.add_argument("--sampled", action="store_true", help="sample actions (the released code) instead of the mean")
    p.add_argument("--seed", type=int, default=12345)
    p.add_argument("--checkpoint", choices=("best", "last"), default="best",
                   help="best.pt (highest evaluated return) if the run has one, or the last checkpoint")
    args = p.parse_args(argv)
    torch.manual_seed(args.seed)
    # Read the checkpoint once: a run that is still going may rewrite best.pt meanwhile, and the
    # exported policy must be the one that made the demos.
    state = ckpt.load(checkpoint_file(args.run, args.checkpoint))
    cfg, actor = load_expert(args.run, state)
    env = builders.make_recipe_env(cfg, seed=args.seed)
    try:
        episodes = rollout_episodes(env, actor, args.episodes, args.max_steps, not args.sampled, "expert")
        randoms = rollout_episodes(env, RandomPolicy(env.action_spec), args.random_episodes, args.max_steps,
                                   False, "random")
    finally:
        env.close()
    random_returns = [float(e.get(("next", "reward")).sum()) for e in randoms]
    demos = ExpertDemos.from_episodes(
        episodes, env_id=cfg.env.id, suite=cfg.env.suite, random_returns=random_returns, seed=args.seed,
        env_kwargs=builders.env_kwargs(cfg),
        extra={"policy": "mean action" if not args.sampled else "sampled actions", "dropped_episodes": 0,
               "drop_rule": "none: every rolled-out episode is kept", "source_run": str(args.run),
               "checkpoint": checkpoint_file(args.run, args.checkpoint).name,
               "expert_training_frames": cfg.training.frames,
               "expert_training_wall_clock_s": cfg.training.wall_clock_s,
               **({"expert_method": "sac"} if cfg.method.name == "sac" else {}),
               **({"init_policy": cfg.init_policy} if cfg.get("init_policy") else {})},
    )
    out = args.out or builders.REPO_ROOT / "demos" / f"{cfg.env.id}.npz"
    path = demos.save(out)
    export_policy(args.run, state, path.with_name(f"{cfg.env.id}.expert.pt"), demos)
    m = demos.metadata
    print(f"{path}: {m.num_episodes} episodes, lengths {sorted(set(m.episode_lengths))}, expert return "
          f"{m.expert_return_mean:.1f} ± {m.expert_return_std:.1f}, random {m.random_return_mean:.1f} "
          f"± {m.random_return_std:.1f} ({np.round(path.stat().st_size / 1e6, 2)} MB)")
    return path


if __name__ == "__main__":
    main()
