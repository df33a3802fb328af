"""The recorder process of a distributed run, over Zenoh, on every exit path.

Real sessions on 127.0.0.1 (fresh ports and run ids); the telemetry of a
short in-process run is published over the bus, reliably, so every batch
must arrive. Each exit path (the launcher's STOP, SIGTERM, SIGINT, the
launcher gone) must leave a file that ``rerun rrd verify`` accepts and a
report line. Children are stopped by their context managers; waits are on
printed lines and liveliness events, never sleeps.
"""

from __future__ import annotations

import signal
import sys

import numpy as np
import pytest

from bus import keys
from bus.liveliness import AliveWatcher
from bus.messages import Control, ControlKind, Telemetry, WheelCommand, encode
from bus.procs import Child, python_child
from bus.session import open_session, publisher, wait_matched
from bus.topology import hub_config, loopback_endpoint, member_config
from dashboards.paths import Paths
from dashboards.recording import RecorderReport, RecordingStatus
from dashboards.report import read_recording
from dashboards.rrd import verify_recording
from formation.inprocess import run_inprocess
from formation.scenario import Scenario, load

pytestmark = pytest.mark.timeout(90)

WAIT = 30.0  # python + rerun + zenoh start-up on a busy 2-core machine
LAUNCHER = keys.control_sender_id(keys.LAUNCHER)

# A stand-in launcher: a process that holds the run's "launcher" liveliness token.
LAUNCHER_CHILD = r"""
import sys, threading
from bus.liveliness import declare_alive
from bus.session import open_session
from bus.topology import member_config
with open_session(member_config(sys.argv[1])) as s:
    token = declare_alive(s, sys.argv[2], "launcher")
    print("READY launcher", flush=True)
    threading.Event().wait()  # until killed
"""


class Publishers:
    """A telemetry sink publishing each source on its own key, reliably."""

    def __init__(self, session, run: str) -> None:
        self.session, self.run, self.pubs = session, run, {}

    def __call__(self, msg: Telemetry) -> None:
        sender = keys.PLANT if msg.source == "plant" else int(msg.source.split("/")[1])
        if sender not in self.pubs:
            self.pubs[sender] = publisher(self.session, keys.telemetry(self.run, sender), True)
            assert wait_matched(self.pubs[sender], WAIT)
        self.pubs[sender].put(encode(msg))


def recorder(run: str, out, endpoint: str, *extra: str) -> Child:
    return Child([sys.executable, "-m", "dashboards.recorder_process", "paper", "--run-id", run,
                  "--out", str(out), "--connect", endpoint, *extra])  # fmt: skip


def report_of(child: Child) -> RecorderReport:
    report = RecorderReport.from_output([child.wait_line('{"recorder"', WAIT)])
    assert report is not None, child.tail()
    return report


@pytest.fixture
def run() -> str:
    return keys.new_run_id()


@pytest.fixture
def scenario() -> Scenario:
    return load("paper", {"scenario.duration_s": 4.0})


def test_recorder_stops_on_the_launchers_stop_and_on_nothing_else(tmp_path, run, scenario):
    endpoint = loopback_endpoint()
    out = tmp_path / "bus.rrd"
    with open_session(hub_config(endpoint)) as hub, AliveWatcher(hub, run) as alive:
        with recorder(run, out, endpoint) as child:
            child.wait_line("READY", WAIT)
            assert alive.wait_alive([keys.RECORDER], WAIT)
            # Forged: a STOP on the recorder's own key, and one on the launcher's key that
            # names another sender (the plant). Neither may stop it.
            forged = publisher(hub, keys.control(run, keys.RECORDER))
            assert wait_matched(forged, WAIT)
            forged.put(encode(Control(ControlKind.STOP, LAUNCHER, 0, "forged")))
            stop = publisher(hub, keys.control(run, keys.LAUNCHER))
            assert wait_matched(stop, WAIT)
            stop.put(encode(Control(ControlKind.STOP, keys.control_sender_id(keys.PLANT), 0, "x")))
            held: list[Telemetry] = []  # agent 2's last batches: sent after "finish"
            pubs = Publishers(hub, run)
            result = run_inprocess(
                scenario, 0, telemetry=lambda m: (held.append if m.source == "agent/2" else pubs)(m)
            )
            junk = publisher(hub, keys.telemetry(run, keys.PLANT), True)
            junk.put(b"FM\x01\x05 truncated telemetry")
            junk.put(encode(WheelCommand(0, 0.0, 0, np.zeros(2))))  # not telemetry
            stop.put(encode(Control(ControlKind.STOP, LAUNCHER, scenario.ticks, "finish")))
            for msg in held:
                pubs(msg)
            stop.put(encode(Control(ControlKind.STOP, LAUNCHER, scenario.ticks, "exit")))
            report = report_of(child)
            assert child.proc.wait(WAIT) == 0
        assert alive.wait_gone([keys.RECORDER], WAIT)
    assert report.stopped_by == f"STOP from launcher at tick {scenario.ticks}: exit"
    assert report.control_ignored == 2  # both forged STOPs were seen, counted and ignored
    assert report.malformed == 2 and report.errors == 0 and report.missing_seq == {}
    status = RecordingStatus.from_counts(result.extra["telemetry_sent"], report.counts)
    assert status.complete, status
    ok, text = verify_recording(out)
    assert ok, text
    rec = read_recording(out)
    assert np.array_equal(rec.entity(Paths.robot(1)).ticks, np.arange(scenario.ticks))


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_recorder_finalises_its_file_on_a_signal(tmp_path, run, scenario, sig) -> None:
    endpoint = loopback_endpoint()
    out = tmp_path / "term.rrd"
    with open_session(hub_config(endpoint)) as hub:
        with recorder(run, out, endpoint, "--quiet-s", "0.05") as child:
            child.wait_line("READY", WAIT)
            result = run_inprocess(scenario, 0, telemetry=Publishers(hub, run))
            child.signal(sig)
            report = report_of(child)
            assert child.proc.wait(WAIT) == 0
    assert report.stopped_by == f"signal {signal.Signals(sig).name}"
    ok, text = verify_recording(out)
    assert ok, text
    assert report.file_bytes == out.stat().st_size
    assert 0 < report.counts["plant"]["robot/0"]["rows"] <= scenario.ticks
    sent = result.extra["telemetry_sent"]
    assert RecordingStatus.from_counts(sent, report.counts).rows_received > 0


def test_recorder_ends_when_the_launcher_is_gone(tmp_path, run, scenario) -> None:
    endpoint = loopback_endpoint()
    out = tmp_path / "orphan.rrd"
    with open_session(hub_config(endpoint)):
        with python_child(LAUNCHER_CHILD, endpoint, run) as launcher:
            launcher.wait_line("READY", WAIT)
            with recorder(run, out, endpoint, "--quiet-s", "0.05") as child:
                child.wait_line("READY", WAIT)
                if "ALIVE launcher" not in child.output:
                    child.wait_line("ALIVE launcher", WAIT)
                with open_session(member_config(endpoint)) as member:
                    run_inprocess(scenario, 0, telemetry=Publishers(member, run))
                    launcher.signal(signal.SIGKILL)  # no goodbye: its token just disappears
                    report = report_of(child)
                assert child.proc.wait(WAIT) == 0
    assert report.stopped_by == "launcher gone"
    ok, text = verify_recording(out)
    assert ok, text
    assert report.counts["plant"]["robot/0"]["batches"] > 0
