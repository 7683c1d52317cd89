"""Online training of the inverse dynamics model from a replay buffer of agent transitions."""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyTensorStorage, RandomSampler, ReplayBuffer

from torchrl_maad.objectives.inverse_dynamics import InverseDynamicsLoss


@dataclass
class InverseDynamicsStats:
    """What one :meth:`InverseDynamicsTrainer.train` call did."""

    steps: int
    loss: float
    best_loss: float
    converged: bool
    buffer_size: int
    heldout_nll: float | None = None
    heldout_mse: float | None = None
    heldout_r2: float | None = None

    def to_dict(self, prefix: str = "idm/") -> dict[str, float]:
        return {f"{prefix}{k}": float(v) for k, v in asdict(self).items() if v is not None}


def r2_score(prediction: torch.Tensor, target: torch.Tensor) -> float:
    """Coefficient of determination, averaged uniformly over action dimensions.

    Matches ``sklearn.metrics.r2_score(target, prediction)`` with the default
    ``multioutput="uniform_average"``.
    """
    prediction = prediction.reshape(-1, prediction.shape[-1]).double()
    target = target.reshape(-1, target.shape[-1]).double()
    residual = (target - prediction).pow(2).sum(0)
    total = (target - target.mean(0)).pow(2).sum(0)
    return float((1 - residual / total).mean())


