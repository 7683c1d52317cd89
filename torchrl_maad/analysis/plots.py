"""Learning-curve plots (headless: the Agg backend, no display needed)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def plot_learning_curve(history, path: str | Path, *, title: str = "", reference_returns=None) -> Path:
    """Eval return (mean action and sampled) against env interactions, with expert/random lines."""
    path = Path(path)
    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    ax.plot(history.frames, history.mean_action_return, marker="o", label="eval, mean action")
    ax.plot(history.frames, history.sampled_return, marker=".", alpha=0.7, label="eval, sampled actions")
    if reference_returns is not None:
        expert, random = reference_returns
        ax.axhline(expert, color="green", ls="--", lw=1, label=f"expert ({expert:.0f})")
        ax.axhline(random, color="grey", ls=":", lw=1, label=f"random ({random:.0f})")
    ax.set_xlabel("environment interactions")
    ax.set_ylabel("return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
