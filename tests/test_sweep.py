"""formation sweep end to end: embedded cluster, a real `dask scheduler` + `dask worker`s on
loopback, interrupt and resume, crashing runs and dying workers, bad experiment files.

Every sweep is 4 short runs (2 s of the paper scenario: L1/PID x loss 0/0.3) compared with
the same runs made by hand with formation.api.run.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import psutil
import pytest

from formation.api import run
from formation.scenario import load
from formation.sweep import ExperimentError, load_experiment, run_sweep
from formation.sweep.cli import main as sweep_main
from formation.sweep.metrics import flatten
from formation.sweep.plan import plan
from formation.sweep.store import read_table

ROOT = Path(__file__).resolve().parent.parent
SMALL = """
[experiment]
name = "small"
scenario = "paper"
seeds = 1
metrics = ["formation_error_m.*", "collisions", "fallen", "min_clearance_m", "switches.*", "bus.total.*"]

[set]
scenario.duration_s = 2.0

[axes]
controller.motion = ["l1", "pid"]
faults.loss = [0.0, 0.3]
"""
TIMING = {"wall_time_s", "run_time_s", "real_time_factor"}  # the only columns a worker changes


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("exp") / "small.toml"
    path.write_text(SMALL)
    return path


@pytest.fixture(scope="module")
def by_hand(small) -> dict[str, dict]:
    """Each run of the small sweep made by hand: run_id -> summary."""
    ex = load_experiment(small)
    return {s.run_id: run(load("paper", s.overrides), s.seed) for s in plan(ex)}


def assert_rows_match(frame, by_hand: dict[str, dict]) -> None:
    assert sorted(frame["run_id"]) == sorted(by_hand)
    for row in frame.to_dict("records"):
        summary = by_hand[row["run_id"]]
        assert row["status"] == "ok", row["error"]
        assert row["final_state_digest"] == summary["final_state_digest"]
        assert row["controller"] == summary["controller"] == row["controller.motion"]
        expected = flatten(summary)
        kept = [c for c in frame.columns if c in expected and c not in TIMING]
        assert len(kept) >= 10
        for col in kept:
            a, b = float(row[col]), expected[col]
            assert (math.isnan(a) and math.isnan(b)) or a == b, (col, a, b)


# -- the embedded cluster ------------------------------------------------------------------
def test_embedded_sweep_gives_the_rows_of_the_runs_made_by_hand(small, by_hand, tmp_path):
    out = tmp_path / "out"
    result = run_sweep(load_experiment(small), out, workers=2)
    assert (result.planned, result.ran, result.failed, result.skipped) == (4, 4, 0, 0)
    frame, meta = read_table(out)
    assert_rows_match(frame, by_hand)
    assert meta["axes_names"] == ["controller.motion", "faults.loss"]
    assert len(frame) == len(list((out / "rows").glob("*.json"))) == 4
    csv = (out / "results.csv").read_text().splitlines()
    assert len(csv) == 5 and "final_state_digest" in csv[0]
    # the report and its figures exist and are linked
    report = (out / "report.md").read_text()
    figures = sorted((out / "figures").glob("*.png"))
    assert figures and all(f"figures/{f.name}" in report for f in figures)
    agg = (out / "aggregate.csv").read_text()
    assert "ci_low" in agg and "formation_error_m.rms_steady" in agg
    # --report rebuilds it from the table alone
    for f in figures:
        f.unlink()
    (out / "report.md").unlink()
    (out / "experiment.json").unlink()
    for p in (out / "rows").glob("*.json"):
        p.unlink()
    assert sweep_main(["--report", str(out)]) == 0
    assert (out / "report.md").read_text() == report
    assert sorted((out / "figures").glob("*.png")) == figures


def flaky_run(scenario, seed, mode="inprocess"):
    """formation.api.run, but a lossy run raises and the first PID run kills its worker."""
    if scenario.fault_config.channels["share"].loss > 0:
        raise RuntimeError("injected crash")
    marker = Path(os.environ["SWEEP_TEST_MARKER"])
    if scenario.controller == "pid" and not marker.exists():
        marker.write_text(str(os.getpid()))
        os._exit(17)  # the worker process dies in the middle of the run
    return run(scenario, seed, mode)


def test_crashing_runs_are_failed_rows_and_a_dying_worker_loses_only_its_run(
    small, by_hand, tmp_path, monkeypatch
):
    marker = tmp_path / "worker-died"
    monkeypatch.setenv("SWEEP_TEST_MARKER", str(marker))  # the embedded workers inherit it
    out = tmp_path / "out"
    result = run_sweep(
        load_experiment(small), out, workers=2, report=False, runner=f"{__name__}:flaky_run"
    )
    assert marker.exists()  # a worker did die
    frame, _ = read_table(out)
    assert result.ran == 4 and result.failed == 2 and len(frame) == 4
    failed = frame[frame["status"] == "failed"]
    assert sorted(failed["faults.loss"]) == [0.3, 0.3]
    assert set(failed["error"]) == {"RuntimeError: injected crash"}
    row_file = json.loads((out / "rows" / f"{failed['run_id'].iloc[0]}.json").read_text())
    assert "flaky_run" in row_file["traceback"]
    ok = frame[frame["status"] == "ok"]
    assert sorted(ok["controller"]) == ["l1", "pid"]  # the killed run was retried
    assert_rows_match(ok, {k: v for k, v in by_hand.items() if k in set(ok["run_id"])})
    worker_pid = int(marker.read_text())
    assert not psutil.pid_exists(worker_pid) or psutil.Process(worker_pid).status() == "zombie"


# -- a real cluster: dask scheduler + dask worker processes on loopback ------------------------
def _start(cmd: list[str]) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(
        cmd, env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )


def _stop(procs: list[subprocess.Popen]) -> None:
    family = [
        c for p in procs if p.poll() is None for c in psutil.Process(p.pid).children(recursive=True)
    ]
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5)
    _, alive = psutil.wait_procs(family, timeout=10)
    for a in alive:
        a.kill()
    assert not alive, f"orphan processes: {alive}"


def test_a_real_scheduler_and_two_workers_give_identical_digests(small, by_hand, tmp_path):
    from bus.topology import free_tcp_port

    dask = str(Path(sys.executable).parent / "dask")
    address = f"tcp://127.0.0.1:{free_tcp_port()}"
    port = address.rsplit(":", 1)[1]
    procs = [_start([dask, "scheduler", "--host", "127.0.0.1", "--port", port, "--no-dashboard"])]
    try:
        for i in range(2):
            procs.append(
                _start(
                    [
                        dask,
                        "worker",
                        address,
                        "--nthreads",
                        "1",
                        "--host",
                        "127.0.0.1",
                        "--no-dashboard",
                        "--name",
                        f"w{i}",
                        "--death-timeout",
                        "60",
                    ]
                )
            )
        from distributed import Client

        with Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=60)  # the run below must see both workers
            workers = set(client.scheduler_info(n_workers=-1)["workers"])
        result = run_sweep(
            load_experiment(small), tmp_path / "out", scheduler=address, report=False
        )
        assert result.workers == 2 and result.ran == 4
        frame, _ = read_table(tmp_path / "out")
        assert_rows_match(frame, by_hand)
        assert set(frame["worker"]) <= workers  # ran there, not in an embedded cluster
    finally:
        _stop(procs)


def test_an_unreachable_scheduler_is_one_line(small, tmp_path, capsys):
    """... and leaves no folder it made (it left DIR/ with an empty table); a folder that was
    there before is kept."""
    from bus.topology import free_tcp_port

    scheduler = f"tcp://127.0.0.1:{free_tcp_port()}"
    code = sweep_main([str(small), "--out", str(tmp_path / "new" / "o"), "--scheduler", scheduler])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.count("\n") == 0
    assert (
        err.startswith("formation sweep: --scheduler tcp://127.0.0.1:") and "cannot connect" in err
    )
    assert not (tmp_path / "new").exists()
    (tmp_path / "mine").mkdir()
    assert sweep_main([str(small), "--out", str(tmp_path / "mine"), "--scheduler", scheduler]) == 2
    assert (tmp_path / "mine").is_dir()


# -- Ctrl-C and resume ------------------------------------------------------------------------
def test_an_interrupted_sweep_resumes_with_only_the_missing_runs(small, by_hand, tmp_path):
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "formation.sweep.cli",
        str(small),
        "--out",
        str(out),
        "--no-report",
        "--workers",
        "1",  # a nanny and its worker: enough to see the cluster go with the command
    ]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    first = subprocess.Popen(
        cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    family = []
    for line in first.stderr:  # one line per finished run when not on a terminal
        if " 1/4 " in line:
            family = psutil.Process(first.pid).children(recursive=True)
            first.send_signal(signal.SIGINT)
            break
    stdout, stderr = first.communicate(timeout=60)
    assert first.returncode == 130, stderr
    assert "interrupted" in stdout and "run the same command to continue" in stdout
    assert len(family) >= 2  # the embedded cluster's nanny and worker processes ...
    _, alive = psutil.wait_procs(family, timeout=10)
    assert not alive  # ... are gone with it
    kept = {p.name: p.read_text() for p in (out / "rows").glob("*.json")}
    assert 1 <= len(kept) < 4
    frame, _ = read_table(out)  # the table was compacted on the way out
    assert sorted(frame["run_id"]) == sorted(p.removesuffix(".json") for p in kept)

    second = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert second.returncode == 0, second.stderr
    assert f"({4 - len(kept)} now, {len(kept)} already done)" in second.stdout
    for name, text in kept.items():  # the finished rows were not run again
        assert (out / "rows" / name).read_text() == text
    frame, _ = read_table(out)
    assert_rows_match(frame, by_hand)
    assert sorted(frame["session"]) == sorted([1] * len(kept) + [2] * (4 - len(kept)))


# -- bad experiment files ------------------------------------------------------------------------
BAD = [
    ("[experiment]\nseeds = 0\n", "experiment.seeds: must be >= 1, got 0"),
    ("[experiment]\nsedes = 3\n", "experiment.sedes: unknown key"),
    ("[experiment]\nscenario = 'nope'\n", "experiment.scenario: no such scenario file"),
    ("[axes]\nfaults.loss = [0.1, 1.5]\n", "faults.loss: must be in [0, 1], got 1.5"),
    ("[axes]\nfaults.lost = [0.1]\n", "point faults.lost = 0.1:"),
    ("[axes]\nfaults.loss = { low = 0, high = 0.3 }\n", "axes.faults.loss.num: missing"),
    ("[axes.loss]\nvalues = [0.1]\nkeys = ['faults.{chan}.loss']\n", "{chan} names no axis"),
    ("[set]\nfaults.loss = 0.1\n[axes]\nfaults.loss = [0.2]\n", "faults.loss is also in [set]"),
    ("[experiment]\nmetrics = ['formation_eror*']\n", "matches no metric"),
    ("[axes\n", "not valid TOML"),
    # The sweep passes each run its own seed over the file's: scenario.seed would do nothing.
    ("[axes]\nscenario.seed = [1, 2]\n", "axes.scenario.seed: scenario.seed is each run's seed"),
    ("[set]\nscenario = { seed = 3 }\n", "set.scenario.seed: scenario.seed is each run's seed"),
    (
        "[experiment]\nsample = 'random'\npoints = 3\n"
        "[axes]\nscenario.seed = { low = 0, high = 9 }\n",
        "axes.scenario.seed: scenario.seed is each run's seed, which the sweep derives: use "
        "experiment.seeds (runs per point) and experiment.seed (their salt) instead",
    ),
    # In process (the default mode) there is no bus, nor a clock: those keys would do nothing.
    (
        "[set]\nruntime.clock = 'realtime'\n",
        "set.runtime.clock: runtime.clock is not used in process (an in-process run is "
        'lock-step, with no clock, deadline or watchdog); use experiment.mode = "processes"',
    ),
    ("[axes]\nbus.threads = [1, 2]\n", "axes.bus.threads: bus.threads is not used in process"),
    ("[axes]\nruntime.clock = ['lockstep', 'realtime']\n", "axes.runtime.clock: runtime.clock "),
    (
        "[axes.table]\nvalues = ['faults', 'bus']\n"
        "[axes.n]\nvalues = [1, 2]\nkeys = ['{table}.threads']\n",
        "axes.n.keys: bus.threads is not used in process",
    ),
]


@pytest.mark.parametrize(("text", "message"), BAD)
def test_a_bad_experiment_file_is_one_line_naming_file_and_key(text, message, tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert sweep_main([str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "Traceback" not in err
    assert err.startswith(f"formation sweep: {path}: ") and message in err, err
    assert not (tmp_path / "out").exists()  # nothing ran


def test_flags_override_seeds_and_duration_or_refuse(small, tmp_path, capsys):
    ex = load_experiment(small, seeds=3, duration=1.5)
    specs = plan(ex)
    assert len(specs) == 12 and {s.overrides["scenario.duration_s"] for s in specs} == {1.5}
    sweep_path = tmp_path / "dur.toml"
    sweep_path.write_text("[axes]\nscenario.duration_s = [1.0, 2.0]\n")
    assert sweep_main([str(sweep_path), "--duration", "3"]) == 2
    assert "--duration: " in capsys.readouterr().err
    assert sweep_main([str(small), "--seeds", "0"]) == 2
    assert "--seeds: must be >= 1, got 0" in capsys.readouterr().err
    with pytest.raises(ExperimentError, match="another experiment"):
        out = tmp_path / "o"
        from formation.sweep.campaign import table_meta
        from formation.sweep.store import Store

        Store(out).open(ex, table_meta(ex, specs, "x"))
        other = load_experiment(small, duration=2.5)
        Store(out).open(other, table_meta(other, plan(other), "x"))
    # The flags are kept, for the report's command that resumes the sweep.
    assert table_meta(ex, specs, "x")["flags"] == ["--seeds", "3", "--duration", "1.5"]
    with pytest.raises(ExperimentError, match=r"differs in: \[set\] or --duration"):
        Store(out).open(other, table_meta(other, plan(other), "x"))
    a_file = tmp_path / "notes.txt"
    a_file.write_text("x")
    with pytest.raises(ExperimentError, match="is a file, not a folder"):
        Store(a_file).open(ex, table_meta(ex, specs, "x"))
