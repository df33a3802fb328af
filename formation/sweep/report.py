"""A sweep's report, from its table alone: aggregate.csv, figures/ and report.md.

``formation sweep --report DIR`` calls :func:`build_report` on a folder whose
``results.parquet`` carries the experiment in its metadata; nothing else is read.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from formation.sweep.aggregate import METHOD, aggregate, metric_columns, paired_differences
from formation.sweep.figures import all_figures
from formation.sweep.store import read_table, write_atomic

MAX_TABLE_ROWS = 60  # longer per-point tables are in aggregate.csv


def build_report(folder: str | Path) -> Path:
    """Write aggregate.csv (and differences.csv), figures/*.png and report.md; returns report.md."""
    import fnmatch

    folder = Path(folder)
    frame, meta = read_table(folder)
    axes = [a for a in meta.get("axes_names", []) if a in frame]
    metrics = metric_columns(frame, axes)
    agg = aggregate(frame, axes, metrics)
    write_atomic(folder / "aggregate.csv", agg.to_csv(index=False))
    plots = [m for m in metrics if any(fnmatch.fnmatchcase(m, p) for p in meta.get("plots", []))]
    # keep the experiment's order of plots
    plots.sort(
        key=lambda m: next(i for i, p in enumerate(meta["plots"]) if fnmatch.fnmatchcase(m, p))
    )
    diffs = None
    if meta.get("baseline"):
        diffs = paired_differences(frame, axes, meta["baseline"], plots)
        write_atomic(folder / "differences.csv", diffs.to_csv(index=False))
    figures_dir = folder / "figures"
    for old in figures_dir.glob("*.png"):
        old.unlink()
    figures = all_figures(frame, axes, plots, figures_dir)
    text = report_text(frame, meta, agg, diffs, axes, plots, figures, folder)
    write_atomic(folder / "report.md", text)
    return folder / "report.md"


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        if math.isnan(v):
            return "–"
        return f"{v:.4g}"
    return str(v)


def _cell(stats) -> str:
    """``mean [low, high]`` of one aggregate row."""
    if stats is None or stats["n"] == 0:
        return "–"
    if stats["n"] == 1 or math.isnan(stats["ci_low"]):
        return _fmt(stats["mean"])
    return f"{_fmt(stats['mean'])} [{_fmt(stats['ci_low'])}, {_fmt(stats['ci_high'])}]"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def report_text(frame, meta, agg, diffs, axes, plots, figures, folder: Path) -> str:
    ok = int((frame["status"] == "ok").sum())
    failed = int((frame["status"] != "ok").sum())
    n_points = int(frame["point"].nunique()) if len(frame) else 0
    planned = meta.get("planned_runs")
    lines = [f"# Sweep: {meta.get('name', folder.name)}", ""]
    if meta.get("description"):
        lines += [meta["description"].strip(), ""]
    fixed = ", ".join(f"`{k} = {json.dumps(v)}`" for k, v in meta.get("set", {}).items()) or "none"
    axes_desc = (
        "; ".join(f"`{a['name']}`: {_levels_text(a)}" for a in meta.get("axes", [])) or "none"
    )
    seed_rule = (
        "the same seeds at every point (common random numbers; also the fault seed)"
        if meta.get("common_seeds", True)
        else "a seed per point and replicate (also the fault seed)"
    )
    done = (
        f"{len(frame)} of {planned} planned"
        if planned and planned != len(frame)
        else f"{len(frame)}"
    )
    facts = [
        ["experiment", f"`{meta.get('experiment_file', '')}`"],
        ["base scenario", f"`{meta.get('scenario', '')}`"],
        ["mode", str(meta.get("mode", ""))],
        [
            "runs",
            f"{done}: {n_points} points x {meta.get('seeds', '?')} seeds; {ok} ok, {failed} failed",
        ],
        ["sample", str(meta.get("sample", "grid"))],
        ["fixed overrides", fixed],
        ["axes", axes_desc],
        ["seeds", seed_rule],
        ["interval", METHOD],
        ["time per run", _time_text(frame)],
        ["code", _code_text(frame, meta)],
    ]
    lines += _table(["", ""], facts) + [""]

    lines += ["## Results per point", ""]
    lines += [
        f"Mean [95 % interval] over each point's finished seeds ({METHOD}); every metric of every point is in `aggregate.csv`, every run in `results.csv` / `results.parquet`.",
        "",
    ]
    by_point = {
        (p, m): r for (p, m), r in zip(zip(agg["point"], agg["metric"]), agg.to_dict("records"))
    }
    points = sorted(frame["point"].unique().tolist()) if len(frame) else []
    header = [*axes, "controller", "ok", "failed", *plots]
    rows = []
    for p in points[:MAX_TABLE_ROWS]:
        g = frame[frame["point"] == p]
        first = g.iloc[0]
        rows.append(
            [_fmt(first[a]) for a in axes]
            + [
                str(first["controller"]),
                str(int((g["status"] == "ok").sum())),
                str(int((g["status"] != "ok").sum())),
            ]
            + [_cell(by_point.get((p, m))) for m in plots]
        )
    lines += _table(header, rows)
    if len(points) > MAX_TABLE_ROWS:
        lines += ["", f"({len(points) - MAX_TABLE_ROWS} more points in `aggregate.csv`.)"]
    lines.append("")

    if diffs is not None:
        base = ", ".join(f"{k} = {v}" for k, v in meta["baseline"].items())
        lines += [f"## Against the baseline ({base})", ""]
        lines += [
            "Point minus its baseline point (same other axes), paired by seed; mean [95 % t interval]. An interval that excludes 0 is a difference the seeds resolve.",
            "",
        ]
        if diffs.empty:
            lines += ["No paired runs.", ""]
        else:
            drows = []
            for _, g in diffs.groupby("point", sort=True):
                first = g.iloc[0]
                cells = {r["metric"]: _cell(r) for r in g.to_dict("records")}
                drows.append([_fmt(first[a]) for a in axes] + [cells.get(m, "–") for m in plots])
            lines += _table([*axes, *plots], drows[:MAX_TABLE_ROWS]) + [""]
            lines += ["All in `differences.csv`.", ""]

    lines += ["## Figures", ""]
    if not figures:
        lines += ["No figure: no finished run has a plotted metric.", ""]
    for f in figures:
        rel = f.path.relative_to(folder).as_posix()
        lines += [
            f"### `{f.metric}` against `{f.axis}`",
            "",
            f"![{f.metric} against {f.axis}]({rel})",
            "",
        ]

    bad = frame[frame["status"] != "ok"]
    if len(bad):
        lines += ["## Failed runs", ""]
        frows = [
            [
                f"`{r['run_id']}`",
                ", ".join(f"{a} = {_fmt(r[a])}" for a in axes),
                str(r["seed"]),
                str(r["error"])[:300],
            ]
            for r in bad.head(50).to_dict("records")
        ]
        lines += _table(["run", "point", "seed", "error"], frows) + [""]
        lines += ["Each failed run's traceback is in `rows/<run>.json`.", ""]

    lines += ["## Reproduce", "", "```"]
    lines += [
        f"formation sweep {' '.join([meta.get('experiment_file', 'FILE'), *meta.get('flags', [])])}"
        f" --out {folder}   # resumes: runs only what is missing",
        f"formation sweep --report {folder}   # this report again, from results.parquet",
        "```",
        "",
    ]
    lines += [
        "One run by hand, with the `overrides` and `seed` columns of its row:",
        "",
        "```python",
    ]
    lines += [
        "from formation.api import run",
        "from formation.scenario import load",
        f"summary = run(load({meta.get('scenario', 'paper')!r}, overrides), seed, mode={meta.get('mode', 'inprocess')!r})",
        "```",
        "",
    ]
    return "\n".join(lines)


def _levels_text(a: dict) -> str:
    if a.get("values") is not None:
        levels = ", ".join(str(v) for v in a["values"])
    else:
        levels = (
            f"{a['low']} .. {a['high']}"
            + (f" ({a['num']} points)" if a.get("num") else "")
            + (" log" if a.get("log") else "")
        )
    keys = [k for k in a.get("keys", []) if k != a["name"]]
    return levels + (f" (sets {', '.join(f'`{k}`' for k in keys)})" if keys else "")


def _code_text(frame, meta) -> str:
    """The sources' sha256 the runs were made with; a warning if they differ."""
    codes = frame["code"].dropna().value_counts() if "code" in frame else None
    if codes is None or len(codes) <= 1:
        return f"`{str(meta.get('code', ''))[:12]}` (sha256 of the project's Python sources)"
    mixed = ", ".join(f"`{c}` ({n} runs)" for c, n in codes.items())
    return f"**mixed**: {mixed}: the runs were made by different code; rerun into a new --out"


def _time_text(frame) -> str:
    ok = frame[frame["status"] == "ok"]
    if ok.empty:
        return "–"
    run = ok["run_time_s"].astype(float)
    loop = ok["wall_time_s"].astype(float)
    return (
        f"median {run.median():.2f} s per run on a worker (scenario, run, summary), "
        f"of which {loop.median():.2f} s the simulation loop; total {run.sum():.0f} s of worker time"
    )
