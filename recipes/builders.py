"""Wiring: turn a resolved recipe config into TorchRL/torchrl_maad objects. No training logic here."""
from __future__ import annotations

from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn
from torchrl.collectors import Collector
from torchrl.objectives.value import GAE

from torchrl_maad.data import ExpertDemos, load_demos
from torchrl_maad.envs import make_env
from torchrl_maad.modules import (
    Discriminator,
    InverseDynamicsModel,
    RunningObservationNorm,
    make_gaussian_actor,
    make_value_network,
)
from torchrl_maad.objectives import (
    AdversarialDiscriminatorLoss,
    InverseDynamicsLoss,
    KLToInverseModelLoss,
    LeanClipPPOLoss,
)
from torchrl_maad.trainers import checkpoint as ckpt
from torchrl_maad.trainers import (
    AdversarialParts,
    InverseDynamicsTrainer,
    Method,
    PPOParts,
    RegularizerParts,
    TrainerConfig,
)

REPO_ROOT = Path(__file__).resolve().parent.parent
ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU, "leaky_relu": nn.LeakyReLU}
IMITATION_REWARD = "imitation_reward"
EXECUTED_ACTION = "executed_action"


class ExecutedAction:
    """``batch -> batch`` writing the action the env executed (the sample clipped to the bounds)
    at ``executed_action``, then applying ``then`` (the D(s, a) reward)."""

    def __init__(self, low: torch.Tensor, high: torch.Tensor, then):
        self.low, self.high, self.then = low, high, then

    def __call__(self, batch):
        action = batch.get("action")
        batch.set(EXECUTED_ACTION, action.clamp(self.low.to(action), self.high.to(action)))
        return self.then(batch)


def resolve_path(path: str | Path) -> Path:
    """A relative path is looked up from the working directory, then from the repository root."""
    path = Path(path)
    if path.is_absolute() or path.exists():
        return path
    return REPO_ROOT / path


def activation(name: str) -> type[nn.Module]:
    try:
        return ACTIVATIONS[name]
    except KeyError:
        raise ValueError(f"unknown activation {name!r}; choose from {sorted(ACTIVATIONS)}.") from None


def env_kwargs(cfg: DictConfig) -> dict:
    """The env file's extra constructor arguments (``env.kwargs``; absent in older run configs)."""
    kwargs = cfg.env.get("kwargs")
    return dict(OmegaConf.to_container(kwargs, resolve=True)) if kwargs else {}


def make_recipe_env(cfg: DictConfig, **kwargs):
    """``make_env(cfg.env.id, **cfg.env.kwargs, **kwargs)``: the env every part of a recipe uses."""
    return make_env(cfg.env.id, **env_kwargs(cfg), **kwargs)


def load_expert_demos(cfg: DictConfig, env) -> ExpertDemos:
    path = resolve_path(cfg.demos)
    if not path.exists():
        raise FileNotFoundError(
            f"no demos at {path} for {cfg.env.id}: train an expert (method=ppo) and write demos with "
            "recipes/make_demos.py, or pass demos=<file>."
        )
    demos = load_demos(path)
    if demos.metadata.env_kwargs != env_kwargs(cfg):
        raise ValueError(
            f"{path} was recorded with env kwargs {demos.metadata.env_kwargs}, but this run makes "
            f"{cfg.env.id} with env.kwargs={env_kwargs(cfg)}: use the demos' kwargs or other demos."
        )
    demos.check_env(env)
    return demos


def env_dims(env) -> tuple[int, int]:
    return env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]


def build_networks(cfg: DictConfig, obs_dim: int, act_dim: int, device):
    normalizer = RunningObservationNorm(obs_dim, device=device)
    common = dict(
        num_cells=list(cfg.policy.num_cells),
        activation_class=activation(cfg.policy.activation),
        layer_norm=cfg.policy.layer_norm,
        normalizer=normalizer,
    )
    actor = make_gaussian_actor(obs_dim, act_dim, init_std=cfg.policy.init_std, **common).to(device)
    critic = make_value_network(obs_dim, **common).to(device)
    return normalizer, actor, critic