class InverseDynamicsTrainer:
    """Algorithm 1's inner loop: push (s, a, s') triplets, then train the IDM "until convergence".

    Triplets are kept in a FIFO :class:`~torchrl.data.ReplayBuffer` (``LazyTensorStorage``, the
    ``capacity`` most recent transitions) and minibatches are drawn uniformly with replacement.
    Each :meth:`train` call warm-starts from the current weights and optimiser state and takes
    single minibatch steps until ``patience`` consecutive steps fail to beat the running minimum
    of the minibatch loss (the released code's rule), or ``max_steps`` is reached.

    Args:
        loss_module (InverseDynamicsLoss): the IDM's loss; its model is what gets trained.

    Keyword Args:
        optimizer (torch.optim.Optimizer, optional): defaults to Adam at ``lr`` over the model.
        lr (float): learning rate of the default optimiser. Defaults to ``1e-4`` (paper's table).
        capacity (int): replay buffer size. Defaults to ``100_000``.
        batch_size (int): minibatch size. Defaults to ``64``.
        patience (int): consecutive non-improving steps that end a call. Defaults to ``10``.
        max_steps (int): hard cap on steps per call. Defaults to ``10_000``.
        min_steps (int): steps always taken before the patience rule applies. Defaults to ``0``.
        max_grad_norm (float, optional): gradient clipping. Defaults to ``None``.
        device (torch.device, optional): where the buffer lives. Defaults to the model's device.
        generator (torch.Generator, optional): makes minibatch sampling reproducible.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_maad.modules import InverseDynamicsModel
        >>> from torchrl_maad.objectives import InverseDynamicsLoss
        >>> idm = InverseDynamicsModel(3, 2)
        >>> trainer = InverseDynamicsTrainer(InverseDynamicsLoss(idm), lr=1e-3, max_steps=50)
        >>> s, a = torch.randn(500, 3), torch.randn(500, 2)
        >>> trainer.extend(TensorDict({"observation": s, "action": a,
        ...                            "next": {"observation": s + a.sum(-1, keepdim=True)}}, [500]))
        >>> stats = trainer.train()
        >>> 0 < stats.steps <= 50, stats.buffer_size
        (True, 500)
    """

    def __init__(
        self,
        loss_module: InverseDynamicsLoss,
        *,
        optimizer: torch.optim.Optimizer | None = None,
        lr: float = 1e-4,
        capacity: int = 100_000,
        batch_size: int = 64,
        patience: int = 10,
        max_steps: int = 10_000,
        min_steps: int = 0,
        max_grad_norm: float | None = None,
        device: torch.device | str | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        if patience < 1 or max_steps < 1 or batch_size < 1 or capacity < 1:
            raise ValueError("patience, max_steps, batch_size and capacity must all be >= 1.")
        self.loss_module = loss_module
        model = loss_module.inverse_model
        if device is None:
            device = next(model.parameters()).device
        # foreach: one fused update instead of a Python loop over tensors (much faster on CPU).
        self.optimizer = optimizer or torch.optim.Adam(model.parameters(), lr=lr, foreach=True)
        self.batch_size = batch_size
        self.patience = patience
        self.max_steps = max_steps
        self.min_steps = min_steps
        self.max_grad_norm = max_grad_norm
        self.generator = generator
        self.buffer = ReplayBuffer(
            storage=LazyTensorStorage(capacity, device=device),
            sampler=RandomSampler(),
            batch_size=batch_size,
        )
        self.total_steps = 0

    @property
    def keys(self) -> list[NestedKey]:
        """The entries kept per transition: the model's ``s``/``s'`` keys and the action."""
        return list(dict.fromkeys(self.loss_module.in_keys))

    def extend(self, tensordict: TensorDictBase) -> None:
        """Add a (possibly ``[N, T]``-shaped) batch of agent transitions to the buffer."""
        missing = [k for k in self.keys if k not in tensordict.keys(include_nested=True)]
        if missing:
            raise KeyError(f"the batch lacks {missing}; the IDM buffer needs {self.keys}.")
        self.buffer.extend(tensordict.select(*self.keys).reshape(-1))

    def _sample(self) -> TensorDictBase:
        if self.generator is None:
            return self.buffer.sample()
        index = torch.randint(len(self.buffer), (self.batch_size,), generator=self.generator)
        return self.buffer[index]

    def _step(self, batch: TensorDictBase) -> float:
        loss = self.loss_module(batch)["loss_inverse_dynamics"]
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(self.loss_module.parameters(), self.max_grad_norm)
        self.optimizer.step()
        return loss.item()

    def train(
        self, *, max_steps: int | None = None, heldout: TensorDictBase | None = None
    ) -> InverseDynamicsStats:
        """Train until the patience rule fires; optionally evaluate on a held-out batch."""
        if len(self.buffer) == 0:
            raise RuntimeError("the IDM replay buffer is empty: call extend() with agent transitions first.")
        max_steps = self.max_steps if max_steps is None else max_steps
        best, since_best, steps, loss = float("inf"), 0, 0, float("nan")
        self.loss_module.train()
        while steps < max_steps:
            loss = self._step(self._sample())
            steps += 1
            if loss < best:
                best, since_best = loss, 0
            else:
                since_best += 1
            if steps >= self.min_steps and since_best >= self.patience:
                break
        self.total_steps += steps
        stats = InverseDynamicsStats(
            steps=steps,
            loss=loss,
            best_loss=best,
            converged=since_best >= self.patience,
            buffer_size=len(self.buffer),
        )
        if heldout is not None:
            stats.heldout_nll, stats.heldout_mse, stats.heldout_r2 = self.evaluate(heldout)
        return stats

    @torch.no_grad()
    def evaluate(self, tensordict: TensorDictBase) -> tuple[float, float, float]:
        """Held-out NLL, MSE and R² of the posterior-mean action on a batch of transitions."""
        out = self.loss_module(tensordict)
        prediction = self.loss_module.inverse_model.predict(tensordict)
        target = tensordict.get(self.loss_module.tensor_keys.action)
        return out["idm_nll"].item(), out["idm_mse"].item(), r2_score(prediction, target)

    def state_dict(self) -> dict:
        """Model, optimiser, buffer contents and counters (for checkpoints)."""
        return {
            "model": self.loss_module.inverse_model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "buffer": self.buffer.state_dict(),
            "total_steps": self.total_steps,
        }

    def load_state_dict(self, state: dict) -> None:
        self.loss_module.inverse_model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.buffer.load_state_dict(state["buffer"])
        self.total_steps = state["total_steps"]
