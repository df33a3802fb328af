"""L1, PID, LQR and DOB side by side: a thin wrapper around ``formation sweep``.

The comparison itself is an experiment file run by the sweep tool (docs/sweeps.md):
``experiments/controllers.toml`` (the paper's scenario with 0, 5 and 10 ms of actuation
delay on the command channel) or ``experiments/controllers-nonlinear.toml`` (the nonlinear
model with twice the paper's theta(t) amplitudes). This script runs one of them (resumable,
in ``--out``) and prints the controllers' table: rms_steady of the formation error, the
largest tilt, the wheel torques' rms and the falls, as mean [95 % interval] over the seeds.

Run::

    .venv/bin/python benchmarks/compare_controllers.py --seeds 20 --workers 2
    .venv/bin/python benchmarks/compare_controllers.py --nonlinear --seeds 20
    .venv/bin/python benchmarks/compare_controllers.py --table runs/sweeps/controllers --ratios

(``--table DIR`` only prints the table of a sweep folder already made, e.g. by
``formation sweep experiments/controllers.toml --out DIR``; ``--figure PNG`` also draws
it: the four metrics per controller on one page, the formation error on a log axis, since
the controllers differ by orders of magnitude.) A benchmark, not a test.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from formation.sweep import ExperimentError, load_experiment, run_sweep
from formation.sweep.aggregate import aggregate, interval
from formation.sweep.store import Store, table_frame

ROOT = Path(__file__).resolve().parent.parent

EXPERIMENTS = {
    False: ROOT / "experiments" / "controllers.toml",
    True: ROOT / "experiments" / "controllers-nonlinear.toml",
}
COLUMNS = {  # metric -> (column title, format)
    "formation_error_m.rms_steady": ("rms_steady (m)", "{:.4f}"),
    "motion.tilt_max_rad_all": ("max tilt (rad)", "{:.4f}"),
    "motion.torque_rms_nm_mean": ("torque rms (N m)", "{:.3f}"),
    "fallen": ("falls", "{:.2f}"),
}
AXIS_LABELS = {"faults.command.delay_ms": "actuation delay (command channel), ms"}


def cell(row, fmt: str) -> str:
    """``mean [ci_low, ci_high]`` (the Student t interval of the sweep's aggregate)."""
    if row["n"] == 0:
        return "-"
    mean = fmt.format(row["mean"])
    if row["n"] < 2:
        return mean
    return f"{mean} [{fmt.format(row['ci_low'])}, {fmt.format(row['ci_high'])}]"


def aggregated(folder: str | Path):
    """``(aggregate, axes)`` of a sweep folder, from its row files (also while it runs)."""
    store = Store(folder)
    axes = store.meta().get("axes_names", [])
    frame = table_frame(store.rows(), axes)
    return aggregate(frame, axes, [m for m in COLUMNS if m in frame.columns]), axes


def table(folder: str | Path) -> str:
    """The controllers' table (markdown) of a sweep folder, one row per point."""
    agg, axes = aggregated(folder)
    head = [*axes, "n", *(COLUMNS[m][0] for m in COLUMNS if m in set(agg["metric"]))]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for _, group in agg.groupby("point", sort=False):
        first = group.iloc[0]
        by_metric = {r["metric"]: r for _, r in group.iterrows()}
        cells = [str(first[a]) for a in axes] + [str(int(first["n"]))]
        cells += [cell(by_metric[m], COLUMNS[m][1]) for m in COLUMNS if m in by_metric]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def ratios(folder: str | Path, metric: str = "formation_error_m.rms_steady") -> str:
    """``metric(controller) / metric(L1)`` paired by seed, per point: mean [95 % interval]."""
    store = Store(folder)
    axes = store.meta().get("axes_names", [])
    frame = table_frame(store.rows(), axes)
    frame = frame[frame["status"] == "ok"]
    other = [a for a in axes if a != "controller.motion"]
    lines = []
    for key, group in frame.groupby(other) if other else [((), frame)]:
        by = {c: g.set_index("replicate")[metric] for c, g in group.groupby("controller.motion")}
        where = ", ".join(f"{a} = {v:g}" for a, v in zip(other, key, strict=True))
        for c in [c for c in by if c != "l1"]:
            s = interval((by[c] / by["l1"]).dropna())
            band = f" [{s['ci_low']:.2f}, {s['ci_high']:.2f}]" if s["n"] >= 2 else ""
            head = f"{where}: " if where else ""
            lines.append(f"{head}{c} / l1 = {s['mean']:.2f}{band} (n = {s['n']})")
    return "\n".join(lines)


def figure(folder: str | Path, path: str | Path) -> None:
    """Mean and 95 % interval of every metric, per controller, against the other axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    agg, axes = aggregated(folder)
    other = [a for a in axes if a != "controller.motion"]
    x_axis = other[0] if other else "controller.motion"
    metrics = [m for m in COLUMNS if m in set(agg["metric"])]
    fig, panels = plt.subplots(1, len(metrics), figsize=(3.6 * len(metrics), 3.4))
    controllers = list(dict.fromkeys(agg["controller.motion"]))
    for ax, metric in zip(panels, metrics, strict=True):
        for i, c in enumerate(controllers):
            rows = agg[(agg["metric"] == metric) & (agg["controller.motion"] == c)]
            x = rows[x_axis] if other else [i] * len(rows)
            err = [rows["mean"] - rows["ci_low"], rows["ci_high"] - rows["mean"]]
            ax.errorbar(x, rows["mean"], yerr=err, marker="o", capsize=3, label=c.upper())
        if metric == "formation_error_m.rms_steady":
            ax.set_yscale("log")
        if not other:
            ax.set_xticks(range(len(controllers)), [c.upper() for c in controllers])
        ax.set_xlabel(AXIS_LABELS.get(x_axis, x_axis) if other else "controller")
        ax.set_title(COLUMNS[metric][0], fontsize=10)
        ax.grid(alpha=0.3, which="both")
    panels[0].legend(fontsize=8)
    name = Store(folder).meta().get("name", "")
    fig.suptitle(f"{name}: mean and 95 % interval over seeds", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nonlinear", action="store_true", help="controllers-nonlinear.toml")
    ap.add_argument("--seeds", type=int, help="seeds per point (default: the file's, 20)")
    ap.add_argument("--duration", type=float, metavar="S", help="shorter runs (quick looks)")
    ap.add_argument("--workers", type=int, help="embedded cluster size (default: one per core)")
    ap.add_argument("--out", help="sweep folder (default: runs/sweeps/<experiment name>)")
    ap.add_argument("--table", metavar="DIR", help="only print the table of sweep folder DIR")
    ap.add_argument("--figure", metavar="PNG", help="also draw the table into this file")
    ap.add_argument("--ratios", action="store_true", help="also print rms_steady / L1's, by seed")
    args = ap.parse_args(argv)
    try:
        if args.table:
            print(table(args.table))
            if args.ratios:
                print(ratios(args.table))
            if args.figure:
                figure(args.table, args.figure)
            return 0
        ex = load_experiment(EXPERIMENTS[args.nonlinear], seeds=args.seeds, duration=args.duration)
    except ExperimentError as exc:
        print(f"compare_controllers: {exc}", file=sys.stderr)
        return 2
    out = args.out or ROOT / "runs" / "sweeps" / ex.name
    result = run_sweep(ex, out, workers=args.workers)
    print(result.line(ex.name))
    print(table(out))
    if args.ratios:
        print(ratios(out))
    if args.figure:
        figure(out, args.figure)
    return 130 if result.interrupted else 0


if __name__ == "__main__":
    sys.exit(main())
