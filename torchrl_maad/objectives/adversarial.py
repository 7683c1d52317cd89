"""Discriminator loss of adversarial imitation (GAIfO, MAAD-AIL, GAIL-BC).

Why not :class:`torchrl.objectives.GAILLoss` with remapped keys? It can be driven on (s, s') data
through ``set_keys`` (``tests/objectives/test_adversarial.py`` does it), and its BCE equals ours on
the same probabilities, but it differs from what MAAD needs in ways keys cannot fix:

- it returns ``"loss"`` (BCE and penalty summed) instead of separate ``loss_*`` terms, so trainers
  that sum every ``loss_*`` entry miss it and the terms cannot be logged apart;
- it applies ``nn.BCELoss`` to the discriminator's output, so the network must end in a sigmoid
  (and its ``d_logits`` then hold probabilities), which saturates where ``BCEWithLogits`` does not;
- its gradient penalty mixes expert and agent inputs with a per-ELEMENT uniform weight, whereas
  WGAN-GP (and the released MAAD code) draw one weight per SAMPLE, so that interpolates lie on the
  segment between two samples;
- the expert and agent batches must have the same size and live side by side in one tensordict;
- there is no Bernoulli-entropy bonus (the released code uses ``0.001``) and no R1 option.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch, TensorDictModule
from tensordict.utils import NestedKey

from torchrl.objectives.common import LossModule

__all__ = ["AdversarialDiscriminatorLoss", "bernoulli_entropy_from_logits"]

_PENALTIES = ("wgan-gp", "r1", None)


def bernoulli_entropy_from_logits(logits: torch.Tensor) -> torch.Tensor:
    """Entropy of ``Bernoulli(sigmoid(logits))``, elementwise and stable for large ``|logits|``.

    Uses ``H = softplus(z) - z * sigmoid(z)``.

    Examples:
        >>> float(bernoulli_entropy_from_logits(torch.zeros(())))  # log(2)
        0.6931471824645996
    """
    return F.softplus(logits) - logits * torch.sigmoid(logits)


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


class AdversarialDiscriminatorLoss(LossModule):
    r"""BCE + entropy bonus + gradient penalty for an adversarial-imitation discriminator.

    .. math::

        \mathcal{L} = \underbrace{\mathrm{BCE}(D(x_E), 1) \cup \mathrm{BCE}(D(x_A), 0)}_{
        \texttt{loss\_discriminator}}
        - \underbrace{c_H\,\mathbb{E}[H(\sigma(D(x)))]}_{-\texttt{loss\_entropy}}
        + \underbrace{\lambda\,\mathrm{GP}}_{\texttt{loss\_gradient\_penalty}}

    where ``D`` returns logits (expert = 1, agent = 0). Summing every ``loss_*`` entry of the output
    gives the total to back-propagate.

    **Input convention.** ONE tensordict (batch size ``[]``) holding two sub-tensordicts, at
    ``tensor_keys.expert`` (default ``"expert"``) and ``tensor_keys.agent`` (default ``"agent"``),
    each with the discriminator's ``in_keys`` (e.g. ``"observation"`` and
    ``("next", "observation")``). The two sides may have different (and multi-dimensional) batch
    sizes; they are flattened to ``[N_E]`` and ``[N_A]`` samples of vector features. The inputs are
    detached: this loss trains the discriminator only.

    **Reduction.** As in the released MAAD code, the BCE and entropy terms average over the
    concatenated ``N_E + N_A`` samples, so both sides weigh the same when the sizes are equal (a
    larger side weighs proportionally more otherwise). ``reduction="none"`` returns those
    per-sample vectors (expert samples first) and the per-pair penalty.

    **Gradient penalty** (gradients are taken w.r.t. the raw inputs read from the tensordict, all
    in_keys concatenated; the penalty acts on the logit):

    - ``"wgan-gp"``: ``mean((||grad D(x_hat)|| - 1)^2)`` with ``x_hat = a x_E + (1 - a) x_A`` and one
      ``a ~ U(0, 1)`` per sample pair, shared by every in_key. Expert sample ``i`` is paired with
      agent sample ``i`` when ``N_E == N_A``; otherwise the smaller side is resampled with
      replacement to the size of the larger, so that every sample of the larger side is used.
    - ``"r1"``: zero-centred ``mean(||grad D(x_E)||^2)`` on expert samples (no 1/2 factor).
    - ``None``: no penalty (and no ``loss_gradient_penalty`` / ``gradient_penalty`` outputs).

    Args:
        discriminator_network (TensorDictModule): writes the logit at
            ``tensor_keys.discriminator_pred``, e.g. a
            :class:`~torchrl_maad.modules.discriminator.Discriminator`.

    Keyword Args:
        entropy_coeff (float): weight of the Bernoulli-entropy bonus. Defaults to ``0.001``.
            Schedulable: ``loss.entropy_coeff = 0.0`` updates the buffer in place.
        gp_lambda (float): weight of the gradient penalty. Defaults to ``10.0``. Schedulable.
        gradient_penalty (str or None): ``"wgan-gp"`` (default), ``"r1"`` or ``None``.
        reduction (str, optional): ``"mean"`` (default), ``"sum"`` or ``"none"``.
        generator (torch.Generator, optional): source of the interpolation weights and of the
            resampling indices, for reproducible penalties.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_maad.modules.discriminator import Discriminator
        >>> disc = Discriminator(3, num_cells=(16, 16))
        >>> loss = AdversarialDiscriminatorLoss(disc)
        >>> def batch(n):
        ...     return TensorDict(
        ...         {"observation": torch.randn(n, 3), ("next", "observation"): torch.randn(n, 3)}, [n]
        ...     )
        >>> data = TensorDict(expert=batch(8), agent=batch(12))
        >>> out = loss(data)
        >>> sorted(key for key in out.keys() if key.startswith("loss_"))
        ['loss_discriminator', 'loss_entropy', 'loss_gradient_penalty']
        >>> total = sum(value for key, value in out.items() if key.startswith("loss_"))
        >>> total.backward()
        >>> out["expert_accuracy"].shape
        torch.Size([])
    """

    @dataclass
    class _AcceptedKeys:
        """Maintains default values for all configurable tensordict keys.

        Attributes:
            expert (NestedKey): sub-tensordict with the expert samples. Defaults to ``"expert"``.
            agent (NestedKey): sub-tensordict with the agent samples. Defaults to ``"agent"``.
            discriminator_pred (NestedKey): where the discriminator writes its logit. Defaults to
                the discriminator's first out_key (``"d_logits"`` for
                :class:`~torchrl_maad.modules.discriminator.Discriminator`).
        """

        expert: NestedKey = "expert"
        agent: NestedKey = "agent"
        discriminator_pred: NestedKey = "d_logits"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    _schedulable_buffers = frozenset({"entropy_coeff", "gp_lambda"})

    discriminator_network: TensorDictModule
    discriminator_network_params: TensorDictParams
    target_discriminator_network_params: TensorDictParams

    def __init__(
        self,
        discriminator_network: TensorDictModule,
        *,
        entropy_coeff: float = 0.001,
        gp_lambda: float = 10.0,
        gradient_penalty: Literal["wgan-gp", "r1"] | None = "wgan-gp",
        reduction: Literal["mean", "sum", "none"] | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        if gradient_penalty not in _PENALTIES:
            raise ValueError(f"gradient_penalty must be one of {_PENALTIES}, got {gradient_penalty!r}.")
        if reduction is None:
            reduction = "mean"
        super().__init__()
        self._in_keys = None
        self._out_keys = None
        self.convert_to_functional(discriminator_network, "discriminator_network", create_target_params=False)
        self.register_buffer("entropy_coeff", torch.tensor(float(entropy_coeff)))
        self.register_buffer("gp_lambda", torch.tensor(float(gp_lambda)))
        self.gradient_penalty = gradient_penalty
        self.reduction = reduction
        self.generator = generator
        pred_key = discriminator_network.out_keys[0]
        if pred_key != self.default_keys.discriminator_pred:
            self.set_keys(discriminator_pred=pred_key)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def set_keys(self, **kwargs) -> None:
        super().set_keys(**kwargs)
        self._in_keys = None

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            self._in_keys = [
                (*_as_tuple(side), *_as_tuple(key))
                for side in (self.tensor_keys.expert, self.tensor_keys.agent)
                for key in self.discriminator_network.in_keys
            ]
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values) -> None:
        self._in_keys = values

    @property
    def out_keys(self) -> list[str]:
        if self._out_keys is None:
            keys = ["loss_discriminator", "loss_entropy"]
            if self.gradient_penalty is not None:
                keys.append("loss_gradient_penalty")
            keys += ["expert_accuracy", "agent_accuracy", "expert_prob", "agent_prob", "entropy"]
            if self.gradient_penalty is not None:
                keys.append("gradient_penalty")
            self._out_keys = keys
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values) -> None:
        self._out_keys = values

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes the discriminator losses and detached diagnostics.

        Args:
            tensordict (TensorDictBase): holds the expert and agent sub-tensordicts.

        Returns:
            A tensordict with batch size ``[]`` and the entries listed in :attr:`out_keys`.
        """
        expert = self._read_inputs(tensordict.get(self.tensor_keys.expert))
        agent = self._read_inputs(tensordict.get(self.tensor_keys.agent))
        n_expert = self._num_samples(expert)
        logits = self._logits({key: torch.cat([expert[key], agent[key]]) for key in expert})
        labels = torch.zeros_like(logits)
        labels[:n_expert] = 1.0
        bce = F.binary_cross_entropy_with_logits(logits, labels, reduction="none")
        entropy = bernoulli_entropy_from_logits(logits)
        out = {
            "loss_discriminator": self._reduce_loss(bce),
            "loss_entropy": self._reduce_loss(-self.entropy_coeff * entropy),
        }
        if self.gradient_penalty is not None:
            penalty = self._penalty(expert, agent)
            out["loss_gradient_penalty"] = self._reduce_loss(self.gp_lambda * penalty)
            out["gradient_penalty"] = penalty.detach().mean()
        out.update(self._diagnostics(logits.detach(), n_expert, entropy.detach()))
        td_out = TensorDict(out, batch_size=[])
        self._clear_weakrefs(tensordict, td_out, "discriminator_network_params", "target_discriminator_network_params")
        return td_out

    def _read_inputs(self, data: TensorDictBase) -> dict[NestedKey, torch.Tensor]:
        """Flattens one side to ``{in_key: [N, features]}`` (detached)."""
        inputs = {}
        for key in self.discriminator_network.in_keys:
            value = data.get(key)
            inputs[key] = value.detach().reshape(-1, value.shape[-1])
        sizes = {value.shape[0] for value in inputs.values()}
        if len(sizes) != 1:
            raise ValueError(f"the discriminator inputs hold different numbers of samples: {sorted(sizes)}.")
        return inputs

    @staticmethod
    def _num_samples(inputs: dict[NestedKey, torch.Tensor]) -> int:
        return next(iter(inputs.values())).shape[0]

    def _logits(self, inputs: dict[NestedKey, torch.Tensor]) -> torch.Tensor:
        """Per-sample logits ``[N]`` of the (functional) discriminator."""
        data = TensorDict(inputs, batch_size=[self._num_samples(inputs)])
        with self.discriminator_network_params.to_module(self.discriminator_network, preserve_module_state=False):
            logits = self.discriminator_network(data).get(self.tensor_keys.discriminator_pred)
        return logits.reshape(-1)

    def _input_gradients(self, inputs: dict[NestedKey, torch.Tensor]) -> torch.Tensor:
        """``grad_x D(x)`` for every sample, all inputs concatenated: ``[N, sum(features)]``."""
        # Enabled even under no_grad (e.g. evaluation), where no higher-order graph is kept.
        create_graph = torch.is_grad_enabled()
        with torch.enable_grad():
            inputs = {key: value.detach().requires_grad_(True) for key, value in inputs.items()}
            logits = self._logits(inputs)
            grads = torch.autograd.grad(logits.sum(), list(inputs.values()), create_graph=create_graph)
        return torch.cat(grads, dim=-1)

    def _penalty(self, expert: dict, agent: dict) -> torch.Tensor:
        """Unscaled per-sample gradient penalty."""
        if self.gradient_penalty == "r1":
            grads = self._input_gradients(expert)
            return grads.pow(2).sum(-1)
        expert, agent = self._pair(expert, agent)
        first = next(iter(expert.values()))
        alpha = self._sample_alpha(first.shape[0], device=first.device, dtype=first.dtype)
        mixed = {key: alpha * expert[key] + (1 - alpha) * agent[key] for key in expert}
        grads = self._input_gradients(mixed)
        return (grads.norm(dim=-1) - 1).pow(2)

    def _pair(self, expert: dict, agent: dict) -> tuple[dict, dict]:
        """Brings both sides to the size of the larger one (identity when they match)."""
        n_expert, n_agent = self._num_samples(expert), self._num_samples(agent)
        if n_expert == n_agent:
            return expert, agent
        size = max(n_expert, n_agent)
        if n_expert < n_agent:
            return self._resample(expert, size), agent
        return expert, self._resample(agent, size)

    def _resample(self, inputs: dict, size: int) -> dict:
        first = next(iter(inputs.values()))
        device = self.generator.device if self.generator is not None else first.device
        index = torch.randint(first.shape[0], (size,), generator=self.generator, device=device)
        index = index.to(first.device)
        return {key: value[index] for key, value in inputs.items()}

    def _sample_alpha(self, num: int, *, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
        """One interpolation weight per sample pair, shape ``[num, 1]``."""
        gen_device = self.generator.device if self.generator is not None else device
        alpha = torch.rand((num, 1), generator=self.generator, device=gen_device)
        return alpha.to(device=device, dtype=dtype)

    @staticmethod
    def _diagnostics(logits: torch.Tensor, n_expert: int, entropy: torch.Tensor) -> dict[str, torch.Tensor]:
        expert_logits, agent_logits = logits[:n_expert], logits[n_expert:]
        return {
            "expert_accuracy": (expert_logits > 0).float().mean(),
            "agent_accuracy": (agent_logits < 0).float().mean(),
            "expert_prob": torch.sigmoid(expert_logits).mean(),
            "agent_prob": torch.sigmoid(agent_logits).mean(),
            "entropy": entropy.mean(),
        }
