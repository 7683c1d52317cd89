"""MAAD's regulariser: KL between the inverse dynamics model and the policy on expert transitions."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import ProbabilisticTensorDictSequential, dispatch
from tensordict.utils import NestedKey
from torch import distributions as D
from torchrl.modules import TanhNormal
from torchrl.objectives import LossModule

from torchrl_maad.modules.inverse_dynamics import InverseDynamicsModel
from torchrl_maad.objectives._gaussian import diagonal_normal_kl
from torchrl_maad.objectives._tensor_path import (
    build_distribution,
    diagonal_normal_keys,
    diagonal_normal_params,
    two_stage_actor,
)

_ESTIMATORS = ("auto", "analytic", "mc")
_DIRECTIONS = ("forward", "reverse")
_WEIGHTS = ("none", "policy_variance")


def _is_diagonal_gaussian(dist: D.Distribution) -> bool:
    return isinstance(dist, D.Independent) and type(dist.base_dist) is D.Normal


def _policy_std(dist: D.Distribution) -> torch.Tensor:
    if isinstance(dist, TanhNormal):
        return dist.scale
    if _is_diagonal_gaussian(dist):
        return dist.base_dist.scale
    raise TypeError(
        f"weight='policy_variance' needs a Gaussian or TanhNormal policy, got {type(dist).__name__}."
    )


class KLToInverseModelLoss(LossModule):
    """``loss_kl_idm = coef * w * E_{(s,s') ~ expert} KL(p_idm(. | s, s') || pi(. | s))`` (paper eq. 6-7).

    The inverse dynamics model (IDM) is a frozen teacher: it is kept out of :meth:`parameters`
    and evaluated under ``torch.no_grad()``, so no gradient ever reaches it, while both the mean
    and the scale of the policy get gradients. The expert batch only needs ``s`` and ``s'``: the
    loss copies those two entries into a fresh TensorDict at the networks' own ``in_keys``, so an
    expert action that happens to sit in the batch can never be read.

    How the KL is computed:

    - ``estimator="analytic"``: closed form, when the IDM has one component (``K == 1``) and the
      policy is a diagonal Gaussian (:class:`~torchrl.modules.IndependentNormal`).
    - ``estimator="mc"``: an unbiased Monte-Carlo estimate with ``num_samples`` draws. Forward KL
      samples ``a ~ p_idm`` (no reparameterisation needed); reverse KL samples ``a ~ pi`` with
      ``rsample``. Required for mixtures (``K > 1``) or a :class:`~torchrl.modules.TanhNormal`
      policy, whose support is bounded: IDM samples are then clamped into it (``clamp_eps`` from
      the bounds), which makes that case a slightly biased estimate of a KL that is otherwise
      infinite.
    - ``estimator="auto"`` (default) picks the closed form whenever it exists.

    ``direction="forward"`` is the paper's choice (mode covering, fast early in training);
    ``"reverse"`` is KL(pi || p_idm), discussed in §4.2.

    ``weight="policy_variance"`` multiplies the KL by ``w = mean(2 * sigma_pi^2)``, detached, as the
    released code did (it turns the Gaussian KL's mean term into a plain squared error, like BC).
    The default ``weight="none"`` (``w = 1``) is the paper's plain KL. The released code's
    ``coef`` in {1, 10} was tuned *with* that weight; with ``weight="none"`` and a small policy
    std the plain KL is orders of magnitude larger, so a recipe reproducing the released results
    sets ``weight="policy_variance"`` (our recipes document their choice).

    Args:
        actor_network (ProbabilisticTensorDictSequential): the policy, e.g. a
            :class:`~torchrl.modules.ProbabilisticActor`, reading a single observation key.
        inverse_model (InverseDynamicsModel): the IDM p(a | s, s').

    Keyword Args:
        coef (float): ``lambda_reg``. Defaults to ``1.0``.
        direction (str): ``"forward"`` or ``"reverse"``. Defaults to ``"forward"``.
        estimator (str): ``"auto"``, ``"analytic"`` or ``"mc"``. Defaults to ``"auto"``.
        num_samples (int): Monte-Carlo samples per transition. Defaults to ``1`` (the released
            code's). More samples lower the variance, not the bias (there is none).
        weight (str): ``"none"`` or ``"policy_variance"``. Defaults to ``"none"``.
        clamp_eps (float): margin inside a bounded policy's support for clamped samples.
            Defaults to ``1e-4``.
        reduction (str): ``"mean"``, ``"sum"`` or ``"none"`` over transitions. Defaults to ``"mean"``.

    **Amortising the teacher.** The IDM does not change while the policy is optimised, so its
    distribution parameters on the expert set can be computed once per iteration with
    :meth:`annotate_teacher`; :meth:`forward` then rebuilds the IDM distribution from those
    entries instead of running the IDM at every minibatch (same result, less work).

    Outputs: ``loss_kl_idm`` (differentiable) and, detached, ``kl_idm`` (the mean KL estimate,
    without ``coef`` and ``w``) and ``kl_idm_weight`` (``w``). Summing every ``loss_*`` entry of this
    loss and of :class:`~torchrl.objectives.ClipPPOLoss` gives MAAD's policy objective.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
        >>> from torchrl.modules import IndependentNormal, ProbabilisticActor
        >>> from torchrl_maad.modules import InverseDynamicsModel
        >>> obs_dim, act_dim = 5, 2
        >>> net = torch.nn.Sequential(torch.nn.Linear(obs_dim, act_dim), AddStateIndependentNormalScale(act_dim))
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        ...     in_keys=["loc", "scale"], distribution_class=IndependentNormal, return_log_prob=True)
        >>> idm = InverseDynamicsModel(obs_dim, act_dim)
        >>> loss = KLToInverseModelLoss(actor, idm, coef=10.0)
        >>> expert = TensorDict({"observation": torch.randn(32, obs_dim),
        ...                      "next": {"observation": torch.randn(32, obs_dim)}}, [32])
        >>> out = loss(expert)
        >>> out["loss_kl_idm"].backward()
        >>> sorted(out.keys())
        ['kl_idm', 'kl_idm_weight', 'loss_kl_idm']
        >>> any(p.grad is not None for p in idm.parameters())
        False
    """

    @dataclass
    class _AcceptedKeys:
        """Where the expert batch holds its states.

        Attributes:
            observation (NestedKey): expert state ``s``. Defaults to ``"observation"``.
            next_observation (NestedKey): expert next state ``s'``. Defaults to
                ``("next", "observation")``.
        """

        observation: NestedKey = "observation"
        next_observation: NestedKey = ("next", "observation")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_kl_idm", "kl_idm", "kl_idm_weight"]

    actor_network: ProbabilisticTensorDictSequential
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        inverse_model: InverseDynamicsModel,
        *,
        coef: float = 1.0,
        direction: Literal["forward", "reverse"] = "forward",
        estimator: Literal["auto", "analytic", "mc"] = "auto",
        num_samples: int = 1,
        weight: Literal["none", "policy_variance"] = "none",
        clamp_eps: float = 1e-4,
        reduction: Literal["mean", "sum", "none"] | None = None,
    ) -> None:
        for name, value, allowed in (
            ("direction", direction, _DIRECTIONS),
            ("estimator", estimator, _ESTIMATORS),
            ("weight", weight, _WEIGHTS),
        ):
            if value not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {value!r}.")
        if num_samples < 1:
            raise ValueError(f"num_samples must be >= 1, got {num_samples}.")
        if len(actor_network.in_keys) != 1:
            raise ValueError(
                "KLToInverseModelLoss expects a policy reading one observation key, got "
                f"in_keys={actor_network.in_keys}."
            )
        super().__init__()
        self.convert_to_functional(actor_network, "actor_network")
        # A frozen teacher: stored outside nn.Module registration so parameters() is the actor's.
        self.__dict__["inverse_model"] = inverse_model
        self.register_buffer("coef", torch.tensor(float(coef)))
        self.direction = direction
        self.estimator = estimator
        self.num_samples = num_samples
        self.weight = weight
        self.clamp_eps = clamp_eps
        self.reduction = "mean" if reduction is None else reduction
        # Same Parameter objects as the actor's own (no copies, no targets): the policy can then be
        # evaluated directly on tensors, which is several times cheaper than the TensorDict route.
        own = {id(p) for p in actor_network.parameters()}
        shared = all(id(p) in own for p in self.actor_network_params.values(True, True))
        self._fast_policy = two_stage_actor(actor_network) if shared else None

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        return [self.tensor_keys.observation, self.tensor_keys.next_observation]

    def _module_inputs(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.tensor_keys.observation)
        next_obs = tensordict.get(self.tensor_keys.next_observation)
        idm = self.inverse_model
        inputs = TensorDict(batch_size=tensordict.batch_size, device=tensordict.device)
        inputs.set(self.actor_network.in_keys[0], obs)
        inputs.set(idm.observation_key, obs)
        inputs.set(idm.next_observation_key, next_obs)
        for key in idm.dist_params_keys:
            value = tensordict.get(key, None)
            if value is not None:
                inputs.set(key, value)
        return inputs

    @torch.no_grad()
    def annotate_teacher(self, tensordict: TensorDictBase) -> TensorDictBase:
        """A shallow copy of ``tensordict`` carrying the IDM's distribution parameters.

        Call it after each IDM update on the expert set; minibatches indexed from the result
        skip the IDM forward pass in :meth:`forward`.
        """
        inputs = self._module_inputs(tensordict.exclude(*self.inverse_model.dist_params_keys))
        params = self.inverse_model.module[0](inputs)
        out = tensordict.copy()
        for key in self.inverse_model.dist_params_keys:
            out.set(key, params.get(key))
        return out

    def _has_teacher_params(self, tensordict: TensorDictBase) -> bool:
        keys = tensordict.keys()
        return all(key in keys for key in self.inverse_model.dist_params_keys)

    def _teacher(self, tensordict: TensorDictBase) -> D.Distribution:
        """The IDM's distribution: rebuilt from annotated parameters, else by running the IDM."""
        idm = self.inverse_model
        with torch.no_grad():
            if self._has_teacher_params(tensordict):
                return build_distribution(idm.module[-1], tensordict.get)
            return idm.get_dist(self._module_inputs(tensordict))

    def _policy(self, tensordict: TensorDictBase) -> D.Distribution:
        if self._fast_policy is not None:
            params, dist = self._fast_policy
            out = params.module(tensordict.get(self.tensor_keys.observation))
            values = dict(zip(params.out_keys, out if isinstance(out, tuple) else (out,)))
            return build_distribution(dist, values.__getitem__)
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            return self.actor_network.get_dist(self._module_inputs(tensordict))

    def _use_analytic(self, p_idm: D.Distribution, pi: D.Distribution) -> bool:
        closed_form = _is_diagonal_gaussian(p_idm) and _is_diagonal_gaussian(pi)
        if self.estimator == "analytic" and not closed_form:
            raise ValueError(
                "estimator='analytic' needs a one-component IDM and a diagonal Gaussian policy; got "
                f"{type(p_idm).__name__} and {type(pi).__name__}. Use estimator='mc'."
            )
        return closed_form and self.estimator != "mc"

    def _clamp_to_support(self, action: torch.Tensor, pi: D.Distribution) -> torch.Tensor:
        if not isinstance(pi, TanhNormal):
            return action
        margin = self.clamp_eps * (pi.high - pi.low)
        return action.clamp(pi.low + margin, pi.high - margin)

    def _kl(self, p_idm: D.Distribution, pi: D.Distribution) -> torch.Tensor:
        if self._use_analytic(p_idm, pi):
            pair = (p_idm, pi) if self.direction == "forward" else (pi, p_idm)
            return D.kl_divergence(*pair)
        shape = torch.Size([self.num_samples])
        if self.direction == "forward":
            action = self._clamp_to_support(p_idm.sample(shape), pi)
            return (p_idm.log_prob(action) - pi.log_prob(action)).mean(0)
        action = pi.rsample(shape)
        return (pi.log_prob(action) - p_idm.log_prob(action)).mean(0)

    def _weight(self, pi: D.Distribution) -> torch.Tensor:
        if self.weight == "none":
            return torch.ones((), device=self.coef.device)
        return (2 * _policy_std(pi).pow(2)).mean().detach()

    # ------------------------------------------------------------------ tensor path
    def tensor_inputs(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, ...] | None:
        """``(observation, teacher loc, teacher scale)`` for :meth:`forward_tensors`, or ``None``.

        The tensor path needs an expert set annotated by :meth:`annotate_teacher`, a one-component
        IDM, a two-stage diagonal-Gaussian policy sharing its parameters with the loss, and the
        closed-form estimator (``"auto"`` or ``"analytic"``).
        """
        if self._fast_policy is None or self.estimator == "mc" or not self._has_teacher_params(tensordict):
            return None
        if any(key in tensordict.keys(True) for key in self._loss_mask_keys()):
            return None
        teacher = diagonal_normal_keys(self.inverse_model.module[-1])
        if teacher is None or diagonal_normal_keys(self._fast_policy[1]) is None:
            return None
        return (tensordict.get(self.tensor_keys.observation), *(tensordict.get(key) for key in teacher))

    @property
    def tensor_policy(self):
        """The policy's parameter module the tensor path runs (``None`` without a shared two-stage actor)."""
        return None if self._fast_policy is None else self._fast_policy[0]

    def forward_tensors(
        self,
        observation: torch.Tensor,
        teacher_loc: torch.Tensor,
        teacher_scale: torch.Tensor,
        *,
        policy_params: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> dict[str, torch.Tensor]:
        """:meth:`forward` on tensors (see :meth:`tensor_inputs`); returns its entries as a dict.

        ``policy_params``, if given, is the policy's ``(loc, scale)`` on ``observation`` already
        computed by the caller (e.g. in one actor pass shared with the PPO minibatch).
        """
        if policy_params is None:
            params, dist = self._fast_policy
            policy_params = diagonal_normal_params(params, diagonal_normal_keys(dist), observation)
        loc, scale = policy_params
        pair = (teacher_loc, teacher_scale, loc, scale)
        kl = diagonal_normal_kl(*pair) if self.direction == "forward" else diagonal_normal_kl(*pair[2:], *pair[:2])
        weight = torch.ones((), device=self.coef.device) if self.weight == "none" else (2 * scale.pow(2)).mean().detach()
        loss = self._reduce_loss(self.coef * weight * kl)
        return {"loss_kl_idm": loss, "kl_idm": kl.mean().detach(), "kl_idm_weight": weight}

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        inputs = self.tensor_inputs(tensordict)
        if inputs is not None:
            return TensorDict(self.forward_tensors(*inputs), batch_size=[])
        p_idm = self._teacher(tensordict)
        pi = self._policy(tensordict)
        kl = self._kl(p_idm, pi)
        weight = self._weight(pi)
        loss = self._reduce_loss(self.coef * weight * kl, tensordict=tensordict)
        out = TensorDict(loss_kl_idm=loss, kl_idm=kl.mean().detach(), kl_idm_weight=weight)
        self._clear_weakrefs(tensordict, out, "actor_network_params")
        return out
