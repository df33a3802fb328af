"""``formation run --record`` in process (a recorder child over a pipe) and ``formation view``.

The run's process and its recorder child are real processes; signals go to
the run's process as a user's would, and every file is checked with
``rerun rrd verify``. Waits are on printed lines, never sleeps.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rrc

import dashboards.viewer as viewer
from bus.procs import Child
from dashboards import pipe_recorder
from dashboards.commands import add_view_parser, cmd_view, record_run_inprocess
from dashboards.paths import Paths
from dashboards.report import read_recording
from dashboards.rrd import verify_recording
from formation.inprocess import RunResult
from formation.scenario import Scenario, load

pytestmark = pytest.mark.timeout(120)

WAIT = 60.0


def nonzero(sent: dict) -> dict:
    return {s: {k: c for k, c in per.items() if c["batches"]} for s, per in sent.items()}


@dataclasses.dataclass
class Recorded:
    scenario: Scenario
    result: RunResult
    counts: dict
    path: Path


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Recorded:
    sc = load("paper", {"scenario.duration_s": 2.0})
    path = tmp_path_factory.mktemp("rec") / "r.rrd"
    result, counts = record_run_inprocess(sc, 0, path)
    return Recorded(sc, result, counts, path)


def test_record_run_inprocess_records_everything_off_the_simulations_process(recorded):
    sc, result, counts, path = recorded.scenario, recorded.result, recorded.counts, recorded.path
    assert counts == nonzero(result.extra["telemetry_sent"])
    rec = result.extra["recording"]
    assert rec["complete"] and rec["errors"] == 0 and rec["exit_code"] == 0
    assert rec["rows_received"] == rec["rows_sent"] > 0
    assert rec["file_bytes"] == path.stat().st_size > 10_000
    assert rec["recorder"]["stopped_by"] == "end of pipe"
    assert 0 < rec["sink_cpu_s"] < 1.0  # what recording cost the simulation's process
    ok, out = verify_recording(path)
    assert ok, out
    assert np.array_equal(read_recording(path).entity(Paths.robot(2)).ticks, np.arange(sc.ticks))


def test_the_file_holds_one_blueprint_with_the_layout_the_data_told(recorded) -> None:
    """Without a viewer the child sends the blueprint once the layout settled (the
    controller's groups, the plant's command links), not once at the start and per change."""
    reader = rrc.RrdReader(recorded.path)
    (blueprint,) = reader.blueprints()
    names = {str(v) for chunk in reader.stream(store=blueprint)
             for col in chunk.to_record_batch().columns for v in col.to_pylist()}  # fmt: skip
    assert "['Bus -> plant: counts']" in names and "['L1 x_tilde']" in names


def test_the_recorder_child_runs_on_one_core_and_exits_with_0(tmp_path) -> None:
    """While the run goes on the child keeps to one core (the last the run may use); close
    returns with its report before the child's teardown is over, and its exit status is 0."""
    sc = load("paper", {"scenario.duration_s": 0.5})
    rec = pipe_recorder.PipeRecorder(tmp_path / "one.rrd", sc, "one-core")
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) > 1:
        assert os.sched_getaffinity(rec.pid) == {cpus[-1]}
    report = rec.close()
    assert report is not None and report.errors == 0 and rec.exit_code == 0
    assert rec._proc.wait(WAIT) == 0 and report.cpu_s > 0


def test_the_simulation_process_does_not_import_rerun(tmp_path) -> None:
    code = (
        "import sys\n"
        "from formation.scenario import load\n"
        "from dashboards.commands import record_run_inprocess\n"
        f"result, _ = record_run_inprocess(load('paper', {{'scenario.duration_s': 0.5}}), 0, "
        f"{str(tmp_path / 'x.rrd')!r})\n"
        "print('RERUN', 'rerun' in sys.modules, result.extra['recording']['complete'])\n"
    )
    with Child([sys.executable, "-c", code]) as child:
        assert child.wait_line("RERUN", WAIT) == "RERUN False True"


CUT_CHILD = r"""
import sys
from formation.inprocess import RunResult
from formation.scenario import Scenario, load
from dashboards.commands import record_run_inprocess
said, at = [], int(sys.argv[2])
def progress(tick, ticks):
    if tick >= at and not said:
        said.append(tick)
        print("RUNNING", tick, flush=True)
result, _ = record_run_inprocess(load("paper"), 0, sys.argv[1], progress=progress)
print("FINISHED", flush=True)
"""


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_recording_cut_short_by_a_signal_is_finalised(tmp_path, sig) -> None:
    path = tmp_path / "cut.rrd"
    with Child([sys.executable, "-c", CUT_CHILD, str(path), "1000"]) as child:
        child.wait_line("RUNNING", WAIT)
        child.signal(sig)
        # SIGINT: KeyboardInterrupt (Python then exits by SIGINT); SIGTERM: exit 143
        assert child.proc.wait(WAIT) in (128 + sig, -sig)
    assert "FINISHED" not in child.output
    ok, out = verify_recording(path)
    assert ok, out  # the footer was written
    rec = read_recording(path)
    ticks = rec.entity(Paths.robot(0)).ticks
    assert len(ticks) >= 1000 and np.array_equal(ticks, np.arange(len(ticks)))
    assert len(ticks) < load("paper").ticks
    assert rec.blueprints >= 1 and len(rec.entity(Paths.OBSTACLES).static)


