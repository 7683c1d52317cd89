"""Entropic optimal transport: batched Sinkhorn solver, cost matrices and OT rewards."""
from __future__ import annotations

from torchrl_maad.ot.sinkhorn import METRICS, cost_matrix, ot_rewards, sinkhorn

__all__ = ["METRICS", "cost_matrix", "ot_rewards", "sinkhorn"]
