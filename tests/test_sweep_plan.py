"""formation.sweep without a cluster: experiment files, the plan and its seeds, metrics,
intervals, the row store, figures; and the shipped experiments parse."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from formation.sweep.aggregate import aggregate, interval, paired_differences
from formation.sweep.experiment import ExperimentError, load_experiment
from formation.sweep.figures import all_figures
from formation.sweep.metrics import flatten, floor_of, switch_metrics
from formation.sweep.plan import grid_levels, plan, points, validate
from formation.sweep.store import Store, write_atomic

ROOT = Path(__file__).resolve().parent.parent


def experiment(tmp_path: Path, text: str, name: str = "e"):
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return load_experiment(path)


def test_grid_is_the_product_of_the_axes_and_ranges_are_cut(tmp_path):
    ex = experiment(
        tmp_path,
        """
[experiment]
seeds = 2
[axes]
controller.motion = ["l1", "pid", "lqr"]
faults.delay_ms = { low = 0, high = 100, num = 3 }
faults.loss = { low = 0.01, high = 1.0, num = 3, log = true }
""",
    )
    assert len(points(ex)) == 27 and len(plan(ex)) == 54
    assert grid_levels(ex.axes[1]) == [0, 50, 100]  # integer ends: integer levels
    assert np.allclose(grid_levels(ex.axes[2]), [0.01, 0.1, 1.0])
    specs = plan(ex)
    assert [s.replicate for s in specs[:27]] == [0] * 27  # replicate-major
    assert len({s.run_id for s in specs}) == 54


def test_seeds_are_common_by_default_and_stable_across_processes(tmp_path):
    ex = experiment(tmp_path, "[experiment]\nseeds = 3\n[axes]\nfaults.loss = [0.0, 0.2]\n")
    specs = plan(ex)
    by_rep = {}
    for s in specs:
        by_rep.setdefault(s.replicate, set()).add(s.seed)
        assert s.overrides["faults.seed"] == s.seed  # the fault draws follow the run seed
    assert all(len(v) == 1 for v in by_rep.values()) and len({*map(min, by_rep.values())}) == 3
    # per point with common_seeds = false
    per_point = experiment(
        tmp_path,
        "[experiment]\nseeds = 2\ncommon_seeds = false\n[axes]\nfaults.loss = [0.0, 0.2]\n",
        "pp",
    )
    assert len({s.seed for s in plan(per_point)}) == 4
    # Python's hash() is salted per process; the plan's ids and seeds are not.
    code = f"from formation.sweep.experiment import load_experiment as l; from formation.sweep.plan import plan; print([(s.run_id, s.seed) for s in plan(l({str(ex.path)!r}))])"
    outs = {
        subprocess.run(
            [sys.executable, "-c", code],
            capture_output=True,
            text=True,
            cwd=ROOT,
            env={**os.environ, "PYTHONHASHSEED": h, "PYTHONPATH": str(ROOT)},
        ).stdout
        for h in ("1", "2")
    }
    assert outs == {str([(s.run_id, s.seed) for s in specs]) + "\n"}


def test_a_larger_random_sample_extends_a_smaller_one(tmp_path):
    text = """
[experiment]
sample = "random"
points = {n}
[axes]
controller.motion = ["l1", "pid"]
faults.loss = {{ low = 0.0, high = 0.5 }}
faults.delay_ms = {{ low = 0, high = 100 }}
"""
    small = points(experiment(tmp_path, text.format(n=5)))
    large = points(experiment(tmp_path, text.format(n=9)))
    assert large[:5] == small and len(large) == 9
    assert all(
        0.0 <= p["faults.loss"] <= 0.5 and isinstance(p["faults.delay_ms"], int) for p in large
    )


def test_a_label_axis_picks_which_key_another_axis_sets(tmp_path):
    ex = experiment(
        tmp_path,
        """
