"""Offline baselines: behaviour cloning (BC) and BC from observations (BCO)."""
from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.objectives import BCLoss
from tqdm import tqdm


@dataclass
class BCResult:
    epochs: int
    best_validation_loss: float
    train_loss: float


def split_episodes(data: TensorDictBase, validation_fraction: float, generator=None):
    """Split transitions by whole episodes (``"episode"`` entry), so validation is not leaked."""
    episodes = data.get("episode").unique()
    n_val = max(1, int(round(validation_fraction * len(episodes)))) if len(episodes) > 1 else 0
    order = episodes[torch.randperm(len(episodes), generator=generator)]
    val_mask = torch.isin(data.get("episode"), order[:n_val])
    return data[~val_mask], data[val_mask]


def behavior_cloning(
    actor: nn.Module,
    data: TensorDictBase,
    *,
    epochs: int = 200,
    batch_size: int = 64,
    lr: float = 1e-4,
    patience: int = 10,
    validation_fraction: float = 0.1,
    loss_function: str | None = None,
    generator: torch.Generator | None = None,
    progress: bool = True,
) -> BCResult:
    """Fit ``actor`` to ``(observation, action)`` pairs with TorchRL's :class:`~torchrl.objectives.BCLoss`.

    Up to ``epochs`` passes, early-stopped when the validation loss (held-out episodes) has not
    improved for ``patience`` epochs; the best weights are restored. ``loss_function=None`` is the
    negative log-likelihood of a stochastic actor (the paper's eq. 2); ``"l2"`` is the MSE of the mean.
    """
    train, val = split_episodes(data, validation_fraction, generator)
    loss_module = BCLoss(actor, loss_function=loss_function)
    optim = torch.optim.Adam(actor.parameters(), lr=lr)
    best, best_state, since, epoch, train_loss = float("inf"), None, 0, 0, float("nan")
    bar = tqdm(range(epochs), desc="bc", disable=not progress)
    for epoch in bar:
        total, count = 0.0, 0
        for index in torch.randperm(train.batch_size.numel(), generator=generator).split(batch_size):
            loss = loss_module(train[index])["loss_bc"]
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()
            total, count = total + loss.item() * len(index), count + len(index)
        train_loss = total / count
        with torch.no_grad():
            val_loss = loss_module(val)["loss_bc"].item() if val.batch_size.numel() else train_loss
        bar.set_postfix(train=f"{train_loss:.3f}", val=f"{val_loss:.3f}", refresh=False)
        if val_loss < best:
            best, best_state, since = val_loss, copy.deepcopy(actor.state_dict()), 0
        else:
            since += 1
            if since >= patience:
                break
    if best_state is not None:
        actor.load_state_dict(best_state)
    return BCResult(epochs=epoch + 1, best_validation_loss=best, train_loss=train_loss)


@torch.no_grad()
def relabel_with_inverse_model(inverse_model, expert: TensorDictBase, action_key: str = "action") -> TensorDictBase:
    """BCO's step: label expert ``(s, s')`` with the IDM's posterior-mean action."""
    out = expert.clone(recurse=False)
    out.set(action_key, inverse_model.predict(expert))
    return out
