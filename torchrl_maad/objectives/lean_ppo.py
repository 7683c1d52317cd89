"""``ClipPPOLoss`` with a tensor-level minibatch path for a diagonal-Gaussian actor and a value MLP.

PPO's update runs hundreds of minibatches of 64 per rollout. With networks that small, most of a
``ClipPPOLoss`` call is machinery (building distributions with argument validation, intermediate
TensorDicts, key lookups), not arithmetic. :class:`LeanClipPPOLoss` computes the same
clipped objective and critic loss directly on five tensors; it is a ``ClipPPOLoss`` in every
other respect and falls back to the parent's forward for any setting it does not cover.
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, dispatch
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.utils import distance_loss

from torchrl_maad.objectives._gaussian import diagonal_normal_entropy, diagonal_normal_log_prob
from torchrl_maad.objectives._tensor_path import diagonal_normal_keys, diagonal_normal_params, two_stage_actor

__all__ = ["LeanClipPPOLoss"]


class LeanClipPPOLoss(ClipPPOLoss):
    """:class:`~torchrl.objectives.ClipPPOLoss` with a fast path on plain tensors.

    Same arguments and outputs as ``ClipPPOLoss``. The fast path is taken when all of these
    hold (:attr:`lean_unsupported` says which one does not):

    - the actor is a two-stage ``ProbabilisticTensorDictSequential`` (a ``TensorDictModule``
      writing ``loc`` and ``scale``, then an :class:`~torchrl.modules.IndependentNormal`), like
      :func:`~torchrl_maad.modules.make_gaussian_actor`'s;
    - the critic is a ``TensorDictModule`` with one input and the value as its one output;
    - ``functional=False`` (the networks' own parameters are the loss's), no ``delay_actor``,
      no ``clip_value``, no ``max_importance_ratio``, no per-head entropy coefficients, no
      ``normalize_advantage`` (standardise in the loop), no ``separate_losses``;
    - ``reduction`` is ``"mean"`` or ``"sum"`` and the input has no loss mask;
    - the input carries the advantage (the trainer computes GAE once per epoch).

    Otherwise :meth:`forward` is ``ClipPPOLoss.forward``. :meth:`forward_tensors` is the fast path
    itself, for loops that keep their rollout as tensors and skip TensorDict indexing too:
    read the columns once with :meth:`tensor_inputs`, then index each minibatch out of them.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_maad.modules import make_gaussian_actor, make_value_network
        >>> actor, critic = make_gaussian_actor(3, 2), make_value_network(3)
        >>> loss = LeanClipPPOLoss(actor, critic, functional=False, loss_critic_type="l2")
        >>> loss.lean_unsupported is None
        True
        >>> data = actor(TensorDict({"observation": torch.randn(8, 3)}, [8])).detach()
        >>> data["advantage"], data["value_target"] = torch.randn(8, 1), torch.randn(8, 1)
        >>> reference = ClipPPOLoss(actor, critic, functional=False, loss_critic_type="l2")(data)
        >>> out = loss(data)
        >>> torch.allclose(out["loss_objective"], reference["loss_objective"])
        True
        >>> torch.allclose(out["loss_critic"], reference["loss_critic"])
        True
    """

    def __init__(self, actor_network, critic_network=None, **kwargs) -> None:
        super().__init__(actor_network, critic_network, **kwargs)
        self._param_keys = None
        self._actor_params, self.lean_unsupported = self._lean_setup()

    def _lean_setup(self) -> tuple[TensorDictModule | None, str | None]:
        stages = two_stage_actor(self.actor_network)
        if stages is None:
            return None, "the actor is not a two-stage probabilistic actor"
        params, dist = stages
        self._param_keys = diagonal_normal_keys(dist)
        if self._param_keys is None:
            return None, f"the distribution is {dist.distribution_class.__name__}, not a plain IndependentNormal"
        checks = {
            "functional=True": self.functional,
            "delay_actor=True": self.delay_actor,
            "clip_value is set": bool(self.clip_value),
            "max_importance_ratio is set": self.max_importance_ratio is not None,
            "per-head entropy coefficients": self._entropy_coeff_map is not None,
            f"reduction={self.reduction!r}": self.reduction not in ("mean", "sum"),
            "normalize_advantage=True": self.normalize_advantage,
            "separate_losses=True": self.separate_losses,
        }
        for reason, failed in checks.items():
            if failed:
                return None, reason
        critic = self.critic_network
        if self._has_critic and (
            not isinstance(critic, TensorDictModule)
            or len(critic.in_keys) != 1
            or list(critic.out_keys) != [self.tensor_keys.value]
        ):
            return None, "the critic is not a one-input TensorDictModule writing the value"
        return params, None

    # ------------------------------------------------------------------ the fast path
    def _reduce(self, value: torch.Tensor) -> torch.Tensor:
        return value.mean() if self.reduction == "mean" else value.sum()

    @property
    def tensor_policy(self) -> TensorDictModule | None:
        """The actor's parameter module the tensor path runs (``None`` when it does not apply)."""
        return self._actor_params

    def policy_params(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The actor's ``(loc, scale)`` on ``observation`` (a plain tensor), with gradients."""
        if self.lean_unsupported is not None:
            raise RuntimeError(f"LeanClipPPOLoss cannot take the tensor path: {self.lean_unsupported}.")
        return diagonal_normal_params(self._actor_params, self._param_keys, observation)

    def forward_tensors(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        sample_log_prob: torch.Tensor,
        advantage: torch.Tensor,
        value_target: torch.Tensor | None = None,
        *,
        policy_params: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> dict[str, torch.Tensor]:
        """The loss on tensors: shapes ``[B, obs]``, ``[B, act]``, ``[B]``, ``[B, 1]``, ``[B, 1]``.

        ``policy_params``, if given, is the actor's ``(loc, scale)`` on ``observation`` already
        computed by the caller (:meth:`policy_params` on a larger batch that also feeds another
        loss: one actor pass instead of two). Returns the entries of :meth:`forward`'s output as a
        dict. Raises ``RuntimeError`` if the fast path is not supported (see :attr:`lean_unsupported`).
        """
        loc, scale = self.policy_params(observation) if policy_params is None else policy_params
        log_weight = (diagonal_normal_log_prob(action, loc, scale) - sample_log_prob).unsqueeze(-1)
        low, high = self._clip_bounds
        clipped = log_weight.clamp(low, high)
        gain = torch.minimum(log_weight.exp() * advantage, clipped.exp() * advantage)
        out = {"loss_objective": self._reduce(-gain)}
        with torch.no_grad():
            lw = log_weight.detach()
            out["clip_fraction"] = (clipped.detach() != lw).to(lw.dtype).mean()
            out["kl_approx"] = -lw.mean()
        if self.entropy_bonus:
            entropy = diagonal_normal_entropy(scale).unsqueeze(-1)
            out["entropy"] = entropy.detach().mean()
            out["loss_entropy"] = self._reduce(-self.entropy_coeff * entropy)
        if self._has_critic:
            if value_target is None:
                raise KeyError("the critic loss needs value_target.")
            value = self.critic_network.module(observation)
            out["loss_critic"] = self._reduce(self.critic_coeff * distance_loss(value_target, value, self.loss_critic_type))
            if self.log_explained_variance:
                with torch.no_grad():
                    target, pred = value_target.detach(), value.detach()
                    resid = torch.var(target - pred, correction=0, dim=0)
                    total = torch.var(target, correction=0, dim=0)
                    out["explained_variance"] = 1.0 - resid / (total + torch.finfo(target.dtype).eps)
        with torch.no_grad():
            lw = lw.squeeze(-1)
            out["ESS"] = (2 * lw.logsumexp(0) - (2 * lw).logsumexp(0)).exp() / lw.shape[0]
            ratio = lw.exp()
            out["max_ratio"], out["mean_ratio"] = ratio.max(), ratio.mean()
        return out

    def tensor_inputs(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, ...] | None:
        """The arguments of :meth:`forward_tensors` read from ``tensordict`` (a flat batch), or
        ``None`` when the fast path does not apply to it."""
        keys = self.tensor_keys
        if self.lean_unsupported is not None or tensordict.ndim != 1:
            return None
        present = tensordict.keys(True)
        if keys.advantage not in present or any(key in present for key in self._loss_mask_keys()):
            return None
        return (
            tensordict.get(self._actor_params.in_keys[0]),
            tensordict.get(keys.action),
            tensordict.get(keys.sample_log_prob),
            tensordict.get(keys.advantage),
            tensordict.get(keys.value_target, None),
        )

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        inputs = self.tensor_inputs(tensordict)
        if inputs is None:
            return super().forward(tensordict)
        return TensorDict(self.forward_tensors(*inputs))

