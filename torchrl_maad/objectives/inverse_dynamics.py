"""Negative log-likelihood of the inverse dynamics model (paper eq. 5)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from torchrl_maad.modules.inverse_dynamics import InverseDynamicsModel


class InverseDynamicsLoss(LossModule):
    """Trains p(a | s, s') on the agent's own ``(s, a, s')`` triplets.

    ``loss_inverse_dynamics = -E[log p(a | s, s')]`` (the paper's NLL, default), or the mean squared
    error of the posterior mean with ``loss_type="mse"`` (the released scripts' choice, which they
    paired with a fixed std of 0.01). Diagnostics, detached: ``idm_nll``, ``idm_mse`` (of the
    posterior mean) and ``idm_std`` (mean predicted std).

    Args:
        inverse_model (InverseDynamicsModel): the model to train. It reads ``s`` and ``s'`` at its
            own ``in_keys``.

    Keyword Args:
        loss_type (str): ``"nll"`` or ``"mse"``. Defaults to ``"nll"``.
        reduction (str): ``"mean"``, ``"sum"`` or ``"none"``. Defaults to ``"mean"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_maad.modules import InverseDynamicsModel
        >>> idm = InverseDynamicsModel(4, 2)
        >>> loss = InverseDynamicsLoss(idm)
        >>> td = TensorDict({"observation": torch.randn(16, 4), "action": torch.randn(16, 2),
        ...                  "next": {"observation": torch.randn(16, 4)}}, [16])
        >>> out = loss(td)
        >>> out["loss_inverse_dynamics"].backward()
        >>> sorted(out.keys())
        ['idm_mse', 'idm_nll', 'idm_std', 'loss_inverse_dynamics']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys.

        Attributes:
            action (NestedKey): the agent's action. Defaults to ``"action"``.
        """

        action: NestedKey = "action"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_inverse_dynamics", "idm_nll", "idm_mse", "idm_std"]

    def __init__(
        self,
        inverse_model: InverseDynamicsModel,
        *,
        loss_type: Literal["nll", "mse"] = "nll",
        reduction: Literal["mean", "sum", "none"] | None = None,
    ) -> None:
        if loss_type not in ("nll", "mse"):
            raise ValueError(f"loss_type must be 'nll' or 'mse', got {loss_type!r}.")
        super().__init__()
        self.inverse_model = inverse_model
        self.loss_type = loss_type
        self.reduction = "mean" if reduction is None else reduction

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        return [*self.inverse_model.in_keys, self.tensor_keys.action]

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.tensor_keys.action)
        dist = self.inverse_model.get_dist(tensordict)
        nll = -dist.log_prob(action)
        sq_err = (dist.mean - action).pow(2).mean(-1)
        per_sample = nll if self.loss_type == "nll" else sq_err
        std = dist.stddev if self.inverse_model.num_components == 1 else dist.component_distribution.stddev
        return TensorDict(
            loss_inverse_dynamics=self._reduce_loss(per_sample, tensordict=tensordict),
            idm_nll=nll.mean().detach(),
            idm_mse=sq_err.mean().detach(),
            idm_std=std.mean().detach(),
        )