def test_a_killed_run_still_leaves_a_finalised_recording(tmp_path) -> None:
    """SIGKILL of the simulation: its recorder child sees the pipe end and finalises."""
    path = tmp_path / "killed.rrd"
    with Child([sys.executable, "-c", CUT_CHILD, str(path), "1000"]) as child:
        child.wait_line("RUNNING", WAIT)
        child.signal(signal.SIGKILL)
        assert child.proc.wait(WAIT) == -signal.SIGKILL
        # The recorder child shares the run's stderr, so this pipe ends when it has exited.
        while child.lines.get(timeout=WAIT) is not None:
            pass
    ok, out = verify_recording(path)
    assert ok, out
    # what had reached the pipe (batches still queued in the killed process are lost)
    ticks = read_recording(path).entity(Paths.robot(0)).ticks
    assert len(ticks) > 0 and np.array_equal(ticks, np.arange(len(ticks)))


KILL_RECORDER_CHILD = r"""
import json, os, signal, sys
from formation.inprocess import RunResult
from formation.scenario import Scenario, load
from dashboards.commands import record_run_inprocess
from dashboards import pipe_recorder
started = []
class Spy(pipe_recorder.PipeRecorder):
    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        started.append(self)
pipe_recorder.PipeRecorder = Spy
import dashboards.commands as commands
commands.PipeRecorder = Spy
def progress(tick, ticks):
    if tick == 400:
        os.kill(started[0].pid, signal.SIGKILL)
result, _ = record_run_inprocess(load("paper", {"scenario.duration_s": 4.0}), 0, sys.argv[1],
                                 progress=progress)
print(json.dumps(result.extra["recording"]), flush=True)
"""


def test_a_killed_recorder_is_reported_not_hidden(tmp_path) -> None:
    """SIGKILL of the recorder child: the run goes on; the summary says what the file holds."""
    path = tmp_path / "died.rrd"
    with Child([sys.executable, "-c", KILL_RECORDER_CHILD, str(path)]) as child:
        rec = json.loads(child.wait_line('{"run_id"', WAIT))
        assert child.proc.wait(WAIT) == 0
    assert not rec["complete"] and rec["exit_code"] == -signal.SIGKILL
    assert rec["note"].startswith(f"recorder died (exit code {-signal.SIGKILL})")
    assert rec["rows_received"] < rec["rows_sent"]
    if rec["inspection"]["chunks"]:  # it had written something before it died
        assert rec["repaired"] and verify_recording(rec["repaired"])[0]


def view(*argv: str) -> int:
    parser = argparse.ArgumentParser()
    add_view_parser(parser.add_subparsers(dest="command"))
    return cmd_view(parser.parse_args(["view", *argv]))


def test_formation_view_without_display_says_so(recorded, monkeypatch, capsys) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert view(str(recorded.path)) == 1
    err = capsys.readouterr().err.strip()
    assert "no display" in err and len(err.splitlines()) == 1
    assert view("/nonexistent.rrd") == 2


def test_formation_view_with_a_display_spawns_the_viewer(recorded, monkeypatch) -> None:
    started = []
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setattr(viewer.subprocess, "Popen", lambda argv, **kw: started.append(argv))
    path = recorded.path
    assert view(str(path.parent)) == 2  # no recording.rrd in that folder
    assert view(str(path)) == 0
    (argv,) = started
    assert argv[0].endswith("rerun") and argv[1:] == [str(path)]  # it carries its blueprint


def test_a_recorded_run_with_a_crash_counts_every_life_of_the_agent(tmp_path) -> None:
    """In process every life reports what it sent: the crashed agent's lives add up, and
    the recording is complete exactly (it once took only the last life's counts)."""
    sc = load("paper", {"scenario.duration_s": 2.0,
                        "faults.crashes": [{"agent": 1, "at_s": 0.5, "down_s": 0.5}]})  # fmt: skip
    result, _ = record_run_inprocess(sc, 0, tmp_path / "crash.rrd")
    rec = result.extra["recording"]
    assert rec["complete"] and rec["unchecked"] == [], rec["missing"]
    assert rec["rows_sent"] == rec["rows_received"] > 0
    lives = [r for r in result.extra["agent_lives"] if r["agent"] == 1]
    assert len(lives) == 2


def test_a_recorder_child_started_early_records_the_run(tmp_path) -> None:
    """Started before its recording is known (it imports Rerun meanwhile), handed the
    header by the recorder that takes it: the recording is the same as with one started then."""
    sc = load("paper", {"scenario.duration_s": 1.0})
    child = pipe_recorder.RecorderChild()
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) > 1:
        assert os.sched_getaffinity(child.pid) == {cpus[-1]}
    result, counts = record_run_inprocess(sc, 0, tmp_path / "early.rrd", child=child)
    assert child.taken and child.proc.wait(WAIT) == 0
    child.close()  # taken: nothing more to do
    rec = result.extra["recording"]
    assert rec["complete"] and rec["rows_received"] == rec["rows_sent"] > 0
    assert counts == nonzero(result.extra["telemetry_sent"])
    assert verify_recording(tmp_path / "early.rrd")[0]


def test_a_recorder_child_nothing_took_is_stopped_and_says_nothing(capfd) -> None:
    """Killed and reaped by close(); one whose pipe ends before a header (its parent died
    first) exits by itself, with 0 and no word."""
    killed = pipe_recorder.RecorderChild()
    killed.close()
    assert killed.proc.returncode == -signal.SIGKILL
    orphan = pipe_recorder.RecorderChild()
    os.close(orphan.fd)  # as the death of its parent would
    orphan.taken = True
    assert orphan.proc.wait(WAIT) == 0
    assert orphan.proc.stdout is not None and orphan.proc.stdout.read() == b""
    orphan.proc.stdout.close()
    assert capfd.readouterr().err == ""