def init_policy(cfg: DictConfig, actor, normalizer) -> Path:
    """Start ``actor`` and ``normalizer`` from an exported PPO expert (``cfg.init_policy``, a
    ``demos/<env>.expert.pt`` file): fine-tuning, e.g. quadruped-run from the quadruped-walk expert.
    The critic, optimisers and counters start fresh."""
    path = resolve_path(cfg.init_policy)
    if not path.exists():
        raise FileNotFoundError(f"init_policy={cfg.init_policy}: no such file.")
    state = ckpt.load(path)
    if state.get("method") == "sac" or "policy" not in state:
        raise ValueError(f"init_policy={cfg.init_policy} is not an exported PPO expert policy (demos/<env>.expert.pt).")
    theirs = {"num_cells": list(state["policy"]["num_cells"]), "activation": state["policy"].get("activation"),
              "layer_norm": state["policy"].get("layer_norm")}
    ours = {"num_cells": list(cfg.policy.num_cells), "activation": cfg.policy.activation,
            "layer_norm": cfg.policy.layer_norm}
    if theirs != ours:
        raise ValueError(f"init_policy={cfg.init_policy} has policy {theirs}, this run builds {ours}: "
                         "set policy.* to match.")
    try:
        actor.load_state_dict(state["actor"])
        normalizer.load_state_dict(state["normalizer"])
    except RuntimeError as err:  # e.g. observation or action sizes of another env
        raise ValueError(f"init_policy={cfg.init_policy} does not fit {cfg.env.id}'s policy: {err}") from None
    return path


def adam(params, lr: float) -> torch.optim.Adam:
    """Adam with the fused kernel (one call per step instead of a dozen small ones)."""
    return torch.optim.Adam(params, lr=lr, fused=True)


def build_ppo(cfg: DictConfig, actor, critic, reward_key: str) -> PPOParts:
    p = cfg.ppo
    # ClipPPOLoss itself, with a tensor-level minibatch path for our Gaussian actor (same values
    # and gradients, tested); any other actor goes through ClipPPOLoss.forward.
    loss = LeanClipPPOLoss(
        actor,
        critic,
        clip_epsilon=p.clip_epsilon,
        entropy_bonus=p.entropy_coeff > 0,
        entropy_coeff=p.entropy_coeff,
        critic_coeff=p.critic_coeff,
        loss_critic_type="l2",
        normalize_advantage=False,
        clip_value=p.clip_value,
        # The networks are used as they are (no functional parameter copies swapped in at every
        # call): the same maths, about 14% less time per minibatch here.
        functional=False,
    )
    advantage = GAE(gamma=p.gamma, lmbda=p.gae_lambda, value_network=critic, average_gae=False)
    loss.set_keys(reward=reward_key)
    advantage.set_keys(reward=reward_key)
    return PPOParts(
        actor=actor,
        critic=critic,
        loss=loss,
        advantage=advantage,
        actor_optimizer=adam(actor.parameters(), lr=cfg.policy.lr),
        critic_optimizer=adam(critic.parameters(), lr=cfg.policy.critic_lr),
    )


def build_idm_trainer(cfg: DictConfig, obs_dim: int, act_dim: int, normalizer, device) -> InverseDynamicsTrainer:
    i = cfg.idm
    idm = InverseDynamicsModel(
        obs_dim,
        act_dim,
        num_components=i.num_components,
        num_cells=list(i.num_cells),
        std_mode=i.std_mode,
        init_std=i.init_std,
        normalizer=normalizer,
    ).to(device)
    return InverseDynamicsTrainer(
        InverseDynamicsLoss(idm, loss_type=i.loss_type),
        lr=i.lr,
        capacity=i.capacity,
        batch_size=i.batch_size,
        patience=i.patience,
        max_steps=i.max_steps,
        device=device,
    )


def build_regularizer(cfg, method: Method, actor, demos: ExpertDemos, idm_trainer, device) -> RegularizerParts | None:
    if method.regularizer == "kl_idm":
        r = cfg.regularizer
        loss = KLToInverseModelLoss(
            actor,
            idm_trainer.loss_module.inverse_model,
            coef=r.coef,
            direction=r.direction,
            num_samples=r.num_samples,
            weight=r.weight,
        )
        # Only (s, s'): every PPO minibatch indexes this set, fewer entries is less work.
        expert = demos.observations().select(*loss.in_keys).to(device)
        return RegularizerParts(loss, expert, "loss_kl_idm", idm_trainer, prepare=loss.annotate_teacher)
    if method.regularizer == "bc":
        from torchrl.objectives import BCLoss

        loss = BCLoss(actor, loss_function=None if cfg.bc.loss == "nll" else cfg.bc.loss)
        data = demos.with_actions().select("observation", "action").to(device)
        return RegularizerParts(loss, data, "loss_bc")
    return None