[axes.kind]
values = ["loss", "duplicate"]
[axes.p]
values = [0.1, 0.2]
keys = ["faults.{kind}"]
""",
    )
    specs = validate(ex, plan(ex))
    assert [a.keys for a in ex.axes] == [(), ("faults.{kind}",)]
    overrides = [{k: v for k, v in s.overrides.items() if k != "faults.seed"} for s in specs]
    assert {"faults.duplicate": 0.2} in overrides and {"faults.loss": 0.1} in overrides
    assert all(s.params.keys() == {"kind", "p"} for s in specs)


def test_the_shipped_experiments_parse_and_plan():
    claims = load_experiment(ROOT / "experiments" / "paper-claims.toml")
    assert claims.seeds == 20 and [a.name for a in claims.axes] == ["controller.motion"]
    assert claims.axes[0].values == ("l1", "pid", "lqr", "dob")
    assert claims.baseline == {"controller.motion": "l1"} and len(plan(claims)) == 80
    ld = load_experiment(ROOT / "experiments" / "loss-delay.toml")
    keys = {k for s in plan(ld) for k in s.overrides}
    for channel in ("sensor", "command", "share"):
        assert {f"faults.{channel}.loss", f"faults.{channel}.delay_ms"} <= keys


def test_metrics_flatten_the_summary_and_time_the_switches():
    summary = {
        "formation_error_m": {"final": 0.1, "rms": 0.2, "max": 1.0, "rms_steady": 0.05},
        "collisions": 1,
        "fallen": 0,
        "min_clearance_m": None,
        "wall_time_s": 3.0,
        "bus": {
            "total": {"sent": 10, "median_s": None},
            "links": {"0->1": {"sent": 5}},
            "fault_seed": 3,
        },
        "formation_switches": [
            {"t": 30.0, "from": "triangle", "to": "line"},
            {"t": 58.5, "from": "line", "to": "triangle"},
        ],
        "design": {"poles": [1.0]},
    }
    m = flatten(summary)
    assert m["formation_error_m.rms_steady"] == 0.05 and m["collisions"] == 1.0
    assert math.isnan(m["min_clearance_m"]) and m["bus.total.sent"] == 10.0
    assert (m["switches.count"], m["switches.first_s"], m["switches.back_s"]) == (2.0, 30.0, 58.5)
    assert not any(
        k.startswith(("bus.links", "design", "wall")) or k == "bus.fault_seed" for k in m
    )
    none = switch_metrics([])
    assert none["switches.count"] == 0 and math.isnan(none["switches.back_s"])


def test_interval_is_students_t():
    x = [1.0, 2.0, 4.0, 8.0, float("nan")]
    s = interval(x)
    low, high = stats.t.interval(0.95, 3, loc=np.mean(x[:4]), scale=stats.sem(x[:4]))
    assert s["n"] == 4 and math.isclose(s["ci_low"], low) and math.isclose(s["ci_high"], high)
    assert math.isclose(s["std"], np.std(x[:4], ddof=1))
    one = interval([3.0])
    assert one["mean"] == 3.0 and math.isnan(one["ci_low"])


def test_the_interval_of_a_metric_that_cannot_be_negative_stops_at_zero():
    """One fall among small errors: Student's t reaches below 0, an rms cannot."""
    errors = [0.02, 0.02, 0.03, 0.02, 3.1]
    low = stats.t.interval(0.95, 4, loc=np.mean(errors), scale=stats.sem(errors))[0]
    assert low < 0
    assert interval(errors, floor_of("formation_error_m.rms_steady"))["ci_low"] == 0.0
    assert interval(errors, floor_of("formation_error_m.rms_steady"))["ci_high"] > 1.0
    assert math.isclose(interval(errors, floor_of("min_clearance_m"))["ci_low"], low)
    # aggregate cuts per metric; a paired difference (which may be negative) is not cut
    frame = pd.DataFrame({"point": 0, "status": "ok", "replicate": range(5),
                          "formation_error_m.rms_steady": errors,
                          "min_clearance_m": [-x for x in errors]})  # fmt: skip
    agg = aggregate(frame, [], ["formation_error_m.rms_steady", "min_clearance_m"])
    assert agg["ci_low"].tolist()[0] == 0.0 and agg["ci_low"].tolist()[1] < -1.0


def _frame():
    rng = np.random.default_rng(0)
    rows = []
    for point, (ctrl, loss) in enumerate([("l1", 0.0), ("pid", 0.0), ("l1", 0.3), ("pid", 0.3)]):
        for rep in range(5):
            noise = rng.normal(0, 0.01)
            base = 0.1 + loss + (0.2 if ctrl == "pid" else 0.0)
            rows.append(
                {
                    "run_id": f"r{point}{rep}",
                    "point": point,
                    "replicate": rep,
                    "seed": rep,
                    "controller": ctrl,
                    "status": "ok",
                    "error": "",
                    "controller.motion": ctrl,
                    "faults.loss": loss,
                    "err": base + noise + 0.05 * rep,
                }
            )
    rows[-1].update(status="failed", err=float("nan"))
    return pd.DataFrame(rows)


