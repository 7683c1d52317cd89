"""BC and BCO: the offline baselines (no PPO), wired from the same recipe config."""
from __future__ import annotations

import json
from pathlib import Path

import torch
from torchrl.collectors import Collector
from torchrl.modules import RandomPolicy

import builders
from torchrl_maad.trainers import checkpoint as ckpt
from torchrl_maad.trainers.evaluation import evaluate_policy, normalized_return
from torchrl_maad.trainers.offline import behavior_cloning, relabel_with_inverse_model


def _bc(cfg, actor, data, generator):
    return behavior_cloning(
        actor, data, epochs=cfg.bc.epochs, batch_size=cfg.bc.batch_size, lr=cfg.bc.lr, patience=cfg.bc.patience,
        loss_function=None if cfg.bc.loss == "nll" else cfg.bc.loss, generator=generator, progress=cfg.progress,
    )


def _collect(cfg, policy, frames, device):
    """``frames`` agent interactions; ``policy=None`` acts uniformly at random."""
    env = builders.make_recipe_env(cfg, num_envs=cfg.collector.num_envs, seed=cfg.seed)
    policy = RandomPolicy(env.action_spec) if policy is None else policy
    collector = Collector(env, policy, frames_per_batch=min(frames, cfg.collector.frames_per_batch),
                          total_frames=frames, storing_device=device)
    try:
        return torch.cat([b.reshape(-1) for b in collector])
    finally:
        collector.shutdown()


def run_offline(cfg, method, out: Path, device) -> dict:
    generator = torch.Generator().manual_seed(cfg.seed)
    probe = builders.make_recipe_env(cfg)
    obs_dim, act_dim = builders.env_dims(probe)
    demos = builders.load_expert_demos(cfg, probe)
    normalizer, actor, _ = builders.build_networks(cfg, obs_dim, act_dim, device)
    logs: dict = {}
    frames = 0
    if method.name == "bc":
        expert = demos.with_actions().to(device)
        normalizer.update(expert.get("observation"))
        logs["bc_epochs"] = _bc(cfg, actor, expert, generator).epochs
    else:  # bco: IDM on the agent's own interactions, expert (s, s') relabelled, then BC; repeated
        idm_trainer = builders.build_idm_trainer(cfg, obs_dim, act_dim, normalizer, device)
        expert = demos.observations().to(device)
        policy = None
        for it in range(cfg.bco.iterations):
            batch = _collect(cfg, policy, cfg.bco.frames, device)
            frames += batch.batch_size.numel()
            normalizer.update(batch.get("observation"))
            idm_trainer.extend(batch)
            stats = idm_trainer.train()
            relabelled = relabel_with_inverse_model(idm_trainer.loss_module.inverse_model, expert)
            logs[f"bco_iter{it}_idm_steps"] = stats.steps
            logs[f"bco_iter{it}_bc_epochs"] = _bc(cfg, actor, relabelled, generator).epochs
            policy = actor
    probe.close()
    eval_env = builders.make_recipe_env(cfg, seed=cfg.seed + 10_000)
    try:
        returns = evaluate_policy(eval_env, actor, episodes=cfg.eval.final_episodes, deterministic=True,
                                  max_steps=cfg.eval.max_steps)
    finally:
        eval_env.close()
    final = {"frames": frames, "final/return_mean_action": float(returns.mean()),
             "final/return_mean_action_std": float(returns.std()), **logs}
    m = demos.metadata
    if m.random_return_mean is not None:
        final["final/normalized_return"] = normalized_return(float(returns.mean()), m.expert_return_mean,
                                                             m.random_return_mean)
    ckpt.save_atomic({"method": method.name, "actor": actor.state_dict(), "normalizer": normalizer.state_dict(),
                      "frames": frames}, out / "checkpoint.pt")
    (out / "final.json").write_text(json.dumps(final, indent=2))
    return final
