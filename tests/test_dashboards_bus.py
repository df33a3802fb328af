"""Recording over Zenoh: the standalone recorder process and the in-launcher hook.

Real sessions on 127.0.0.1 (fresh ports and run ids); the telemetry of a
short in-process run is published over the bus, reliably, so every batch
must arrive. Children are stopped by their context managers; waits are on
printed lines and events, never sleeps.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import sys

import numpy as np
import pytest

from bus import keys
from bus.liveliness import AliveWatcher
from bus.messages import Control, ControlKind, Telemetry, WheelCommand, encode
from bus.procs import Child
from bus.session import (
    hub_config,
    loopback_endpoint,
    member_config,
    open_session,
    publisher,
    wait_matched,
)
from dashboards.blueprint import Paths
from dashboards.recorder import RecordingHook, verify_recording
from dashboards.report import read_recording
from formation.inprocess import run_inprocess
from formation.scenario import load

pytestmark = pytest.mark.timeout(90)

WAIT = 20.0  # python + rerun + zenoh start-up on a busy 2-core machine


def nonzero(sent: dict) -> dict:
    return {s: {k: c for k, c in per.items() if c["batches"]} for s, per in sent.items()}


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


@pytest.fixture
def run() -> str:
    return keys.new_run_id()


@pytest.fixture
def scenario():
    return dataclasses.replace(load("paper"), duration=6.0)


def test_recorder_process_records_until_the_launcher_says_stop(tmp_path, run, scenario) -> None:
    endpoint = loopback_endpoint()
    out = tmp_path / "bus.rrd"
    argv = [sys.executable, "-m", "dashboards.recorder", "paper", "--run-id", run,
            "--out", str(out), "--connect", endpoint]  # fmt: skip
    with open_session(hub_config(endpoint)) as hub, AliveWatcher(hub, run) as alive:
        with Child(argv) as child:
            child.wait_line("READY", WAIT)
            assert alive.wait_alive([keys.RECORDER], WAIT)
            held: list[Telemetry] = []  # the agents' last batches: sent after "finish"
            pubs = Publishers(hub, run)

            def sink(msg: Telemetry) -> None:
                (held.append if msg.source == "agent/2" else pubs)(msg)

            result = run_inprocess(scenario, 0, telemetry=sink)
            junk = publisher(hub, keys.telemetry(run, keys.PLANT), True)
            junk.put(b"FM\x01\x05 truncated telemetry")
            junk.put(encode(WheelCommand(0, 0.0, 0, np.zeros(2))))  # not telemetry
            stop = publisher(hub, keys.control(run, keys.LAUNCHER))
            assert wait_matched(stop, WAIT)
            stop.put(encode(Control(ControlKind.STOP, -2, scenario.ticks, "finish")))
            for msg in held:
                pubs(msg)
            stop.put(encode(Control(ControlKind.STOP, -2, scenario.ticks, "exit")))
            report = json.loads(child.wait_line("{", WAIT))
            assert child.proc.wait(WAIT) == 0
        assert alive.wait_gone([keys.RECORDER], WAIT)
    assert report["stopped_by"] == f"STOP from launcher at tick {scenario.ticks}: exit"
    assert report["counts"] == nonzero(result.extra["telemetry_sent"])
    assert report["missing"] == {} and report["errors"] == 0
    assert report["malformed"] == 2
    ok, text = verify_recording(out)
    assert ok, text
    rec = read_recording(out)
    assert np.array_equal(rec.entity(Paths.robot(1)).ticks, np.arange(scenario.ticks))


def test_recorder_process_finalises_its_file_on_sigterm(tmp_path, run, scenario) -> None:
    endpoint = loopback_endpoint()
    out = tmp_path / "term.rrd"
    argv = [sys.executable, "-m", "dashboards.recorder", "paper", "--run-id", run,
            "--out", str(out), "--connect", endpoint, "--quiet-s", "0.05"]  # fmt: skip
    with open_session(hub_config(endpoint)) as hub:
        with Child(argv) as child:
            child.wait_line("READY", WAIT)
            run_inprocess(dataclasses.replace(scenario, duration=1.0), 0,
                          telemetry=Publishers(hub, run))  # fmt: skip
            child.signal(signal.SIGTERM)
            report = json.loads(child.wait_line("{", WAIT))
            assert child.proc.wait(WAIT) == 0
    assert report["stopped_by"] == "signal"
    ok, text = verify_recording(out)
    assert ok, text
    assert report["rows"] > 0 and report["file_bytes"] == out.stat().st_size


def test_recording_hook_records_inside_the_launcher(tmp_path, run, scenario) -> None:
    """What ``run_processes(..., on_session=hook)`` does, with an agent-like member session."""
    endpoint = loopback_endpoint()
    hook = RecordingHook(tmp_path / "hook.rrd", scenario, quiet_s=0.05)
    with open_session(hub_config(endpoint)) as launcher:
        attached = hook(launcher, run)
        try:
            with open_session(member_config(endpoint)) as member:
                result = run_inprocess(scenario, 0, telemetry=Publishers(member, run))
                # the member keeps its session until the recorder has it all (close does not flush)
                assert hook.bus is not None
                assert hook.bus.wait_quiet(0.3, timeout=WAIT)
        finally:
            attached.close()
    info = hook.report(result.extra["telemetry_sent"])
    assert info["complete"], hook.recorder.compare(result.extra["telemetry_sent"])
    assert info["malformed"] == 0 and info["errors"] == 0
    rec = read_recording(tmp_path / "hook.rrd")
    assert len(rec.entity(Paths.TEAM_ERROR)) == len(result.history.t)