def test_aggregate_per_point_and_paired_differences():
    frame = _frame()
    axes = ["controller.motion", "faults.loss"]
    agg = aggregate(frame, axes, ["err"])
    assert list(agg["n"]) == [5, 5, 5, 4] and list(agg["failed"]) == [0, 0, 0, 1]
    d = paired_differences(frame, axes, {"controller.motion": "l1"}, ["err"])
    assert list(d["controller.motion"]) == ["pid", "pid"] and list(d["faults.loss"]) == [0.0, 0.3]
    # the replicate trend cancels in the pairs: a tight interval around +0.2
    assert all(lo < 0.2 < hi and hi - lo < 0.1 for lo, hi in zip(d["ci_low"], d["ci_high"]))
    unpaired = agg[(agg["controller.motion"] == "pid") & (agg["faults.loss"] == 0.0)].iloc[0]
    assert unpaired["ci_high"] - unpaired["ci_low"] > d["ci_high"].iloc[0] - d["ci_low"].iloc[0]


def test_an_axis_of_one_level_gets_no_figure_of_its_own(tmp_path):
    frame = _frame().assign(channel="command")  # a label axis with one value
    paths = all_figures(frame, ["controller.motion", "channel", "faults.loss"], ["err"], tmp_path)
    assert [f.axis for f in paths] == ["faults.loss"]


def test_a_figure_of_one_seed_says_it_has_no_interval(tmp_path, monkeypatch):
    import matplotlib.figure

    titles = []
    real = matplotlib.figure.Figure.suptitle
    monkeypatch.setattr(matplotlib.figure.Figure, "suptitle",
                        lambda fig, t, **kw: titles.append(t) or real(fig, t, **kw))  # fmt: skip
    frame = _frame()
    all_figures(frame, ["controller.motion", "faults.loss"], ["err"], tmp_path)
    all_figures(frame[frame["replicate"] == 0], ["controller.motion", "faults.loss"], ["err"],
                tmp_path / "one")  # fmt: skip
    assert "95 % t interval" in titles[0] and "one seed: no interval" in titles[1]
    assert "cut at 0" not in titles[0]  # "err" is no metric known to be non-negative
    frame["formation_error_m.rms_steady"] = frame["err"].abs()
    all_figures(frame, ["controller.motion", "faults.loss"], ["formation_error_m.rms_steady"],
                tmp_path / "rms")  # fmt: skip
    assert titles[2].endswith("(mean and 95 % t interval over seeds, cut at 0)")