def build_adversarial(cfg, method: Method, obs_dim: int, act_dim: int, normalizer, demos: ExpertDemos, device):
    d = cfg.discriminator
    if method.discriminator_inputs == "sa":
        # D(s, a) must compare the actions the env executed: the agent's stored sample is unclipped
        # while the expert's actions are within bounds (see ExecutedAction).
        in_keys, sizes = ["observation", EXECUTED_ACTION], [obs_dim, act_dim]
        expert = demos.subsample(d.subsample, with_actions=True).select("observation", "action")
        expert.rename_key_("action", EXECUTED_ACTION)
    else:
        in_keys, sizes = ["observation", ("next", "observation")], [obs_dim, obs_dim]
        expert = demos.subsample(d.subsample).select(*in_keys)
    disc = Discriminator(
        sizes, in_keys=in_keys, num_cells=list(d.num_cells), spectral_norm=d.spectral_norm, normalizer=normalizer,
        normalize_keys=[k for k in in_keys if k != EXECUTED_ACTION],
    ).to(device)
    loss = AdversarialDiscriminatorLoss(
        disc, entropy_coeff=d.entropy_coeff, gp_lambda=d.gp_lambda, gradient_penalty=d.gradient_penalty
    )
    return AdversarialParts(disc, loss, adam(disc.parameters(), lr=d.lr), expert.to(device))


def build_reward(cfg, method: Method, adversarial, demos, normalizer, action_spec=None):
    """The surrogate reward as ``(callable, reward_key, (get_state, set_state) | None)``."""
    if method.reward == "env":
        return None, "reward", None
    if method.reward == "adversarial":
        from torchrl_maad.envs.transforms import AdversarialRewardTransform

        transform = AdversarialRewardTransform(adversarial.discriminator, out_keys=[IMITATION_REWARD])
        if method.discriminator_inputs == "sa":
            transform = ExecutedAction(action_spec.space.low, action_spec.space.high, transform)
        return transform, IMITATION_REWARD, None
    return build_trajectory_reward(cfg, method, demos, normalizer)


def build_trajectory_reward(cfg, method: Method, demos: ExpertDemos, normalizer):
    """TM or OT on whole episodes; the transform keeps unfinished episode tails between batches."""
    from torchrl_maad.envs.transforms import OptimalTransportRewardTransform, TrajectoryMatchingRewardTransform

    t = cfg.trajectory
    kwargs = dict(out_key=IMITATION_REWARD, normalizer=normalizer if t.features == "normalized" else None)
    if t.scale is not None:
        kwargs["scale"] = t.scale
    if t.auto_scale is not None:
        kwargs["auto_scale"] = t.auto_scale
    if method.reward == "trajectory_matching":
        transform = TrajectoryMatchingRewardTransform(demos, **kwargs)
    else:
        transform = OptimalTransportRewardTransform(
            demos, metric=t.metric, reg=t.sinkhorn_reg, num_iters=t.sinkhorn_iters, **kwargs
        )
    state = (transform.state_dict, transform.load_state_dict)
    return transform.inv, IMITATION_REWARD, state


def build_collector(cfg, actor, device) -> tuple[Collector, object]:
    env = make_recipe_env(cfg, num_envs=cfg.collector.num_envs, seed=cfg.seed)
    collector = Collector(
        env,
        actor,
        frames_per_batch=cfg.collector.frames_per_batch,
        total_frames=-1,
        policy_device=device,
        env_device="cpu",
        storing_device=device,
    )
    collector.set_seed(cfg.seed)
    return collector, env


def build_logger(cfg, output_dir: Path):
    backend = cfg.logger.backend
    if backend in (None, "none", ""):
        return None
    from torchrl.record.loggers import get_logger

    kwargs = {}
    if backend == "wandb":
        kwargs["wandb_kwargs"] = {
            "mode": cfg.logger.mode,
            "project": cfg.logger.project,
            "group": cfg.logger.group,
            "config": OmegaConf.to_container(cfg, resolve=True),
            "dir": str(output_dir),
        }
    return get_logger(backend, logger_name=str(output_dir), experiment_name=cfg.experiment, **kwargs)


def trainer_config(cfg) -> TrainerConfig:
    return TrainerConfig(
        total_frames=cfg.collector.total_frames,
        ppo_epochs=cfg.ppo.epochs,
        minibatch_size=cfg.ppo.minibatch_size,
        max_grad_norm=cfg.ppo.max_grad_norm,
        anneal_lr=cfg.ppo.anneal_lr,
        standardize_advantage=cfg.ppo.standardize_advantage,
        recompute_advantage=cfg.ppo.recompute_advantage,
        compile=cfg.compile,
        kl_batch_size=cfg.regularizer.batch_size,
        bc_batch_size=cfg.regularizer.batch_size or 256,
        bc_coef=cfg.bc.coef,
        disc_batch_size=cfg.discriminator.batch_size,
        disc_epochs=cfg.discriminator.epochs,
        eval_every_frames=cfg.eval.every_frames,
        eval_episodes=cfg.eval.episodes,
        final_eval_episodes=cfg.eval.final_episodes,
        eval_max_steps=cfg.eval.max_steps,
        checkpoint_every_frames=cfg.checkpoint.every_frames,
    )


