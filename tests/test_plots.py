"""viola_rl.plots: charts drawn with matplotlib (an optional extra) through Figure + FigureCanvasAgg, written
atomically; without matplotlib every drawing function warns once, names the extra and returns None."""

from __future__ import annotations

import ast
import logging
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import pytest

from viola_rl import plots

REPO = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _assert_png(path: Path, *, min_bytes: int = 5_000) -> None:
    """A PNG of a plausible size and shape, and no temporary file of the atomic write left beside it."""
    assert path.read_bytes()[:8] == PNG_MAGIC
    assert path.stat().st_size > min_bytes
    img = cv2.imread(str(path))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 500 and img.shape[2] == 3
    assert not [p for p in path.parent.iterdir() if p.name.startswith(".")]


def _draw_all(tmp_path: Path) -> list[Path | None]:
    return [
        plots.bar_chart(
            ["a", "b"],
            {"A": [10.0, None], "B": [0.0, 55.0]},
            tmp_path / "bar.png",
            errors={"B": [None, 5.0]},
            ylim=(0, 100),
            ylabel="success (%)",
        ),  # fmt: skip
        plots.learning_curve(
            list(range(100)),
            [1.0 / (1 + s) for s in range(100)],
            tmp_path / "lc.png",
            points=plots.Series([50, 99], [0.05, 0.02], label="checkpoints"),
        ),  # fmt: skip
        plots.success_curve(
            {"awr": plots.Series([10, 20, 30], [0.2, 0.4, 0.5])},
            tmp_path / "sc.png",
            points={"awr": plots.Series([30], [0.5], [0.3], [0.7])},
        ),  # fmt: skip
    ]


def test_each_chart_writes_a_png(tmp_path):
    paths = _draw_all(tmp_path)
    assert paths == [tmp_path / "bar.png", tmp_path / "lc.png", tmp_path / "sc.png"]
    for p in paths:
        _assert_png(p)


def test_without_matplotlib_each_chart_warns_once_and_returns_none(tmp_path, monkeypatch, caplog):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # `import matplotlib` raises ImportError
    with caplog.at_level(logging.WARNING, logger="viola_rl.plots"):
        assert _draw_all(tmp_path) == [None, None, None]
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 3 and all('pip install "viola_rl[plots]"' in w for w in warnings)
    assert list(tmp_path.iterdir()) == []


def test_importing_never_loads_matplotlib_and_drawing_never_loads_pyplot(tmp_path):
    code = textwrap.dedent(f"""
        import sys
        import viola_rl, viola_rl.plots as plots
        assert "matplotlib" not in sys.modules
        assert plots.learning_curve([0, 1, 2], [3.0, 2.0, 1.0], {str(tmp_path / "lc.png")!r}) is not None
        assert "matplotlib.figure" in sys.modules and "matplotlib.pyplot" not in sys.modules
    """)
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO, timeout=300)
    _assert_png(tmp_path / "lc.png")


def test_only_plots_imports_matplotlib_and_only_inside_functions():
    """Read from the source: a module-level ``import matplotlib`` anywhere would load it with viola_rl."""
    for f in sorted((REPO / "viola_rl").rglob("*.py")):
        tree = ast.parse(f.read_text())
        for node in ast.walk(tree):
            names = (
                [a.name for a in node.names] if isinstance(node, ast.Import)
                else [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            )  # fmt: skip
            if any(n.split(".")[0] == "matplotlib" for n in names):
                assert f.name == "plots.py" and f.parent.name == "viola_rl", f"{f}:{node.lineno}"
                assert node.col_offset > 0, f"{f}:{node.lineno}: module-level matplotlib import"


@pytest.fixture
def figures(monkeypatch):
    """The figures the drawing functions would write, kept (not written, not cleared) to be inspected."""
    kept = []
    monkeypatch.setattr(plots, "_save", lambda fig, path: kept.append(fig) or Path(path))
    return kept


def test_bar_labels_tell_a_zero_bar_from_a_missing_one_and_error_bars_stay_in_range(tmp_path, figures):
    series = {"A": [0.0, None], "B": [95.0, 40.0], "C": [None, None]}
    plots.bar_chart(["g0", "g1"], series, tmp_path / "b.png", errors={"B": [10.0, None]}, ylim=(0, 100))
    ax = figures[0].axes[0]
    assert sorted(t.get_text() for t in ax.texts) == ["0", "40", "95"]  # the missing cells have no label
    label_95 = next(t for t in ax.texts if t.get_text() == "95")
    assert label_95.xy[1] == pytest.approx(
        100.0
    )  # above the error bar, clipped at 100 (95 + 10 would be 105)
    legend = [t.get_text() for t in figures[0].legends[0].get_texts()]
    assert legend == ["A", "B", "C"]  # a series without any value is still named
    with pytest.raises(ValueError, match="has 1 values for 2 groups"):
        plots.bar_chart(["g0", "g1"], {"A": [1.0]}, tmp_path / "c.png")


def test_success_curve_dodges_evaluation_points_at_the_same_step(tmp_path, figures):
    points = {"a": plots.Series([100], [0.5], [0.4], [0.6]), "b": plots.Series([100], [0.3], [0.2], [0.4])}
    plots.success_curve({"a": plots.Series([0, 100], [0.1, 0.2])}, tmp_path / "s.png", points=points)
    markers = [line for line in figures[0].axes[0].lines if line.get_marker() == "o"]
    xs = sorted(float(line.get_xdata()[0]) for line in markers)
    assert len(xs) == 2 and xs[0] < 100 < xs[1] and xs[1] - xs[0] == pytest.approx(1.0)


def test_running_mean_is_a_trailing_mean():
    assert plots.running_mean([1, 0, 1, 1], 2) == [1.0, 0.5, 0.5, 1.0]
    assert plots.running_mean([], 20) == []


def test_a_learning_curve_without_values_still_draws_its_points(tmp_path):
    out = plots.learning_curve([], [], tmp_path / "lc.png", points=plots.Series([1, 2], [0.5, 0.4]))
    _assert_png(out, min_bytes=2_000)


def test_the_examples_draw_their_curves_and_handle_a_missing_matplotlib(tmp_path, load_script, monkeypatch):
    from viola_rl.commands import pipeline  # the stages examples/bc_<task>.py run

    steps = [float(s) for s in range(200)]
    out = pipeline.learning_curve_png(steps, [2.0 - s / 200 for s in steps], [100.0, 199.0], [1.4, 1.1],
                                tmp_path / "learning_curve.png", "VIOLA Sorting (quick)")  # fmt: skip
    _assert_png(out)
    online = load_script("examples/online_finetune.py")
    curve = {"frames": [40.0 * i for i in range(1, 31)], "success": [float(i % 3 == 0) for i in range(30)]}
    results = {
        "bc_before": {"success_rate": 0.4, "n_episodes": 50},
        "methods": {
            "awr": {"frames": 1200, "after": {"success_rate": 0.6, "n_episodes": 50}, "train_curve": curve,
                    "evals": [{"frames": f, "success_rate": r, "n_episodes": 50}
                              for f, r in ((400, 0.45), (800, 0.5), (1200, 0.6))]},  # a curve of evaluations
            "filtered_bc": {"frames": 1200, "after": {"success_rate": 0.5, "n_episodes": 50},
                            "train_curve": {"frames": [], "success": []}},  # no online episode yet
        },
    }  # fmt: skip
    _assert_png(online.draw_curve(results, tmp_path / "success_vs_steps.png"))
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    assert online.draw_curve(results, tmp_path / "none.png") is None
    assert not (tmp_path / "none.png").exists()
