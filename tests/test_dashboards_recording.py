"""One definition of a complete recording, and what a recording cut by SIGKILL holds."""

from __future__ import annotations

import json
import signal
import sys
import warnings

import numpy as np
import pytest

from bus.procs import Child
from dashboards.paths import Paths
from dashboards.recording import (
    RecorderReport,
    RecordingStatus,
    ReportFormatError,
    recording_summary,
)
from dashboards.report import read_recording
from dashboards.rrd import inspect_recording, repair_recording, verify_recording

pytestmark = pytest.mark.timeout(120)

SENT = {
    "plant": {"robot/0": {"batches": 3, "rows": 150}, "events": {"batches": 0, "rows": 0}},
    "agent/0": {"protocol": {"batches": 2, "rows": 20}},
}


def test_complete_means_every_sent_batch_and_row_and_nothing_else() -> None:
    received = {"plant": {"robot/0": {"batches": 3, "rows": 150}},
                "agent/0": {"protocol": {"batches": 2, "rows": 20}}}  # fmt: skip
    status = RecordingStatus.from_counts(SENT, received)
    assert status.complete and status.rows_sent == status.rows_received == 170
    assert set(status.streams) == {"plant:robot/0", "agent/0:protocol"}  # unused: not a stream
    short = json.loads(json.dumps(received))
    short["plant"]["robot/0"] = {"batches": 2, "rows": 100}
    assert RecordingStatus.from_counts(SENT, short).missing == ("plant:robot/0",)
    forged = {**received, "agent/7": {"protocol": {"batches": 1, "rows": 5}}}
    status = RecordingStatus.from_counts(SENT, forged)
    assert not status.complete and status.unexpected == ("agent/7:protocol",)
    assert not RecordingStatus.from_counts(SENT, received, errors=1).complete
    assert not RecordingStatus.from_counts(SENT, received, finalised=False).complete


def test_a_source_with_a_life_killed_before_it_reported_needs_at_least_what_was_sent() -> None:
    """Agent 0 crashed (SIGKILL) and came back: its first life never said what it sent, so
    the recorder holds more than the reports say; less would still be a loss."""
    more = {"plant": {"robot/0": {"batches": 3, "rows": 150}},
            "agent/0": {"protocol": {"batches": 5, "rows": 50}, "events": {"batches": 1, "rows": 1}}}  # fmt: skip
    assert not RecordingStatus.from_counts(SENT, more).complete  # checked: too much is wrong
    status = RecordingStatus.from_counts(SENT, more, unchecked=["agent/0"])
    assert status.complete and status.unchecked == ("agent/0",) and status.unexpected == ()
    less = {**more, "agent/0": {"protocol": {"batches": 1, "rows": 10}}}
    status = RecordingStatus.from_counts(SENT, less, unchecked=["agent/0"])
    assert not status.complete and status.missing == ("agent/0:protocol",)
    again = RecordingStatus.from_dict(json.loads(json.dumps(status.to_dict())))
    assert again.unchecked == ("agent/0",)


def test_status_and_report_round_trip_and_refuse_garbage() -> None:
    status = RecordingStatus.from_counts(SENT, {"plant": {"robot/0": {"batches": 1, "rows": 50}}})
    assert RecordingStatus.from_json(status.to_json()) == status
    report = RecorderReport("r1", "/x.rrd", "signal SIGTERM", {"plant": {"world": {"batches": 1,
                            "rows": 50}}}, control_ignored=2, missing_seq={"plant:world": [3]})  # fmt: skip
    assert RecorderReport.from_json(report.to_json()) == report
    line = report.to_json()
    assert line.startswith('{"recorder": "r1"') and json.loads(line)["rows"] == 50
    assert RecorderReport.from_output(["READY recorder r1", line, "bye"]) == report
    assert RecorderReport.from_output(["READY", '{"recorder": 1']) is None
    for bad in ('{"recorder": "r", "path": "p", "counts": {"plant": {"x": {"rows": -1}}}}',
                '{"path": "p"}', "not json", '{"recorder": "r"}'):  # fmt: skip
        with pytest.raises(ReportFormatError):
            RecorderReport.from_json(bad)
    with pytest.raises(ReportFormatError):
        RecordingStatus.from_counts({"plant": {"x": {"batches": "3", "rows": 1}}}, {})


