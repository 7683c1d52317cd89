"""Compare the learning of run groups (e.g. two settings over several seeds) as a Markdown table.

    python benchmarks/learning_check.py LABEL=GLOB [LABEL=GLOB ...]

Each GLOB matches run directories (``eval.csv`` and ``final.json`` written by ``recipes/train.py``).
Prints, per group, the mean and the per-seed values of the mean-action evaluation returns at every
evaluated frame count, and of the final evaluation.
"""
from __future__ import annotations

import argparse
import csv
import glob
import json
from pathlib import Path

import numpy as np


def _runs(pattern: str) -> list[Path]:
    runs = sorted(Path(p) for p in glob.glob(pattern) if (Path(p) / "eval.csv").exists())
    if not runs:
        raise SystemExit(f"no run directory with an eval.csv matches {pattern!r}")
    return runs


def _curve(run: Path) -> dict[int, float]:
    with open(run / "eval.csv") as f:
        return {int(row["frames"]): float(row["return_mean_action"]) for row in csv.DictReader(f)}


def _final(run: Path) -> float | None:
    path = run / "final.json"
    return json.loads(path.read_text())["final/return_mean_action"] if path.exists() else None


def _cell(values: list[float]) -> str:
    if not values:
        return "-"
    return f"**{np.mean(values):.0f}** ({', '.join(f'{v:.0f}' for v in values)})"


def table(groups: dict[str, list[Path]]) -> str:
    curves = {label: [_curve(r) for r in runs] for label, runs in groups.items()}
    frames = sorted({f for runs in curves.values() for c in runs for f in c})
    lines = [
        "| frames | " + " | ".join(f"{label} (mean (per seed))" for label in groups) + " |",
        "|---|" + "---|" * len(groups),
    ]
    for f in frames:
        lines.append(f"| {f:,} | " + " | ".join(_cell([c[f] for c in curves[g] if f in c]) for g in groups) + " |")
    finals = {g: [v for v in map(_final, runs) if v is not None] for g, runs in groups.items()}
    lines.append("| final | " + " | ".join(_cell(finals[g]) for g in groups) + " |")
    return "\n".join(lines)


def main(argv=None) -> str:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("groups", nargs="+", metavar="LABEL=GLOB")
    args = p.parse_args(argv)
    groups = {}
    for item in args.groups:
        label, sep, pattern = item.partition("=")
        if not sep:
            raise SystemExit(f"expected LABEL=GLOB, got {item!r}")
        groups[label] = _runs(pattern)
    text = table(groups)
    print(text)
    return text


if __name__ == "__main__":
    main()
