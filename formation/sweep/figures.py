"""A sweep's figures (PNG, matplotlib's Agg canvas, no display): metric against axis.

For each plotted metric and each swept axis: the mean over the runs at each level with its
95 % Student's t band (:func:`formation.sweep.aggregate.interval`), one line per
controller. Other axes become panels (rows: the first other axis, columns: the second);
axes beyond those, or with too many levels for panels, are pooled and the title says so.
A numeric axis with many distinct values (a random sample) is cut into quantile bins.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from formation.sweep.aggregate import interval
from formation.sweep.metrics import floor_of

COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink")
MAX_LEVELS = 12  # a numeric axis with more distinct values is binned
BINS = 8
MAX_ROWS, MAX_COLS = 6, 6
UNITS = {"_m": "m", "_s": "s"}


def slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", text).strip("-")


def _numeric_axis(values) -> bool:
    return all(isinstance(v, (int, float, np.number)) and not isinstance(v, bool) for v in values)


def _label(metric: str) -> str:
    for suffix, unit in UNITS.items():
        if metric.endswith(suffix) or f"{suffix}." in metric:
            return f"{metric} [{unit}]"
    return metric


def _levels(frame, axis: str) -> list:
    values = [v for v in frame[axis].dropna().unique().tolist()]
    return sorted(values) if _numeric_axis(values) else values


def _x_of(frame, axis: str):
    """(x values per run, x levels, categorical?) with binning of dense numeric axes."""
    levels = _levels(frame, axis)
    if not _numeric_axis(levels):
        index = {v: i for i, v in enumerate(levels)}
        return frame[axis].map(index).to_numpy(float), levels, True
    x = frame[axis].to_numpy(float)
    if len(levels) <= MAX_LEVELS:
        return x, levels, False
    edges = np.unique(np.quantile(x, np.linspace(0, 1, BINS + 1)))
    which = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, len(edges) - 2)
    centres = np.array(
        [x[which == b].mean() if np.any(which == b) else np.nan for b in range(len(edges) - 1)]
    )
    return centres[which], [float(c) for c in centres if np.isfinite(c)], False


def metric_figure(
    frame, metric: str, x_axis: str, others: list[str], lines: str, path: Path
) -> Path | None:
    """One PNG: ``metric`` against ``x_axis``, a line per ``lines`` level, panels by others."""
    ok = frame[frame["status"] == "ok"]
    if ok.empty or metric not in ok or not np.isfinite(ok[metric].to_numpy(float)).any():
        return None
    facets = [a for a in others if a != x_axis and a != lines]
    rows_axis = facets[0] if facets and len(_levels(ok, facets[0])) <= MAX_ROWS else None
    rest = [a for a in facets if a != rows_axis]
    cols_axis = rest[0] if rest and len(_levels(ok, rest[0])) <= MAX_COLS else None
    pooled = [a for a in facets if a not in (rows_axis, cols_axis)]
    row_levels = _levels(ok, rows_axis) if rows_axis else [None]
    col_levels = _levels(ok, cols_axis) if cols_axis else [None]
    x_all, x_levels, categorical = _x_of(ok, x_axis)
    ok = ok.assign(__x=x_all)
    line_levels = _levels(ok, lines)

    nr, nc = len(row_levels), len(col_levels)
    fig = Figure(
        figsize=(min(max(6.4, 4.0 * nc), 20), min(3.2 * nr, 20) + 0.8), layout="constrained"
    )
    axs = fig.subplots(nr, nc, squeeze=False, sharex=True, sharey=True)
    for r, rv in enumerate(row_levels):
        for c, cv in enumerate(col_levels):
            ax = axs[r][c]
            cell = ok
            if rows_axis:
                cell = cell[cell[rows_axis] == rv]
            if cols_axis:
                cell = cell[cell[cols_axis] == cv]
            for k, lv in enumerate(line_levels):
                # against the controller itself: one point per line, nothing to dodge
                dodge_lines = 1 if x_axis == lines else len(line_levels)
                runs = cell[cell[lines] == lv]
                _draw_line(ax, runs, metric, k, dodge_lines, str(lv), categorical)
            title = ", ".join(f"{a} = {v}" for a, v in ((rows_axis, rv), (cols_axis, cv)) if a)
            ax.set_title(title, fontsize=9)
            ax.grid(True, alpha=0.3)
            if categorical:
                ax.set_xticks(range(len(x_levels)), [str(v) for v in x_levels])
            if r == nr - 1:
                ax.set_xlabel(x_axis)
            if c == 0:
                ax.set_ylabel(_label(metric))
    # every line drawn in any panel, once (the first panel may lack some, or have none)
    named: dict[str, object] = {}
    for ax in axs.flat:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            named.setdefault(label, handle)
    if named:
        axs[0][0].legend(list(named.values()), list(named), title=lines, fontsize=8)
    note = f"; pooled over {', '.join(pooled)}" if pooled else ""
    # One run behind every drawn point (one seed, nothing pooled or binned): no interval.
    one_seed = (not pooled and "point" in ok and ok.groupby("point").size().max() < 2
                and ok["__x"].nunique() == ok[x_axis].nunique())  # fmt: skip
    what = "one seed: no interval" if one_seed else "mean and 95 % t interval over seeds"
    what += "" if one_seed or floor_of(metric) == -np.inf else ", cut at 0"
    fig.suptitle(f"{metric} against {x_axis}\n({what}{note})", fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


def _draw_line(ax, runs, metric: str, k: int, n_lines: int, label: str, categorical: bool) -> None:
    """Mean and 95 % band of ``metric`` at each x of ``runs``; dodged points if categorical."""
    if runs.empty:
        return
    points: list[tuple[float, float, float, float]] = []  # x, mean, band low, band high
    for x, group in runs.groupby("__x", sort=True):
        s = interval(group[metric], floor_of(metric))
        if s["n"] == 0:
            continue
        points.append((float(x), s["mean"], s["ci_low"], s["ci_high"]))
    if not points:
        return
    colour = COLOURS[k % len(COLOURS)]
    xs, means, lows, highs = np.array(points, dtype=float).T
    if categorical:
        dodge = (k - (n_lines - 1) / 2) * min(0.4 / n_lines, 0.12) if n_lines > 1 else 0.0
        err = np.vstack([means - lows, highs - means])
        err = np.where(np.isfinite(err), err, 0.0)
        ax.errorbar(xs + dodge, means, yerr=err, fmt="o", capsize=3, color=colour, label=label)
        return
    ax.plot(xs, means, "o-", color=colour, label=label, markersize=4)
    band = np.isfinite(lows) & np.isfinite(highs)
    if band.any():
        ax.fill_between(xs[band], lows[band], highs[band], color=colour, alpha=0.2, linewidth=0)


@dataclass(frozen=True)
class FigureFile:
    """A written figure: where, and which metric against which axis."""

    path: Path
    metric: str
    axis: str


def all_figures(frame, axes: list[str], plots: list[str], outdir: Path) -> list[FigureFile]:
    """Every (plotted metric, axis) figure; the controller gives the lines.

    With no axis but the controller (L1 against PID, LQR, ...), each metric is drawn
    against the controller itself.
    """
    lines = "controller"
    x_axes = [a for a in axes if not _same_as_controller(frame, a)]
    if not x_axes:
        x_axes = [lines]
    # An axis of one level is no x axis (one point, the lines pushed to its edges); it is
    # still a panel of the others.
    varied = [a for a in x_axes if a == lines or len(_levels(frame, a)) > 1] or x_axes[:1]
    out = []
    for metric in plots:
        for x_axis in varied:
            others = [a for a in x_axes if a != x_axis]
            path = outdir / f"{slug(metric)}--{slug(x_axis)}.png"
            made = metric_figure(frame, metric, x_axis, others, lines, path)
            if made is not None:
                out.append(FigureFile(made, metric, x_axis))
    return out


def _same_as_controller(frame, axis: str) -> bool:
    """An axis that only picks the motion controller (its levels are the lines)."""
    pairs = frame[[axis, "controller"]].dropna().drop_duplicates()
    if pairs.empty:
        return False
    return bool((pairs[axis].astype(str) == pairs["controller"].astype(str)).all())
