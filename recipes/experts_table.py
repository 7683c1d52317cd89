"""The table of shipped experts (demos/README.md), from the demo files' own metadata.

    python recipes/experts_table.py            # prints the markdown table
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from builders import REPO_ROOT  # noqa: E402
from torchrl_maad.data import load_demos  # noqa: E402

# (tuned-PPO level at 1M steps, the paper's experts), from the experts issue.
REFERENCES = {
    "Hopper-v5": (2400, 3749), "HalfCheetah-v5": (5000, 11802), "Walker2d-v5": (3000, 7597),
    "Ant-v5": (2000, 6269), "Humanoid-v5": (None, 7588), "cheetah-run": (500, 663),
    "walker-walk": (850, 932), "walker-run": (400, 606), "quadruped-run": (500, 748),
    "quadruped-walk": (700, 888), "dog-run": (None, 382), "InvertedPendulum-v5": (None, None),
}


def _fmt(value, digits=0):
    return "-" if value is None else f"{value:,.{digits}f}"


def table(folder: Path = REPO_ROOT / "demos") -> str:
    rows = [
        "| env | obs / act dims | trainer | expert training budget (frames) | wall-clock (min) | expert return (16 demos) "
        "| random return | target (PPO @1M) | paper's expert | file size |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for path in sorted(folder.glob("*.npz")):
        m = load_demos(path).metadata
        target, paper = REFERENCES.get(m.env_id, (None, None))
        wall = m.extra.get("expert_training_wall_clock_s")
        trainer = m.extra.get("expert_method", "ppo")
        if m.extra.get("init_policy"):
            trainer += f", started from {Path(m.extra['init_policy']).name}"
        rows.append(
            f"| {m.env_id} | {m.observation_shape[0]} / {m.action_shape[0]} | {trainer} | "
            f"{_fmt(m.extra.get('expert_training_frames'))} | {_fmt(wall / 60 if wall else None)} | "
            f"{m.expert_return_mean:,.1f} ± {m.expert_return_std:,.1f} | "
            f"{m.random_return_mean:,.1f} ± {m.random_return_std:,.1f} ({m.random_episodes} ep.) | "
            f"{_fmt(target)} | {_fmt(paper)} | {path.stat().st_size / 1e6:.2f} MB |"
        )
    return "\n".join(rows)


if __name__ == "__main__":
    print(table())
