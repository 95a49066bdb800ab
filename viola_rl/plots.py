"""The project's charts, drawn with matplotlib: grouped bar charts, learning curves, success curves.

matplotlib is an optional extra (``pip install "viola_rl[plots]"``). It is imported inside the drawing
functions, so ``import viola_rl`` (and of any module that draws) never loads it; without it a drawing function
logs one warning naming the extra and returns None instead of a path, and the caller's other outputs (tables,
JSON) are written as usual.

Figures are :class:`matplotlib.figure.Figure` objects rendered by ``FigureCanvasAgg``, never through
``pyplot``: a user's global backend (``matplotlib.use``) and pyplot's figure registry are left alone. Each file
is written atomically (:func:`viola_rl.atomic.atomic_path`), its format taken from ``path``'s suffix (PNG for
``.png``), and the figure is cleared once written.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from viola_rl.atomic import atomic_path

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["Series", "bar_chart", "learning_curve", "success_curve", "running_mean", "INSTALL_HINT"]

log = logging.getLogger(__name__)

INSTALL_HINT = 'pip install "viola_rl[plots]"'
DPI = 120


@dataclass(frozen=True)
class Series:
    """``y`` against ``x``, with an optional interval ``[lo, hi]`` around each ``y`` (a confidence interval,
    +- std): drawn as error bars on points and as a shaded band on lines. ``label`` is the legend entry."""

    x: Sequence[float]
    y: Sequence[float]
    lo: Sequence[float] | None = None
    hi: Sequence[float] | None = None
    label: str = ""


def _figure(what: str, path: str | os.PathLike, **kwargs: Any) -> Figure | None:
    """A :class:`matplotlib.figure.Figure` (``Figure(**kwargs)``) on an Agg canvas, with one axes; None, after
    one warning that names the extra, when matplotlib is not installed."""
    try:
        import matplotlib  # noqa: F401  (first, so that a hidden matplotlib hides its submodules too)
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        log.warning("matplotlib is not installed: %s (%s) not drawn; %s draws it", what, path, INSTALL_HINT)
        return None
    fig = Figure(layout="constrained", **kwargs)
    FigureCanvasAgg(fig)
    fig.add_subplot()
    return fig


def _save(fig: Figure, path: str | os.PathLike) -> Path:
    """``fig`` written to ``path`` atomically (format from the suffix), then cleared; returns ``path``."""
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=DPI)
    finally:
        fig.clear()
    return path


def _label(ax: Any, xlabel: str, ylabel: str, title: str) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)


def _errorbar(ax: Any, s: Series, **style: Any) -> None:
    """``s`` as markers, with error bars from its interval when it has one."""
    yerr = None
    if s.lo is not None and s.hi is not None:
        yerr = [
            [max(0.0, y - lo) for y, lo in zip(s.y, s.lo)],
            [max(0.0, hi - y) for y, hi in zip(s.y, s.hi)],
        ]
    ax.errorbar(
        s.x, s.y, yerr=yerr, linestyle="none", markersize=6, capsize=4, label=s.label or None, **style
    )


def bar_chart(
    groups: Sequence[str],
    series: Mapping[str, Sequence[float | None]],
    path: str | os.PathLike,
    *,
    errors: Mapping[str, Sequence[float | None]] | None = None,
    ylim: tuple[float, float] | None = None,
    xlabel: str = "",
    ylabel: str = "",
    title: str = "",
    value_format: str = "{:.0f}",
) -> Path | None:
    """Grouped bar chart: one group per entry of ``groups`` (tick label), one bar per series in each group.

    ``series`` maps a legend name to one value per group; a None (or NaN) value draws no bar and no label, so
    a cell not evaluated is told apart from a bar of 0, which is labelled. ``errors`` (per series, per group,
    None for none) draws symmetric error bars of that half-width (e.g. std over seeds), clipped to ``ylim``
    when given. Every bar is labelled with ``value_format.format(value)`` above its error bar. Returns ``path``,
    or None when matplotlib is not installed."""
    for name, values in series.items():
        if len(values) != len(groups):
            raise ValueError(f"series {name!r} has {len(values)} values for {len(groups)} groups")
    n = max(len(series), 1)
    fig = _figure("bar chart", path, figsize=(max(6.4, 1.6 + len(groups) * (0.32 * n + 0.5)), 4.4))
    if fig is None:
        return None
    from matplotlib.patches import Patch

    ax = fig.axes[0]
    bar_w = 0.8 / n
    for j, (name, values) in enumerate(series.items()):
        errs = (errors or {}).get(name) or [None] * len(values)
        xs, ys, lo, hi = [], [], [], []
        for g, (v, e) in enumerate(zip(values, errs)):
            if v is None or (isinstance(v, float) and math.isnan(v)):
                continue  # a cell without a value has no bar (and no label), unlike a bar of 0
            xs.append(g - 0.4 + bar_w * (j + 0.5))
            ys.append(float(v))
            e = 0.0 if e is None else float(e)
            # an interval clipped to the axis range (a rate has no spread below 0 or above 1)
            lo.append(min(e, v - ylim[0]) if ylim else e)
            hi.append(min(e, ylim[1] - v) if ylim else e)
        if not xs:
            continue
        bars = ax.bar(xs, ys, bar_w * 0.92, color=f"C{j % 10}")
        if any(lo) or any(hi):
            ax.errorbar(xs, ys, yerr=[lo, hi], fmt="none", ecolor="black", elinewidth=1, capsize=3)
        for bar, y, top in zip(bars, ys, hi):
            ax.annotate(value_format.format(y), (bar.get_x() + bar.get_width() / 2, y + top), xytext=(0, 2),
                        textcoords="offset points", ha="center", va="bottom", fontsize=7)  # fmt: skip
    ax.set_xticks(range(len(groups)), groups, fontsize=8)
    if ylim:
        pad = 0.08 * (ylim[1] - ylim[0])  # room for the value labels above a full bar
        ax.set_ylim(ylim[0], ylim[1] + pad)
    ax.set_xlim(-0.6, len(groups) - 0.4)
    _label(ax, xlabel, ylabel, title)
    ax.grid(axis="y", alpha=0.3)
    ax.set_axisbelow(True)
    # one legend entry per series, also for a series without any value
    handles = [Patch(color=f"C{j % 10}", label=name) for j, name in enumerate(series)]
    fig.legend(handles=handles, loc="outside lower center", ncol=min(n, 4), frameon=False, fontsize=8)
    return _save(fig, path)


def running_mean(values: Sequence[float], window: int) -> list[float]:
    """Trailing mean over the last (up to) ``window`` values, one per value."""
    out, total = [], 0.0
    for i, v in enumerate(values):
        total += float(v)
        if i >= window:
            total -= float(values[i - window])
        out.append(total / min(i + 1, window))
    return out


def learning_curve(
    steps: Sequence[float],
    values: Sequence[float],
    path: str | os.PathLike,
    *,
    points: Series | None = None,
    smooth: int | None = None,
    title: str = "",
    xlabel: str = "training step",
    ylabel: str = "loss",
    label: str = "train loss",
    log_y: bool = False,
) -> Path | None:
    """A training curve: ``values`` against ``steps``, plus ``points`` (e.g. the losses measured at each
    checkpoint, with their interval when the series has one) as markers.

    ``smooth``: the window of a trailing mean drawn over the faint raw curve (default ``len(values) // 5``,
    from 1 to 25; 1 draws the raw curve alone). With a smoothed curve the y axis spans the smoothed values and
    the points, so single-batch spikes are cut at the edge rather than flattening the curve. Returns ``path``,
    or None when matplotlib is not installed."""
    fig = _figure("learning curve", path, figsize=(6.4, 4.0))
    if fig is None:
        return None
    ax = fig.axes[0]
    window = smooth if smooth is not None else max(1, min(25, len(values) // 5))
    shown: list[float] = []
    if len(values) and window > 1:
        ax.plot(steps, values, color="C0", alpha=0.25, linewidth=0.8, label=f"{label} (per batch)")
        # drawn from the first full window on, so no point is the mean of a few batches
        full = window - 1 if len(values) >= window else 0
        shown = running_mean(values, window)[full:]
        ax.plot(list(steps)[full:], shown, color="C0", linewidth=1.8, label=f"{label} (mean of {window})")
    elif len(values):
        ax.plot(steps, values, color="C0", linewidth=1.5, label=label)
    if points is not None and len(points.x):
        _errorbar(ax, points, color="C3", marker="o")
        shown += [float(v) for v in points.y]
    finite = [v for v in shown if math.isfinite(v)]
    if finite and window > 1:  # the axis follows the smoothed curve and the points, not single-batch spikes
        lo, hi = min(finite), max(finite)
        pad = 0.08 * (hi - lo) if hi > lo else 0.5 * abs(hi) or 1.0
        ax.set_ylim(lo - pad, hi + pad)
    if log_y:
        ax.set_yscale("log")
    _label(ax, xlabel, ylabel, title)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    return _save(fig, path)


def success_curve(
    lines: Mapping[str, Series],
    path: str | os.PathLike,
    *,
    points: Mapping[str, Series] | None = None,
    title: str = "",
    xlabel: str = "env steps",
    ylabel: str = "success rate",
    ylim: tuple[float, float] | None = (-0.02, 1.02),
) -> Path | None:
    """Success against steps: every entry of ``lines`` as a line (with a shaded band where it has an
    interval), every entry of ``points`` as markers with error bars where it has an interval (e.g. the
    Wilson interval of an evaluation's success rate). A name in both mappings gets one colour for its line and
    its points; points of several series at the same x are drawn side by side (1 % of the x span apart).
    Legend entries (below the axes) are the series' labels, else their names. Returns ``path``, or None when
    matplotlib is not installed."""
    fig = _figure("success curve", path, figsize=(6.4, 4.8))
    if fig is None:
        return None
    ax = fig.axes[0]
    points = points or {}
    names = list(dict.fromkeys([*lines, *points]))
    colour = {n: f"C{i % 10}" for i, n in enumerate(names)}
    for name, s in lines.items():
        ax.plot(s.x, s.y, color=colour[name], linewidth=1.6, label=s.label or name)
        if s.lo is not None and s.hi is not None:
            ax.fill_between(s.x, s.lo, s.hi, color=colour[name], alpha=0.15, linewidth=0)
    # points of several series at one x (evaluations after equal budgets) are dodged apart by 1 % of the x span
    xs = [float(x) for s in [*lines.values(), *points.values()] for x in s.x]
    step = 0.01 * (max(xs) - min(xs)) if len(xs) > 1 else 0.0
    sharing: dict[float, list[str]] = {}
    for name, s in points.items():
        for x in s.x:
            sharing.setdefault(float(x), []).append(name)
    for name, s in points.items():
        x = [
            float(x) + step * (sharing[float(x)].index(name) - (len(sharing[float(x)]) - 1) / 2) for x in s.x
        ]
        _errorbar(ax, Series(x, s.y, s.lo, s.hi, s.label or name), color=colour[name], marker="o")
    if ylim:
        ax.set_ylim(*ylim)
    _label(ax, xlabel, ylabel, title)
    ax.grid(alpha=0.3)
    if names:
        fig.legend(loc="outside lower center", ncol=2, frameon=False, fontsize=8)
    return _save(fig, path)