def test_the_legend_names_every_controller_drawn_in_any_panel(tmp_path, monkeypatch):
    """The first panel may lack a controller's points, or have none: the legend is not
    taken from it alone (it was: an empty legend box and matplotlib's warning)."""
    import warnings

    import matplotlib.axes

    legends = []
    real = matplotlib.axes.Axes.legend
    monkeypatch.setattr(matplotlib.axes.Axes, "legend",
                        lambda ax, *a, **kw: legends.append(a[1]) or real(ax, *a, **kw))  # fmt: skip
    frame = pd.concat([_frame().assign(**{"faults.delay_ms": d}) for d in (0.0, 10.0)])
    frame["point"] = frame["point"] + 4 * (frame["faults.delay_ms"] > 0)
    first = frame["faults.delay_ms"] == 0.0
    frame.loc[first, "err"] = np.nan  # nothing in the first panel (delay 0)
    frame.loc[~first & (frame["controller"] == "l1") & (frame["faults.loss"] == 0.3), "err"] = 1.0
    axes = ["controller.motion", "faults.loss", "faults.delay_ms"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # "No artists with labels found" would raise
        all_figures(frame, axes, ["err"], tmp_path)
    assert legends and all(sorted(labels) == ["l1", "pid"] for labels in legends)


def test_figures_have_a_line_per_controller(tmp_path):
    import matplotlib.image

    paths = all_figures(_frame(), ["controller.motion", "faults.loss"], ["err"], tmp_path)
    assert [(f.path.name, f.metric, f.axis) for f in paths] == [
        ("err--faults-loss.png", "err", "faults.loss")
    ]
    image = matplotlib.image.imread(paths[0].path)
    assert image.shape[0] > 300 and image.std() > 0.05  # drawn, not blank


def test_rows_are_written_atomically_and_skipped_when_done(tmp_path):
    ex = experiment(tmp_path, "[axes]\nfaults.loss = [0.0, 0.1]\n")
    store = Store(tmp_path / "out")
    assert store.open(ex, {"axes_names": ["faults.loss"]}) == 1
    (store.rows_dir / ".rdead.json.123.tmp").write_text("{half")  # a write cut by a kill
    store.write_row(
        {"run_id": "rabc", "point": 0, "replicate": 0, "status": "ok", "x": float("nan")}
    )
    assert store.done_ids() == {"rabc"}
    assert store.open(ex, {"axes_names": ["faults.loss"]}) == 2  # same experiment: resumed
    assert not list(store.rows_dir.glob(".*.tmp"))
    assert math.isnan(store.rows()[0]["x"])
    path = tmp_path / "f.txt"
    write_atomic(path, "one")
    write_atomic(path, "two")
    assert path.read_text() == "two" and [p.name for p in tmp_path.glob(".f.txt*")] == []
    assert json.loads((store.folder / "experiment.json").read_text())["sessions"] == 2


def test_a_folder_of_another_experiment_is_refused(tmp_path):
    a = experiment(tmp_path, "[axes]\nfaults.loss = [0.0, 0.1]\n")
    Store(tmp_path / "out").open(a, {})
    b = experiment(tmp_path, "[axes]\nfaults.loss = [0.0, 0.2]\n")
    with pytest.raises(
        ExperimentError, match=r"out: holds the results of another experiment \(differs in: axes\)"
    ):
        Store(tmp_path / "out").open(b, {})


def test_a_run_folder_is_refused_as_a_sweep_folder(tmp_path):
    """``formation sweep --out`` into a ``formation run`` folder mixed the sweep's rows and
    report in with the run's files (as formation run refuses a sweep's folder); refused
    before anything is written into it."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "summary.json").write_text("{}")
    ex = experiment(tmp_path, "[axes]\nfaults.loss = [0.0, 0.1]\n")
    with pytest.raises(ExperimentError, match=r"run: holds a run \(summary.json\), not a sweep's "
                       "results; use another --out"):  # fmt: skip
        Store(run).open(ex, {})
    assert [p.name for p in run.iterdir()] == ["summary.json"]


def test_a_random_sample_is_binned_along_a_dense_axis(tmp_path):
    rng = np.random.default_rng(2)
    loss = rng.uniform(0, 0.5, 40)
    frame = pd.DataFrame({"run_id": [f"r{i}" for i in range(40)], "point": range(40),
                          "replicate": 0, "seed": 0, "controller": "l1", "status": "ok",
                          "error": "", "faults.loss": loss, "err": loss * 2})  # fmt: skip
    [figure] = all_figures(frame, ["faults.loss"], ["err"], tmp_path)
    assert figure.path.name == "err--faults-loss.png" and figure.path.stat().st_size > 10_000


def processes_experiment(tmp_path: Path, mode: str = "processes"):
    return experiment(tmp_path, f'[experiment]\nmode = "{mode}"\nseeds = 2\n'
                                "[axes]\nfaults.loss = [0.0, 0.2]\n")  # fmt: skip


@pytest.mark.parametrize("name", ["LISTEN", "CREDENTIALS", "ROLE"])
def test_a_sweep_of_processes_refuses_what_its_runs_cannot_share(tmp_path, monkeypatch, capsys,
                                                                 name):  # fmt: skip
    """Every run of a processes sweep (several at once, formation.api.run -> the launcher)
    took the shell's FORMATION_ZENOH_LISTEN (one hub port for parallel runs) and _CREDENTIALS
    (one run id for all). Refused before anything starts, in one line; on a worker with its
    own environment, each run is a failed row naming the variable (its runner never called)."""
    from formation.sweep.campaign import run_sweep
    from formation.sweep.cli import main as sweep_main
    from formation.sweep.engine import RunTask, execute

    monkeypatch.setenv("FORMATION_ZENOH_" + name, "tcp/127.0.0.1:7447")
    ex = processes_experiment(tmp_path)
    out = tmp_path / "out"
    with pytest.raises(ExperimentError, match=f'^mode = "processes": FORMATION_ZENOH_{name}: '):
        run_sweep(ex, out, workers=1, report=False)
    assert not out.exists()
    assert sweep_main([str(ex.path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"formation sweep: mode = \"processes\": "
                                               f"FORMATION_ZENOH_{name}: "), err  # fmt: skip
    spec = plan(ex)[0]
    task = RunTask(spec, str(ex.scenario), ex.scenario_text, "processes", ex.metrics,
                   runner=f"{__name__}:never_run")  # fmt: skip
    row = execute(task)
    assert row["status"] == "failed" and f"FORMATION_ZENOH_{name}: " in row["error"], row["error"]


def never_run(*args, **kwargs):
    raise AssertionError("the run started")


def test_a_sweep_says_which_variables_its_runs_do_not_use(tmp_path, monkeypatch):
    """In-process runs have no bus: a shell's FORMATION_ZENOH_* variables are said not to be
    used (a warning, as formation run --mode inprocess says); a processes sweep's runs use
    SECURE=1, MODE=client with CONNECT and the tuning as formation run does."""
    from formation.sweep.campaign import _bus_environment

    for name in [k for k in os.environ if k.startswith("FORMATION_ZENOH_")]:
        monkeypatch.delenv(name)
    monkeypatch.setenv("FORMATION_ZENOH_SECURE", "1")
    monkeypatch.setenv("FORMATION_ZENOH_LEASE_MS", "2500")
    assert _bus_environment(processes_experiment(tmp_path, "inprocess")) == [
        "FORMATION_ZENOH_LEASE_MS", "FORMATION_ZENOH_SECURE"]  # fmt: skip
    assert _bus_environment(processes_experiment(tmp_path)) == []


def test_an_in_process_sweep_says_what_its_scenario_file_sets_that_its_runs_do_not_use(tmp_path):
    """A [bus] table or [runtime] keys of the scenario file itself were passed over without a
    word in process (formation run --mode inprocess says so)."""
    from formation.scenario import SCENARIO_DIR
    from formation.sweep.campaign import _unused_tables

    sc = tmp_path / "sc.toml"
    sc.write_text((SCENARIO_DIR / "paper.toml").read_text()
                  + '\n[bus]\nthreads = 2\n[runtime]\nclock = "lockstep"\ndeadline_s = 5.0\n')  # fmt: skip
    text = (
        f'[experiment]\nscenario = "{sc}"\nmode = "inprocess"\n[axes]\nfaults.loss = [0.0, 0.2]\n'
    )
    assert _unused_tables(experiment(tmp_path, text)) == [
        f"{sc}: [bus] table: not used, an in-process run has no bus",
        f"{sc}: [runtime] deadline_s: not used, an in-process run is lock-step, with no clock, "
        "deadline or watchdog",
    ]
    assert _unused_tables(experiment(tmp_path, text.replace("inprocess", "processes"))) == []
    assert _unused_tables(processes_experiment(tmp_path, "inprocess")) == []  # the paper's


def test_a_processes_sweep_sets_the_bus_and_the_clock_an_in_process_one_refuses(tmp_path):
    """In process, [bus] and [runtime] do nothing (formation run --mode inprocess says so and
    refuses --clock realtime): refused when the experiment is read, naming the key; as
    processes the same keys are swept, and runtime.clock = "lockstep" is what in process does."""
    text = '[set]\nruntime.clock = "realtime"\n[axes]\nbus.threads = [1, 2]\n'
    with pytest.raises(ExperimentError, match=r"e\.toml: set\.runtime\.clock: runtime\.clock is "):
        experiment(tmp_path, '[experiment]\nmode = "inprocess"\n' + text)
    ex = experiment(tmp_path, '[experiment]\nmode = "processes"\n' + text)
    assert [s.overrides["bus.threads"] for s in validate(ex, plan(ex))] == [1, 2]
    ex = experiment(tmp_path, '[set]\nruntime.clock = "lockstep"\n')
    assert plan(ex)[0].overrides["runtime.clock"] == "lockstep"
