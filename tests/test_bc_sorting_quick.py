"""The example script end to end in --quick mode (collect, propose, train, evaluate, outputs, re-run reuse)."""

from __future__ import annotations

import json

import pytest


@pytest.mark.slow
def test_bc_sorting_quick(tmp_path, load_script):
    example = load_script("examples/bc_sorting.py")
    argv = ["--quick", "--out", str(tmp_path), "--workers", "1", "--threads", "1"]
    assert example.main(argv) == 0
    out = tmp_path / "quick"
    results = json.loads((out / "results.json").read_text())
    assert results["quick"] and "not meaningful" in results["note"]
    assert results["n_episodes"] == 2 and 0.0 <= results["success_rate"] <= 1.0
    assert set(results["times_s"]) == {"collect_s", "propose_s", "train_s", "eval_s"}
    for name in ("learning_curve.png", "rollout.mp4", "model.pt"):
        assert (out / name).stat().st_size > 0, name
    # a re-run reuses the demos, the model and the evaluation
    mtime = (out / "model.pt").stat().st_mtime
    assert example.main(argv) == 0
    assert (out / "model.pt").stat().st_mtime == mtime
    again = json.loads((out / "results.json").read_text())
    assert again["success_rate"] == results["success_rate"]
    assert again["times_s"]["train_s"] < results["times_s"]["train_s"]
