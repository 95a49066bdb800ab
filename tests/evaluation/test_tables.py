"""Table 1 from results files: methods as columns, task x variant rows, mean +- std over runs; bar chart."""

from __future__ import annotations

import logging
import sys

import cv2
import pytest

from viola_rl import plots
from viola_rl.evaluation.results import ResultsFile
from viola_rl.evaluation.splits import SplitError
from viola_rl.evaluation.tables import bar_chart, collect, markdown_table, tables_main


def _write(path, method, task, outcomes):
    rf = ResultsFile(path)
    rf.start({"task": task, "method": method, "model_sha256": method})
    for (variant, run), successes in outcomes.items():
        for e, s in enumerate(successes):
            rf.add(
                {
                    "variant": variant,
                    "run": run,
                    "episode": e,
                    "success": s,
                    "length": 3,
                    "model_sha256": method,
                }
            )


def test_table_and_chart(tmp_path):
    _write(tmp_path / "viola_run1.jsonl", "VIOLA", "sorting", {("canonical", 1): [1, 1, 1, 0]})
    _write(tmp_path / "viola_run2.jsonl", "VIOLA", "sorting", {("canonical", 2): [1, 1, 0, 0]})  # merged
    _write(
        tmp_path / "bc.jsonl", "BC", "sorting", {("canonical", 1): [0, 0, 0, 1], ("placement", 1): [0] * 4}
    )
    cells, methods = collect([tmp_path], split="test")
    assert methods == ["BC", "VIOLA"]  # paper order
    assert cells[("sorting", "canonical")]["VIOLA"]["runs"] == {"1": 0.75, "2": 0.5}
    table = markdown_table(cells, methods)
    lines = table.splitlines()
    assert lines[0] == "| Task | Variant | BC | VIOLA |"
    assert lines[2] == "| Sorting | Canonical | 25.0 | **62.5 ± 12.5** |"  # one run: no spread to show
    assert lines[3] == "| Sorting | Placement | 0.0 | - |"
    assert "(a one-run cell shows its mean alone); 1/2 runs of 4 episodes per cell" in table
    md, png = tmp_path / "t.md", tmp_path / "t.png"
    assert tables_main([str(tmp_path), "--md", str(md), "--png", str(png)]) == 0
    assert md.read_text() == table
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5_000
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 500 and img.shape[2] == 3


def test_folder_scan_skips_a_killed_writers_temporary_file(tmp_path):
    _write(tmp_path / "viola.jsonl", "VIOLA", "sorting", {("canonical", 0): [1, 0]})
    # restore_results' rewrite of another run's file, killed before its os.replace
    _write(tmp_path / ".viola_run1.tmp123.jsonl", "VIOLA", "sorting", {("canonical", 1): [1, 1]})
    cells, methods = collect([tmp_path])
    assert methods == ["VIOLA"]
    assert cells[("sorting", "canonical")]["VIOLA"]["runs"] == {"0": 0.5}


def test_chart_tells_a_zero_cell_from_a_missing_one(tmp_path, monkeypatch):
    """A 0 % cell is a bar of 0 (labelled, see tests/test_plots.py), a cell not evaluated is no bar; std error
    bars only where a cell has several runs."""
    _write(tmp_path / "viola.jsonl", "VIOLA", "sorting", {("canonical", 1): [1, 0], ("canonical", 2): [1, 1],
                                                          ("placement", 1): [1, 0]})  # fmt: skip
    _write(tmp_path / "bc.jsonl", "BC", "sorting", {("canonical", 1): [1, 0], ("placement", 1): [0, 0]})
    cells, methods = collect([tmp_path])
    del cells[("sorting", "placement")]["VIOLA"]  # not evaluated
    drawn = {}
    monkeypatch.setattr(plots, "bar_chart", lambda groups, series, path, **kw: drawn.update(kw, groups=groups,
                                                                                          series=series))  # fmt: skip
    bar_chart(cells, methods, tmp_path / "t.png")
    assert drawn["groups"] == ["Sorting\nCanonical", "Sorting\nPlacement"]
    assert drawn["series"] == {"BC": [50.0, 0.0], "VIOLA": [75.0, None]}
    assert drawn["errors"] == {"BC": [None, None], "VIOLA": [25.0, None]}
    assert drawn["ylim"] == (0, 100) and "std over runs" in drawn["xlabel"]


def test_without_matplotlib_the_table_is_written_and_the_chart_skipped(tmp_path, monkeypatch, caplog):
    _write(tmp_path / "viola.jsonl", "VIOLA", "sorting", {("canonical", 1): [1, 0]})
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    md, png = tmp_path / "t.md", tmp_path / "t.png"
    with caplog.at_level(logging.WARNING):
        assert tables_main([str(tmp_path), "--md", str(md), "--png", str(png)]) == 0
    assert md.exists() and not png.exists()
    assert [r.getMessage() for r in caplog.records if 'pip install "viola_rl[plots]"' in r.getMessage()]


def test_a_test_table_refuses_val_episodes_and_names_the_fix(tmp_path, capsys):
    """Run 0 (val) is where choices are made; a reported table must not count it."""
    _write(tmp_path / "viola.jsonl", "VIOLA", "sorting", {("canonical", 1): [1, 0], ("canonical", 0): [1, 1]})
    with pytest.raises(SplitError, match=r"takes 'test' episodes .* got a 'val' one \(canonical, run 0"):
        collect([tmp_path], split="test")
    with pytest.raises(SystemExit, match="--split test"):
        tables_main([str(tmp_path), "--md", str(tmp_path / "t.md"), "--png", ""])
    assert not (tmp_path / "t.md").exists()
    # a val-only table (one that informs a choice) is made on request
    _write(tmp_path / "val" / "bc.jsonl", "BC", "sorting", {("canonical", 0): [1, 0]})
    assert (
        tables_main([str(tmp_path / "val"), "--split", "val", "--md", str(tmp_path / "v.md"), "--png", ""])
        == 0
    )