# ---------------------------------------------------------------------- method=sac (experts only)
def build_sac_actor(cfg, obs_dim: int, act_dim: int, action_spec, device):
    """The SAC run's tanh-Gaussian actor, from its config (also what make_demos rebuilds)."""
    from torchrl_maad.modules import make_tanh_gaussian_actor

    return make_tanh_gaussian_actor(
        obs_dim, act_dim, action_spec=action_spec, num_cells=list(cfg.sac.num_cells), scale_lb=cfg.sac.scale_lb,
        device=device,
    )


def build_sac(cfg: DictConfig, actor, obs_dim: int, act_dim: int, device):
    """``SACLoss`` (two Q nets, target Q nets, auto-tuned alpha), ``SoftUpdate``, Adams, replay buffer."""
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.objectives import SACLoss, SoftUpdate

    from torchrl_maad.modules import make_q_network
    from torchrl_maad.trainers.sac import SACParts

    s = cfg.sac
    qvalue = make_q_network(obs_dim, act_dim, num_cells=list(s.num_cells), device=device)
    loss = SACLoss(
        actor,
        qvalue,
        num_qvalue_nets=2,
        loss_function=s.loss_function,
        alpha_init=s.alpha_init,
        fixed_alpha=False,
        target_entropy="auto",  # -|A|, read from actor.spec
        delay_qvalue=True,
    )
    # TD(0) target r + gamma * (1 - terminated) * V(s'): a time-limit truncation still bootstraps.
    loss.make_value_estimator(gamma=s.gamma)
    return SACParts(
        actor=actor,
        loss=loss,
        target_updater=SoftUpdate(loss, tau=s.tau),
        actor_optimizer=adam(actor.parameters(), lr=s.lr),
        qvalue_optimizer=adam(list(loss.qvalue_network_params.values(True, True)), lr=s.lr),
        alpha_optimizer=torch.optim.Adam([loss.log_alpha], lr=s.lr),
        replay_buffer=ReplayBuffer(storage=LazyTensorStorage(s.buffer_size, device=device)),
    )


def build_sac_collector(cfg, actor, device, *, resuming: bool = False) -> Collector:
    """Random actions for the first ``sac.init_random_frames`` frames of a fresh run; a resumed
    run (its buffer is not checkpointed) refills with the current policy instead."""
    s = cfg.sac
    env = make_recipe_env(cfg, num_envs=s.num_envs, seed=cfg.seed)
    collector = Collector(
        env,
        actor,
        frames_per_batch=s.frames_per_batch,
        total_frames=-1,
        init_random_frames=0 if resuming else s.init_random_frames,
        policy_device=device,
        env_device="cpu",
        storing_device=device,
    )
    collector.set_seed(cfg.seed)
    return collector


def sac_config(cfg):
    from torchrl_maad.trainers.sac import SACConfig

    s = cfg.sac
    return SACConfig(
        total_frames=cfg.collector.total_frames,
        init_random_frames=s.init_random_frames,
        batch_size=s.batch_size,
        updates_per_batch=s.updates_per_batch,
        eval_every_frames=cfg.eval.every_frames,
        eval_episodes=cfg.eval.episodes,
        final_eval_episodes=cfg.eval.final_episodes,
        eval_max_steps=cfg.eval.max_steps,
        checkpoint_every_frames=cfg.checkpoint.every_frames,
    )


def build_sac_trainer(cfg, out: Path, *, evaluate: bool = True):
    """The SAC expert trainer, wired; returns it and what to close afterwards."""
    from torchrl_maad.trainers.sac import SACTrainer

    device = torch.device(cfg.device)
    probe = make_recipe_env(cfg)
    obs_dim, act_dim = env_dims(probe)
    action_spec = probe.action_spec_unbatched
    probe.close()
    actor = build_sac_actor(cfg, obs_dim, act_dim, action_spec, device)
    parts = build_sac(cfg, actor, obs_dim, act_dim, device)
    collector = build_sac_collector(cfg, actor, device, resuming=bool(cfg.resume))
    eval_env = make_recipe_env(cfg, num_envs=cfg.eval.num_envs, seed=cfg.seed + 10_000) if evaluate else None
    trainer = SACTrainer(
        collector, parts, sac_config(cfg), eval_env=eval_env, logger=build_logger(cfg, out), output_dir=out,
        progress=cfg.progress, title=f"sac on {cfg.env.id} (seed {cfg.seed})",
    )
    closers = [collector.shutdown] + ([eval_env.close] if eval_env is not None else [])
    return trainer, closers
