"""``viola-rl pipeline`` / ``examples/bc_<task>.py``: one task end to end. The fast tests check what each task
gets (its horizon, its preset settings, the script's fixed task); the slow ones run Stacking and Kitchen in
``--quick`` mode (Sorting's is ``tests/test_bc_sorting_quick.py``)."""

from __future__ import annotations

import json

import pytest

from viola_rl.agents.presets import get_preset
from viola_rl.commands.pipeline import evaluation_horizon, parse_args


@pytest.mark.parametrize(
    ("task", "variant", "steps"),
    [("sorting", "canonical", 1000), ("stacking", "canonical", 800), ("kitchen", "canonical", 1500),
     ("stacking", "placement", 1000), ("kitchen", "camera_jitter", 1700)],
)  # fmt: skip
def test_each_task_is_evaluated_at_the_papers_horizon(task: str, variant: str, steps: int) -> None:
    assert evaluation_horizon(parse_args(["--task", task, "--variant", variant])) == steps
    assert evaluation_horizon(parse_args(["--task", task, "--eval-horizon", "50"])) == 50
    assert evaluation_horizon(parse_args(["--task", task, "--quick"])) is None  # the quick preset's 20


def test_kitchen_trains_with_the_papers_gradient_clip() -> None:
    assert get_preset("cpu", task="kitchen").grad_clip == 0.1
    assert get_preset("cpu", task="stacking").grad_clip != 0.1


@pytest.mark.parametrize("task", ["sorting", "stacking", "kitchen"])
def test_an_example_script_runs_its_own_task(task: str, load_script, capsys) -> None:
    example = load_script(f"examples/bc_{task}.py")
    assert example.parse_args([], task=task).task == task
    other = "kitchen" if task != "kitchen" else "sorting"
    with pytest.raises(SystemExit):
        example.parse_args(["--task", other], task=task)
    assert f"this script runs {task}" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize("task", ["stacking", "kitchen"])
def test_pipeline_quick_end_to_end(task: str, tmp_path, load_script) -> None:
    """Collect 2 demos, propose, train 6 steps, evaluate 2 episodes of 20 steps, then a re-run reuses it."""
    example = load_script(f"examples/bc_{task}.py")
    argv = ["--quick", "--out", str(tmp_path), "--workers", "1", "--threads", "1"]
    assert example.main(argv) == 0
    out = tmp_path / "quick"
    results = json.loads((out / "results.json").read_text())
    assert results["task"] == task and results["n_episodes"] == 2 and results["eval_horizon"] == 20
    assert (out / "model.pt").stat().st_size > 0
    model = json.loads(json.dumps(results["train_config"]))
    assert (model["grad_clip"] == 0.1) == (task == "kitchen")
    mtime = (out / "model.pt").stat().st_mtime
    assert example.main(argv) == 0
    assert (out / "model.pt").stat().st_mtime == mtime
