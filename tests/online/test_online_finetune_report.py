"""The committed online fine-tuning table names the command that reproduces each run."""

from __future__ import annotations

import shlex
import sys

SCRIPT = "benchmarks/online_finetune_report.py"
EXAMPLE = "examples/online_finetune.py"


def test_command_keeps_every_non_default_protocol_argument(monkeypatch, load_script):
    report = load_script(SCRIPT)
    example = load_script(EXAMPLE)
    args = {
        "methods": "awr,filtered_bc", "frames": 24000, "eval_episodes": 100, "horizon": 600, "workers": 2,
        "awr_beta": 0.5, "deterministic": True, "seed": 3,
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
    args = {"methods": "awr,filtered_bc", "frames": 8000, "eval_episodes": 50, "horizon": 600, "workers": 2}
    assert report._command("outputs/y", {"args": args, "methods": {}}) == (
        "python examples/online_finetune.py --out outputs/y"
    )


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
