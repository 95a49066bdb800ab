"""The committed online fine-tuning table names the command that reproduces each run."""

from __future__ import annotations

import shlex
import sys

import pytest

SCRIPT = "benchmarks/online_finetune_report.py"
EXAMPLE = "examples/online_finetune.py"


def test_command_keeps_every_non_default_protocol_argument(monkeypatch, load_script):
    report = load_script(SCRIPT)
    example = load_script(EXAMPLE)
    args = {
        "methods": "awr,filtered_bc", "frames": 24000, "eval_episodes": 100, "horizon": 600, "workers": 2,
        "awr_beta": 0.5, "deterministic": True, "seed": 3, "split": "val", "eval_points": 4,
    }  # fmt: skip
    cmd = report._command("outputs/x", {"args": args, "methods": {}})
    argv = shlex.split(cmd)[2:]
    assert argv[:2] == ["--out", "outputs/x"]
    # the example's own parser reads the command back into the run's settings
    monkeypatch.setattr(sys, "argv", ["online_finetune.py", *argv])
    parsed = example.parse_args()
    for k, v in args.items():
        assert getattr(parsed, k) == v, k


def test_command_of_a_default_run_is_the_bare_example(load_script):
    report = load_script(SCRIPT)
    example = load_script(EXAMPLE)
    defaults = vars(example.parse_args([]))  # what the example records for a bare run
    assert defaults["split"] == "test" and defaults["horizon"] == 1000 and defaults["eval_points"] == 1
    assert report._command("outputs/y", {"args": defaults, "methods": {}}) == (
        "python examples/online_finetune.py --out outputs/y"
    )


def test_a_run_made_before_the_test_split_is_reproduced_on_its_own_scenes(load_script):
    """Runs recorded before the example evaluated on the test scenes at the paper's horizon (no ``split``
    key, horizon 600) get the flags that give back run 0 at 600 steps."""
    report = load_script(SCRIPT)
    args = {"methods": "awr,filtered_bc", "frames": 8000, "eval_episodes": 50, "horizon": 600, "workers": 2}
    assert report._command("outputs/y", {"args": args, "methods": {}}) == (
        "python examples/online_finetune.py --out outputs/y --horizon 600 --split val"
    )


def test_the_example_evaluates_at_equal_steps_and_refuses_bad_budgets(load_script):
    example = load_script(EXAMPLE)
    args = example.parse_args(["--frames", "50000", "--eval-points", "4"])
    assert example.eval_frames(args) == [12500, 25000, 37500, 50000]
    for bad in (["--eval-points", "0"], ["--frames", "3", "--eval-points", "4"], ["--eval-episodes", "-1"]):
        with pytest.raises(SystemExit):
            example.parse_args(bad)


def test_runs_recorded_with_the_old_greedy_flag_rebuild_as_deterministic(load_script):
    report = load_script(SCRIPT)
    args = {
        "methods": "awr",
        "frames": 8000,
        "eval_episodes": 50,
        "horizon": 600,
        "workers": 2,
        "greedy": True,
    }
    assert report._command("outputs/z", {"args": args, "methods": {}}).endswith("--deterministic")


def test_the_report_names_the_scenes_of_the_run_and_its_paired_tests(load_script):
    """A test-split run is described as runs 1 and 2, an older run without a split as run 0 (val); every
    evaluation's McNemar pairing with the BC policy is tabled once, and the methods' pairings with each other
    at equal steps."""
    report = load_script(SCRIPT)
    assert report._scenes({"split": "test"}) == "split `test`: runs 1 and 2"
    assert report._scenes({}) == "split `val`: run 0"
    ev = {"frames": 8000, "success_rate": 0.76, "n_episodes": 50,
          "vs_before": {"gain_points": 8.0, "only_after": 10, "only_before": 6, "p": 0.454498}}  # fmt: skip
    run = {
        "methods": {"awr": {"evals": [ev]}, "filtered_bc": {}},
        "at_equal_steps": {"frames": 8000, "scenes": [[1, 0], [2, 0]], "baseline": "before",
                           "pairs": [{"a": "before", "b": "awr", "only_a": 6, "only_b": 10, "mcnemar_p": 0.454498},
                                     {"a": "awr", "b": "filtered_bc", "only_a": 5, "only_b": 8, "mcnemar_p": 0.581}]},
    }  # fmt: skip
    lines = report._paired_lines({"outputs/x": run})
    assert "| awr | 8000 | 76 % (50) | +8 | 10 | 6 | 0.454 | `outputs/x` |" in lines
    assert "| awr vs filtered_bc | 8000 | 2 | 5 | 8 | 0.581 | `outputs/x` |" in lines
    assert not any(line.startswith("| before vs awr") for line in lines)  # already the first table's row
    assert report._paired_lines({"outputs/y": {"methods": {"awr": {}}}}) == []  # an old run: no table


def test_scene_consistency_separates_scenes_failed_at_every_point_from_chance(load_script, tmp_path):
    """Which scenes a flat curve is made of: per method, the scenes solved at every evaluation point, at some
    and at none (counted on the scenes every point played), each split by the BC policy's own outcome."""
    import json

    report = load_script(SCRIPT)

    def write(
        name: str, outcomes: dict[int, bool]
    ) -> None:  # an evaluation's results file, one line per episode
        rows = [{"type": "episode", "variant": "canonical", "run": 1, "episode": ep, "success": ok}
                for ep, ok in outcomes.items()]  # fmt: skip
        (tmp_path / name).write_text("".join(json.dumps(r) + "\n" for r in rows))

    write("before_bc_test_sampled_h1000.jsonl", {0: True, 1: True, 2: False, 3: False})
    write("after_awr_1000frames_test_sampled_h1000.jsonl", {0: True, 1: False, 2: False, 3: True})
    write("after_awr_2000frames_test_sampled_h1000.jsonl", {0: True, 1: False, 2: False, 3: False})
    write(
        "after_awr_3000frames_test_sampled_h1000.jsonl", {0: True, 1: False, 2: True}
    )  # ep 3 not played yet
    c = report.scene_consistency(tmp_path)["awr"]
    assert c["frames"] == [1000, 2000, 3000] and c["scenes"] == 3  # the scenes every point played
    assert (c["all"], c["some"], c["none"]) == (1, 1, 1)
    assert (c["all_bc_solved"], c["some_bc_solved"], c["none_bc_solved"]) == (1, 0, 1)
    assert c["never_solved"] == ["run 1 ep 1"]
    lines = report._scene_lines({str(tmp_path): {}})
    assert any(
        line.startswith("| awr | 1000, 2000, 3000 | 3 | 1 (1) | 1 (0) | 1 (1) | run 1 ep 1 |")
        for line in lines
    )
