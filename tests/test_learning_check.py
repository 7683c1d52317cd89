"""benchmarks/learning_check.py: the table that backs the settings decisions in benchmarks/*.md."""
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import learning_check  # noqa: E402


def _run(path: Path, returns: dict[int, float], final: float | None) -> Path:
    path.mkdir(parents=True)
    rows = "\n".join(f"{f},{r},{r - 1},0.5" for f, r in returns.items())
    (path / "eval.csv").write_text("frames,return_mean_action,return_sampled,normalized_return\n" + rows + "\n")
    if final is not None:
        (path / "final.json").write_text(json.dumps({"final/return_mean_action": final}))
    return path


def test_table_gives_means_and_per_seed_values(tmp_path):
    a = [_run(tmp_path / "a_s0", {0: 10, 100: 30}, 40), _run(tmp_path / "a_s1", {0: 20, 100: 50}, 60)]
    b = [_run(tmp_path / "b_s0", {0: 10, 100: 70, 200: 90}, None)]
    lines = learning_check.table({"A": a, "B": b}).splitlines()
    assert lines[0] == "| frames | A (mean (per seed)) | B (mean (per seed)) |"
    assert lines[2] == "| 0 | **15** (10, 20) | **10** (10) |"
    assert lines[3] == "| 100 | **40** (30, 50) | **70** (70) |"
    assert lines[4] == "| 200 | - | **90** (90) |"  # a frame count only one group reached
    assert lines[5] == "| final | **50** (40, 60) | - |"


def test_a_pattern_matching_no_run_is_an_error(tmp_path):
    with pytest.raises(SystemExit, match="no run directory"):
        learning_check.main([f"A={tmp_path}/nothing*"])
    with pytest.raises(SystemExit, match="LABEL=GLOB"):
        learning_check.main(["no-label"])