# A recorder process killed by SIGKILL once its data is on disk (flush writes the
# received-checkpoint too): what a launcher finds when its recorder died.
KILLED = r"""
import os, signal, sys
import numpy as np
from bus.messages import Telemetry
from dashboards.recorder import Recorder
from formation.telemetry import ROBOT_COLUMNS
rec = Recorder(sys.argv[1], None, "killed", coalesce_s=0)
for seq in range(4):
    ticks = np.arange(seq * 50, seq * 50 + 50)
    values = np.zeros((50, len(ROBOT_COLUMNS)))
    values[:, ROBOT_COLUMNS.index("x")] = ticks
    rec.on_telemetry(Telemetry("plant", "robot/0", seq, ROBOT_COLUMNS, ticks, ticks * 0.005, values))
rec.flush()
print("FLUSHED", flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""


@pytest.fixture(scope="module")
def killed(tmp_path_factory):
    path = tmp_path_factory.mktemp("killed") / "killed.rrd"
    with Child([sys.executable, "-c", KILLED, str(path)]) as child:
        child.wait_line("FLUSHED", 60)
        assert child.proc.wait(60) == -signal.SIGKILL
    return path


def test_a_killed_recorders_file_is_inspected_and_repaired(killed) -> None:
    ok, _ = verify_recording(killed)
    assert not ok  # no footer
    insp = inspect_recording(killed)
    assert insp.readable and not insp.has_footer
    assert insp.received == {"plant": {"robot/0": {"batches": 4, "rows": 200}}} and insp.rows == 200
    with warnings.catch_warnings():  # streamed without Rerun's warning about the footer
        warnings.simplefilter("error")
        ticks = read_recording(killed).entity(Paths.robot(0)).ticks
    assert np.array_equal(ticks, np.arange(200))
    fixed = repair_recording(killed, killed.with_name("fixed.rrd"))
    assert verify_recording(fixed)[0]
    assert inspect_recording(fixed).has_footer
    assert np.array_equal(read_recording(fixed).entity(Paths.robot(0)).ticks, ticks)


def test_the_summary_of_a_dead_recorder_says_what_its_file_holds(killed) -> None:
    sent = {"plant": {"robot/0": {"batches": 6, "rows": 300}}}
    rec = recording_summary(killed, sent, None, exit_code=-9)
    assert not rec["complete"] and not rec["finalised"]
    assert rec["rows_received"] == 200 and rec["rows_sent"] == 300
    assert rec["note"].startswith("recorder died (exit code -9); the file holds 200 telemetry rows")
    assert rec["repaired"] and rec["note"].endswith(f"repaired to {rec['repaired']}")
    assert verify_recording(rec["repaired"])[0]


def test_the_summary_of_a_live_recorder_is_its_report(tmp_path) -> None:
    path = tmp_path / "x.rrd"
    path.write_bytes(b"x" * 10)
    counts = {"plant": {"robot/0": {"batches": 6, "rows": 300}}}
    report = RecorderReport("r", str(path), "STOP from launcher at tick 9: exit", counts)
    rec = recording_summary(path, counts, report, exit_code=0)
    assert rec["complete"] and rec["file_bytes"] == 10 and "note" not in rec
    assert rec["recorder"]["stopped_by"].endswith("exit")


def test_a_path_a_recording_cannot_be_written_to_is_one_clear_line(tmp_path, capsys) -> None:
    import argparse

    from dashboards.recorder_process import add_record_parser, cmd_record
    from dashboards.rrd import RecordingPathError, check_writable

    assert check_writable(tmp_path / "new" / "r.rrd") == tmp_path / "new" / "r.rrd"
    blocker = tmp_path / "file"
    blocker.write_text("x")
    for bad, why in ((tmp_path, "is a folder"), (blocker / "r.rrd", "cannot create its folder")):
        with pytest.raises(RecordingPathError, match=why):
            check_writable(bad)
    parser = argparse.ArgumentParser()
    add_record_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["record", "paper", "--run-id", "r", "--out", str(blocker / "x.rrd")])
    assert cmd_record(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cannot create its folder" in err


def _options(parser) -> set[str]:
    return {flag for action in parser._actions for flag in action.option_strings}


def test_a_recorder_takes_the_scenario_flags_of_the_plant(tmp_path, monkeypatch) -> None:
    """``formation record paper --duration 3`` was refused (the recorder had only --controller
    and --set): a recorder started next to a hand-started run's ``--duration 3`` processes
    recorded a 90 s run's info, and formation report called the finished run partial."""
    from dashboards import recorder_process
    from formation.cli import build_parser, main
    from formation.flags import scenario_from_args
    from formation.same_scenario import resolved_form

    sub = build_parser()._subparsers._group_actions[0].choices  # type: ignore[union-attr]
    plant, record = _options(sub["plant"]), _options(sub["record"])
    assert plant - record == {"--publish-telemetry"}  # a flag added to one is in the other
    assert record - plant == {"--out", "--view", "--quiet-s", "--finish-timeout-s"}
    seen = []

    def recorder(scenario, run_id, out, **kw):
        seen.append(scenario)
        return RecorderReport(run_id, str(out), "stop", {})

    monkeypatch.setattr(recorder_process, "run_recorder_process", recorder)
    flags = ["paper", "--duration", "3", "--crash", "1@1+1", "--set", "faults.share.loss=0.1"]
    assert main(["record", *flags, "--run-id", "r", "--out", str(tmp_path / "r.rrd")]) == 0
    mine = scenario_from_args(sub["plant"].parse_args(flags))
    assert seen[0].duration == mine.duration == 3.0
    assert seen[0].fault_config == mine.fault_config and mine.fault_config.crashes
    assert resolved_form(seen[0], 1) == resolved_form(mine, 1)


def test_a_recorder_process_records_without_pandas() -> None:
    """decline_pandas: pyarrow then works as it does where pandas is not installed."""
    import subprocess
    import sys

    code = (
        "from dashboards.rrd import decline_pandas; decline_pandas()\n"
        "import sys, numpy as np, rerun as rr\n"
        "rr.Points2D(np.zeros((3, 2)))  # pyarrow's conversion, which asks for pandas\n"
        "try:\n    import pandas\nexcept ImportError as e:\n    print('declined:', e)\n"
        "print('pandas' in sys.modules)\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert p.stdout.splitlines() == ["declined: pandas is not imported by a recorder process",
                                     "False"], p.stderr  # fmt: skip
