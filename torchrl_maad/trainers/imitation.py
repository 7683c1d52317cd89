"""Algorithm 1 of the paper as one readable loop, shared by PPO experts, MAAD and the ILO baselines."""
from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from torchrl_maad.trainers import checkpoint as ckpt
from torchrl_maad.trainers.inverse_dynamics import InverseDynamicsTrainer
from torchrl_maad.trainers.loop import History, OnlineTrainer, episode_stats
from torchrl_maad.trainers.methods import Method



@dataclass
class TrainerConfig:
    """The loop's scalar settings (every budget counted in env interactions, all envs together)."""

    total_frames: int
    ppo_epochs: int = 10
    minibatch_size: int = 64
    max_grad_norm: float | None = 0.5
    anneal_lr: bool = True
    standardize_advantage: bool = True
    recompute_advantage: bool = True
    """GAE before every epoch (TorchRL's PPO recipes); ``False``: once per rollout (the released code)."""
    compile: bool = False
    """``torch.compile`` the tensor-path minibatch objective (PPO and KL-to-IDM losses, forward and
    backward); falls back to eager, with a warning, if compilation fails (e.g. no C++ compiler)."""
    kl_batch_size: int | None = 256
    bc_batch_size: int = 256
    bc_coef: float = 1.0
    disc_batch_size: int = 64
    disc_epochs: int = 1
    eval_every_frames: int = 50_000
    eval_episodes: int = 10
    final_eval_episodes: int = 50
    eval_max_steps: int = 1000
    checkpoint_every_frames: int = 100_000

    def __post_init__(self):
        if self.total_frames <= 0 or self.minibatch_size <= 0 or self.ppo_epochs <= 0:
            raise ValueError("total_frames, minibatch_size and ppo_epochs must be positive.")


@dataclass
class PPOParts:
    """Policy optimisation: actor, critic, ``ClipPPOLoss``, ``GAE`` and their optimisers."""

    actor: nn.Module
    critic: nn.Module
    loss: nn.Module
    advantage: nn.Module
    actor_optimizer: torch.optim.Optimizer
    critic_optimizer: torch.optim.Optimizer


@dataclass
class AdversarialParts:
    """Discriminator, its loss and optimiser, and the expert samples it sees (subsampled)."""

    discriminator: nn.Module
    loss: nn.Module
    optimizer: torch.optim.Optimizer
    expert_data: TensorDictBase


@dataclass
class RegularizerParts:
    """The policy regulariser added to every PPO minibatch: KL-to-IDM (MAAD) or BC (GAIL-BC)."""

    loss: nn.Module
    expert_data: TensorDictBase
    loss_key: str
    idm_trainer: InverseDynamicsTrainer | None = None
    prepare: Callable[[TensorDictBase], TensorDictBase] | None = None
    """Run on ``expert_data`` once per iteration, after the IDM update (e.g. caching the teacher)."""


class _Clock:
    """Writes the seconds since the previous lap into ``logs[name]``."""

    def __init__(self, logs: dict) -> None:
        self.logs, self.last = logs, time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.logs[name] = now - self.last
        self.last = now


def _tensor_inputs(loss: nn.Module, data: TensorDictBase) -> tuple[torch.Tensor, ...] | None:
    """``loss``'s tensor-path columns for ``data`` (``LeanClipPPOLoss``, ``KLToInverseModelLoss``), if any.

    Minibatches are then indexed out of a few tensors instead of a TensorDict, and the loss skips
    its TensorDict machinery; the values are the same (tested against the TensorDict forward).
    """
    tensor_inputs = getattr(loss, "tensor_inputs", None)
    return None if tensor_inputs is None else tensor_inputs(data)


def clip_grad_norms(groups, max_norm: float) -> list[torch.Tensor]:
    """``nn.utils.clip_grad_norm_`` on each parameter group, from one ``_foreach_norm`` over all.

    The same scaling (each group's total 2-norm brought down to ``max_norm``), fewer kernel
    launches than one ``clip_grad_norm_`` per group. Returns each group's norm before clipping.
    """
    grads = [[p.grad for p in group if p.grad is not None] for group in groups]
    flat = [g for group in grads for g in group]
    norms = iter(torch._foreach_norm(flat) if flat else [])
    totals = []
    for group in grads:
        if not group:
            totals.append(torch.zeros(()))
            continue
        total = torch.linalg.vector_norm(torch.stack([next(norms) for _ in group]))
        torch._foreach_mul_(group, (max_norm / (total + 1e-6)).clamp(max=1.0))  # clip_grad_norm_'s rule
        totals.append(total)
    return totals


