"""Train any method of the paper from a recipe YAML (Hydra): ``python recipes/train.py method=... env=...``.

Examples::

    python recipes/train.py method=ppo env=hopper                      # an expert on the env reward
    python recipes/train.py method=sac env=walker-walk                 # an off-policy (SAC) expert
    python recipes/train.py method=maad-ail env=hopper demos=demos/Hopper-v5.npz
    python recipes/train.py -m method=maad-ail,gaifo seed=0,1,2        # a Hydra multirun sweep
    python recipes/train.py resume=outputs/<run dir>                   # continue a run
"""
from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import threading
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import hydra  # noqa: E402
import torch  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

import builders  # noqa: E402
from config_check import check_argv_or_exit  # noqa: E402
from torchrl_maad import speedups  # noqa: E402
from torchrl_maad.trainers import ImitationTrainer, get_method  # noqa: E402
from torchrl_maad.trainers import checkpoint as ckpt  # noqa: E402


def output_directory(cfg: DictConfig) -> Path:
    if cfg.resume:
        path = builders.resolve_path(cfg.resume)
        return path.parent if path.is_file() else path
    if cfg.output_dir:
        return Path(cfg.output_dir)
    return Path(hydra.core.hydra_config.HydraConfig.get().runtime.output_dir)


def build_trainer(cfg: DictConfig, out: Path, *, evaluate: bool = True) -> tuple[ImitationTrainer, list]:
    """Everything an online recipe needs, wired; returns the trainer and what to close afterwards."""
    method = get_method(cfg.method.name)
    if method.learner == "sac":
        if cfg.init_policy:
            raise ValueError("init_policy starts a PPO learner's Gaussian policy; method=sac does not take it.")
        return builders.build_sac_trainer(cfg, out, evaluate=evaluate)
    device = torch.device(cfg.device)
    probe = builders.make_recipe_env(cfg)
    obs_dim, act_dim = builders.env_dims(probe)
    demos = builders.load_expert_demos(cfg, probe) if method.needs_demos else None
    action_spec = probe.action_spec
    probe.close()
    normalizer, actor, critic = builders.build_networks(cfg, obs_dim, act_dim, device)
    if cfg.init_policy and not cfg.resume:
        print(f"policy and normaliser start from {builders.init_policy(cfg, actor, normalizer)}")
    adversarial = (
        builders.build_adversarial(cfg, method, obs_dim, act_dim, normalizer, demos, device)
        if method.reward == "adversarial"
        else None
    )
    reward, reward_key, reward_state = builders.build_reward(cfg, method, adversarial, demos, normalizer, action_spec)
    idm_trainer = builders.build_idm_trainer(cfg, obs_dim, act_dim, normalizer, device) if method.needs_idm else None
    regularizer = builders.build_regularizer(cfg, method, actor, demos, idm_trainer, device) if demos else None
    ppo = builders.build_ppo(cfg, actor, critic, reward_key)
    reference = None
    if demos is not None and demos.metadata.random_return_mean is not None:
        reference = (demos.metadata.expert_return_mean, demos.metadata.random_return_mean)
    collector, _ = builders.build_collector(cfg, actor, device)
    eval_env = builders.make_recipe_env(cfg, num_envs=cfg.eval.num_envs, seed=cfg.seed + 10_000) if evaluate else None
    trainer = ImitationTrainer(
        method, collector, normalizer, ppo, builders.trainer_config(cfg),
        reward=reward, reward_key=reward_key, adversarial=adversarial, regularizer=regularizer,
        eval_env=eval_env, logger=builders.build_logger(cfg, out), output_dir=out, reference_returns=reference,
        reward_state=reward_state, progress=cfg.progress, title=f"{method.name} on {cfg.env.id} (seed {cfg.seed})",
    )
    closers = [collector.shutdown] + ([eval_env.close] if eval_env is not None else [])
    return trainer, closers


def check_device(name: str) -> torch.device:
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={name} was asked for, but this torch build sees no CUDA device; use device=cpu.")
    return device


def run(cfg: DictConfig) -> dict:
    method = get_method(cfg.method.name)
    check_device(cfg.device)
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.num_threads)
    if cfg.speedups:
        speedups.enable()
    if cfg.compile:
        torch.compiler.reset()  # each run of a multirun sweep starts with its own compile cache and limits
    out = output_directory(cfg)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    if not method.online:
        from offline import run_offline

        final = run_offline(cfg, method, out, torch.device(cfg.device))
    else:
        trainer, closers = build_trainer(cfg, out)
        if cfg.resume:
            trainer.load_state_dict(ckpt.load(builders.resolve_path(cfg.resume), map_location=cfg.device))
            print(f"resumed {method.name} at {trainer.frames} frames from {cfg.resume}")
        try:
            with stop_cleanly_on_signals(trainer):
                trainer.train()
        finally:
            for close in closers:
                close()
        final = json.loads((out / "final.json").read_text())
    norm = final.get("final/normalized_return")
    print(
        f"[{method.name} on {cfg.env.id}] {final['frames']} frames; final return "
        f"{final['final/return_mean_action']:.1f}" + (f", normalised {norm:.3f}" if norm is not None else "")
        + f"; outputs in {out}"
    )
    return final


@contextlib.contextmanager
def stop_cleanly_on_signals(trainer=None):
    """While active, ``kill`` (SIGTERM) and SIGINT stop the run with a checkpoint written, like Ctrl-C.

    A non-interactive shell starts background jobs (``nohup ... &``) with SIGINT ignored, and
    SIGTERM would end the process without a word; both now leave a resumable run behind. With a
    ``trainer``, the first signal asks it to stop after its current iteration
    (:meth:`~torchrl_maad.trainers.OnlineTrainer.request_stop`), so no library code is interrupted
    halfway; a second signal interrupts at once. The previous handlers come back on exit. Outside
    the main thread (where Python cannot install handlers) it does nothing.
    """

    def interrupt(signum, _frame):
        reason = f"stopped by signal {signal.Signals(signum).name}"
        if trainer is not None and not trainer.stop_requested:
            print(f"{reason}: stopping after this iteration (send it again to stop now)", file=sys.stderr, flush=True)
            trainer.request_stop(reason)
            return
        raise KeyboardInterrupt(reason)

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {signum: signal.signal(signum, interrupt) for signum in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


@hydra.main(config_path="configs", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float | None:
    try:
        with stop_cleanly_on_signals():  # building a run, or an offline one: interrupted at once
            final = run(cfg)
    except KeyboardInterrupt as err:  # the trainer has written its checkpoint on the way out
        out = output_directory(cfg)
        hint = f"; continue with resume={out}" if (out / "checkpoint.pt").exists() else ""
        print(f"{err or 'interrupted'}{hint}", file=sys.stderr)
        sys.exit(130)
    return final.get("final/normalized_return")


if __name__ == "__main__":
    check_argv_or_exit()
    main()