class ImitationTrainer(OnlineTrainer):
    """Collect; update the normaliser; train the IDM; surrogate rewards; GAE; PPO (+ regulariser); D.

    Args:
        method (Method): which row of the methods table this run is.
        collector: a TorchRL collector yielding agent batches (``total_frames=-1``: the loop stops).
        normalizer: the running observation normaliser shared by every network.
        ppo (PPOParts): actor, critic, ``ClipPPOLoss``, ``GAE``, optimisers.
        config (TrainerConfig): budgets and PPO settings.

    Keyword Args:
        reward (callable): ``batch -> batch`` writing ``("next", reward_key)``; for trajectory
            rewards it may return only complete episodes. ``None`` keeps the env reward.
        reward_key (str): the reward PPO optimises. Defaults to ``"reward"``.
        adversarial (AdversarialParts, optional): discriminator updated after PPO.
        regularizer (RegularizerParts, optional): KL-to-IDM or BC term.
        eval_env: env for evaluation rollouts; ``None`` skips evaluation.
        logger: a TorchRL logger (``log_scalar(name, value, step)``), or ``None``.
        output_dir (Path): checkpoints, ``eval.csv`` and the learning-curve PNG.
        reference_returns (tuple, optional): ``(expert, random)`` returns for normalisation.
        reward_state (callable pair, optional): ``(get_state, set_state)`` of a stateful reward
            (pending episode tails, frozen scales) for checkpoints.
        progress (bool): show a tqdm bar. Defaults to ``True``.
        title (str, optional): the learning-curve title. Defaults to the method name.
    """

    def __init__(
        self,
        method: Method,
        collector,
        normalizer,
        ppo: PPOParts,
        config: TrainerConfig,
        *,
        reward: Callable[[TensorDictBase], TensorDictBase] | None = None,
        reward_key: str = "reward",
        adversarial: AdversarialParts | None = None,
        regularizer: RegularizerParts | None = None,
        eval_env=None,
        logger=None,
        output_dir: str | Path = ".",
        reference_returns: tuple[float, float] | None = None,
        reward_state: tuple[Callable[[], dict], Callable[[dict], None]] | None = None,
        progress: bool = True,
        title: str | None = None,
    ) -> None:
        self._init_run(method.name, collector, config, eval_env=eval_env, logger=logger, output_dir=output_dir,
                       reference_returns=reference_returns, progress=progress, title=title)
        self.method = method
        self.normalizer = normalizer
        self.ppo = ppo
        self.reward = reward
        self.reward_key = reward_key
        self.adversarial = adversarial
        self.regularizer = regularizer
        self.reward_state = reward_state
        self._base_lr = [g["lr"] for g in ppo.actor_optimizer.param_groups]
        self._regularizer_data = regularizer.expert_data if regularizer is not None else None
        self._regularizer_columns: tuple[torch.Tensor, ...] | None = None
        self._surrogate_carry: torch.Tensor | None = None
        self._compiled_objective = None  # built on first use; False after a failed compilation
        # Listed once: walking the module tree for .parameters() twice per minibatch is measurable.
        self._clipped_params = (list(ppo.actor.parameters()), list(ppo.critic.parameters()))

    # ------------------------------------------------------------------ one iteration
    @property
    def policy(self) -> nn.Module:
        return self.ppo.actor

    def _iteration(self, batch: TensorDictBase) -> dict[str, float]:
        self.iteration += 1
        self.frames += batch.batch_size.numel()
        logs = episode_stats(batch)
        clock = _Clock(logs)
        self.normalizer.update(batch.get("observation"))
        if self.regularizer is not None and self.regularizer.idm_trainer is not None:
            idm = self.regularizer.idm_trainer
            idm.extend(batch)
            logs.update(idm.train().to_dict("idm/"))
            clock.lap("time/idm")
        if self.regularizer is not None:
            prepare = self.regularizer.prepare
            data = self.regularizer.expert_data
            self._regularizer_data = data if prepare is None else prepare(data)
            self._regularizer_columns = _tensor_inputs(self.regularizer.loss, self._regularizer_data)
        agent_batch = batch
        if self.reward is not None:
            with torch.no_grad():
                batch = self.reward(batch)
            clock.lap("time/reward")
        if batch.batch_size.numel() > 0:
            logs["train/surrogate_reward"] = batch.get(("next", self.reward_key)).float().mean().item()
            surrogate = self._surrogate_returns(batch)
            if surrogate:
                logs["train/surrogate_return"] = float(np.mean(surrogate))
            logs.update(self._ppo_update(batch))
            clock.lap("time/ppo")
        logs["train/ppo_frames"] = batch.batch_size.numel()
        if self.adversarial is not None:
            logs.update(self._discriminator_update(agent_batch))
            clock.lap("time/discriminator")
        return logs

    # ------------------------------------------------------------------ PPO
    def _anneal(self) -> None:
        if not self.config.anneal_lr:
            return
        frac = max(0.0, 1.0 - self.frames / self.config.total_frames)
        for group, lr in zip(self.ppo.actor_optimizer.param_groups, self._base_lr):
            group["lr"] = lr * frac

    def _ppo_update(self, batch: TensorDictBase) -> dict[str, float]:
        cfg, ppo = self.config, self.ppo
        self._anneal()
        sums: dict[str, torch.Tensor] = {}
        count = 0
        for epoch in range(cfg.ppo_epochs):
            if epoch == 0 or cfg.recompute_advantage:
                with torch.no_grad():
                    batch = ppo.advantage(batch)
            flat = batch.reshape(-1).select(*self._ppo_keys(batch), strict=False)
            if cfg.standardize_advantage:
                adv = flat.get("advantage")
                flat.set("advantage", (adv - adv.mean()) / adv.std().clamp_min(1e-8))
            for loss, logs in self._epoch_losses(flat):
                norm = self._gradient_step(loss)
                if norm is not None:
                    logs["grad_norm_actor"] = norm
                for k, v in logs.items():
                    sums[k] = sums[k] + v if k in sums else v
                count += 1
        # One synchronisation for all the logged scalars, not one per minibatch.
        return {f"ppo/{k}": v.item() / count for k, v in sums.items()}

    def _epoch_losses(self, flat: TensorDictBase):
        """One epoch's minibatch losses (and logged entries), in a random order over ``flat``.

        On the tensor paths every column is gathered once per epoch, shuffled (and the regulariser's
        expert minibatches all at once), and minibatches are views of those: two gathers per column
        per epoch instead of one per minibatch.
        """
        ppo_loss = self.ppo.loss
        order = torch.randperm(flat.batch_size.numel())
        indices = order.split(self.config.minibatch_size)
        expert_indices = self._regularizer_indices(len(indices))
        columns = _tensor_inputs(ppo_loss, flat)
        if columns is None:
            for index, expert_index in zip(indices, expert_indices):
                yield self._total_loss(ppo_loss(flat[index]), self._regularizer_term(expert_index))
            return
        agent = zip(*[c[order].split(self.config.minibatch_size) for c in columns])
        if self.regularizer is None:
            for inputs in agent:
                yield self._objective(list(inputs), None, False)
        elif self._regularizer_columns is None:  # e.g. BCLoss: PPO on tensors, the regulariser on TensorDicts
            for inputs, expert_index in zip(agent, expert_indices):
                yield self._total_loss(ppo_loss.forward_tensors(*inputs), self._regularizer_term(expert_index))
        else:
            joint = self._shares_actor_pass(columns)
            for inputs, expert in zip(agent, self._expert_minibatches(expert_indices)):
                yield self._objective(list(inputs), list(expert), joint)

    def _ppo_keys(self, batch: TensorDictBase) -> list:
        # Only what ClipPPOLoss reads: indexing fewer entries per minibatch is cheaper.
        keys = {*self.ppo.loss.in_keys, "advantage", "value_target", "state_value"}
        return [k for k in keys if k in batch.keys(include_nested=True)]

    def _regularizer_indices(self, count: int) -> list[torch.Tensor | None]:
        """``count`` random expert minibatches for the regulariser, drawn at once (``None``: the whole set)."""
        if self.regularizer is None:
            return [None] * count
        cfg = self.config
        size = cfg.kl_batch_size if self.method.regularizer == "kl_idm" else cfg.bc_batch_size
        data = self._regularizer_data
        n = data.batch_size.numel()
        if size is None or size >= n:
            return [None] * count
        return list(torch.randint(n, (count, size), device=data.device).unbind(0))

    def _expert_minibatches(self, indices: list[torch.Tensor | None]):
        """The regulariser's tensor-path columns on each expert minibatch of ``indices``."""
        columns = self._regularizer_columns
        if indices[0] is None:
            return [columns] * len(indices)
        size = len(indices[0])
        return zip(*[c[torch.cat(indices)].split(size) for c in columns])

    def _regularizer_term(self, index: torch.Tensor | None) -> dict[str, torch.Tensor] | None:
        """The regulariser's loss entries on the expert minibatch ``index`` (``None`` without a regulariser)."""
        if self.regularizer is None:
            return None
        if self._regularizer_columns is not None:
            columns = self._regularizer_columns
            return self.regularizer.loss.forward_tensors(*(c if index is None else c[index] for c in columns))
        data = self._regularizer_data
        return self.regularizer.loss(data if index is None else data[index])

    def _shares_actor_pass(self, columns) -> bool:
        """Whether PPO and the regulariser both take their tensor paths through the same actor."""
        policy = getattr(self.ppo.loss, "tensor_policy", None)
        return (
            columns is not None
            and self._regularizer_columns is not None
            and policy is not None
            and getattr(self.regularizer.loss, "tensor_policy", None) is policy
        )

    def _objective(self, inputs, expert, joint: bool) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """:meth:`_tensor_objective`, compiled if ``config.compile`` (eager after a failed compilation)."""
        if self.config.compile and self._compiled_objective is not False:
            if self._compiled_objective is None:
                self._compiled_objective = torch.compile(self._tensor_objective)
            try:
                return self._compiled_objective(inputs, expert, joint)
            except Exception as err:  # noqa: BLE001 - a genuine error in the losses re-raises eagerly below
                warnings.warn(f"torch.compile failed, the minibatch objective runs eagerly: {err}", stacklevel=2)
                self._compiled_objective = False
        return self._tensor_objective(inputs, expert, joint)

    def _tensor_objective(self, inputs, expert, joint: bool) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The minibatch loss and its logged entries, from tensors only (PPO's and the regulariser's columns).

        With ``joint`` (both run the same actor: PPO + KL-to-IDM), the agent and expert states go
        through it in one pass: the same values and gradients (tested) for one forward/backward
        chain instead of two, which is most of the KL's cost on a CPU.
        """
        ppo_loss = self.ppo.loss
        if not joint:
            reg = None if expert is None else self.regularizer.loss.forward_tensors(*expert)
            return self._total_loss(ppo_loss.forward_tensors(*inputs), reg)
        n = inputs[0].shape[0]
        loc, scale = ppo_loss.policy_params(torch.cat([inputs[0], expert[0]]))
        out = ppo_loss.forward_tensors(*inputs, policy_params=(loc[:n], scale[:n]))
        reg = self.regularizer.loss.forward_tensors(*expert, policy_params=(loc[n:], scale[n:]))
        return self._total_loss(out, reg)

    def _total_loss(self, out, reg=None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """PPO's loss entries ``out`` plus the regulariser's ``reg``, summed; and the detached scalars."""
        loss = sum(v for k, v in out.items() if k.startswith("loss_"))
        logs = {k: v.detach() for k, v in out.items() if v.numel() == 1}
        if reg is not None:
            term = reg[self.regularizer.loss_key]
            if self.method.regularizer == "bc":
                term = self.config.bc_coef * term
            loss = loss + term
            logs.update({k: v.detach() for k, v in reg.items() if v.numel() == 1})
        return loss, logs

    def _gradient_step(self, loss: torch.Tensor) -> torch.Tensor | None:
        """One step of both PPO optimisers on ``loss``; the actor's gradient norm before clipping, if clipped."""
        ppo, cfg = self.ppo, self.config
        ppo.actor_optimizer.zero_grad(set_to_none=True)
        ppo.critic_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        norm = None
        if cfg.max_grad_norm is not None:
            norm = clip_grad_norms(self._clipped_params, cfg.max_grad_norm)[0]
        ppo.actor_optimizer.step()
        ppo.critic_optimizer.step()
        return norm

    # ------------------------------------------------------------------ discriminator
    def _discriminator_update(self, agent_batch: TensorDictBase) -> dict[str, float]:
        adv, cfg = self.adversarial, self.config
        keys = list(adv.discriminator.in_keys)
        agent = agent_batch.reshape(-1).select(*keys)
        expert = adv.expert_data.select(*keys)
        sums: dict[str, float] = {}
        count = 0
        for _ in range(cfg.disc_epochs):
            for index in torch.randperm(expert.batch_size.numel()).split(cfg.disc_batch_size):
                agent_index = torch.randint(agent.batch_size.numel(), (len(index),))
                td = TensorDict({"expert": expert[index], "agent": agent[agent_index]}, [])
                out = adv.loss(td)
                loss = sum(v for k, v in out.items() if k.startswith("loss_"))
                adv.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                adv.optimizer.step()
                for k, v in out.items():
                    sums[k] = sums.get(k, 0.0) + v.item()
                count += 1
        return {f"discriminator/{k}": v / count for k, v in sums.items()}

    # ------------------------------------------------------------------ bookkeeping
    def _surrogate_returns(self, batch: TensorDictBase) -> list[float]:
        """Returns, under the surrogate reward, of the episodes that end in ``batch``.

        Per-env running sums are carried across batches of the same ``[N, T]`` layout (flat
        batches of whole episodes need none), like ``RewardSum`` does for the env reward.
        """
        rows = batch if batch.ndim == 2 else batch.unsqueeze(0)
        reward = rows.get(("next", self.reward_key)).reshape(*rows.shape, -1).sum(-1)
        done = rows.get(("next", "done")).reshape(*rows.shape, -1).any(-1)
        carry = self._surrogate_carry
        if batch.ndim != 2 or carry is None or carry.shape[0] != rows.shape[0]:
            carry = torch.zeros(rows.shape[0], device=reward.device)
        finished = []
        for i in range(rows.shape[0]):
            total = carry[i].item()
            ends = done[i].nonzero().squeeze(-1).tolist()
            cums = reward[i].cumsum(0)
            previous = 0.0
            for end in ends:
                value = cums[end].item()
                finished.append(total + value - previous)
                total, previous = 0.0, value
            carry[i] = total + cums[-1].item() - previous
        self._surrogate_carry = carry if batch.ndim == 2 else None
        return finished

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        state = {
            "method": self.method.name,
            "frames": self.frames,
            "iteration": self.iteration,
            "elapsed": self.elapsed,
            "next_eval": self._next_eval,
            "next_checkpoint": self._next_checkpoint,
            "history": asdict(self.history),
            "config": asdict(self.config),
            "normalizer": self.normalizer.state_dict(),
            "actor": self.ppo.actor.state_dict(),
            "critic": self.ppo.critic.state_dict(),
            "actor_optimizer": self.ppo.actor_optimizer.state_dict(),
            "critic_optimizer": self.ppo.critic_optimizer.state_dict(),
            "rng": ckpt.rng_state(),
        }
        if self.adversarial is not None:
            state["discriminator"] = self.adversarial.discriminator.state_dict()
            state["discriminator_optimizer"] = self.adversarial.optimizer.state_dict()
        if self.regularizer is not None and self.regularizer.idm_trainer is not None:
            state["idm"] = self.regularizer.idm_trainer.state_dict()
        if self.reward_state is not None:
            state["reward"] = self.reward_state[0]()
        return state

    def load_state_dict(self, state: dict) -> None:
        if state["method"] != self.method.name:
            raise ValueError(f"checkpoint is a {state['method']!r} run, this is {self.method.name!r}.")
        self.frames, self.iteration = state["frames"], state["iteration"]
        self.elapsed = state.get("elapsed", 0.0)
        self._next_eval, self._next_checkpoint = state["next_eval"], state["next_checkpoint"]
        self.history = History(**state["history"])
        self.normalizer.load_state_dict(state["normalizer"])
        self.ppo.actor.load_state_dict(state["actor"])
        self.ppo.critic.load_state_dict(state["critic"])
        self.ppo.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.ppo.critic_optimizer.load_state_dict(state["critic_optimizer"])
        if self.adversarial is not None:
            self.adversarial.discriminator.load_state_dict(state["discriminator"])
            self.adversarial.optimizer.load_state_dict(state["discriminator_optimizer"])
        if self.regularizer is not None and self.regularizer.idm_trainer is not None:
            self.regularizer.idm_trainer.load_state_dict(state["idm"])
        if self.reward_state is not None and "reward" in state:
            self.reward_state[1](state["reward"])
        ckpt.set_rng_state(state["rng"])
