"""Hardening: forged and hostile traffic changes nothing, no orphans, Ctrl-C leaves an account."""

import json
import math
import os
import signal
import struct
import subprocess
import sys
import time

import pytest

from bus import keys
from bus.endpoint import Fifo, Subscription
from bus.liveliness import declare_alive
from bus.messages import (
    Control,
    ControlKind,
    NeighbourShare,
    RunBounds,
    SensorReading,
    WheelCommand,
    encode,
)
from bus.procs import Child
from bus.session import open_session, publisher, wait_matched
from bus.topology import free_tcp_port, hub_config, loopback_endpoint, member_config
from formation import summary as summary_mod
from formation.inprocess import run_inprocess
from formation.launcher import Launcher, LaunchOptions, scenario_args
from formation.nodes import LAUNCHER_GRACE_S
from formation.scenario import load


def _processes_of(pattern: str) -> list[int]:
    out = []
    for p in os.listdir("/proc"):
        if p.isdigit():
            try:
                with open(f"/proc/{p}/cmdline", "rb") as f:
                    cmd = f.read().replace(b"\0", b" ").decode()
                with open(f"/proc/{p}/stat") as f:
                    state = f.read().rsplit(")", 1)[1].split()[0]
            except OSError:
                continue
            if pattern in cmd and state != "Z":
                out.append(int(p))
    return out


def _cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _wait(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)  # polling /proc: there is no event to wait on


def digest(result):
    return summary_mod.state_digest(result.final_states)


def hostile_payloads(run_id: str, n: int = 3) -> list[tuple[str, bytes]]:
    """Malformed and valid-but-hostile messages on every key of a team of ``n``."""
    nan = float("nan")
    out = []
    for i in range(n):
        wrong = (i + 1) % n
        state = (0.0,) * 8
        out += [
            (keys.sensor(run_id, i), b"\x00garbage"),
            (keys.sensor(run_id, i), encode(SensorReading(0, 0.0, wrong, False, state))),
            (keys.sensor(run_id, i), encode(SensorReading(0, 0.0, i, False, state, roster=((99, 0),)))),
            (keys.command(run_id, i), encode(WheelCommand(0, 0.0, 99, (1.0, 1.0)))),
            (keys.command(run_id, i), encode(WheelCommand(10**12, 0.0, i, (1.0, 1.0)))),
            (keys.share(run_id, i), encode(NeighbourShare(0, 0.0, i, (0.0, 0.0), (0.0, 0.0),
                                                          False, 0, False,
                                                          known=((99.0,) + (0.0,) * 6,)))),
            (keys.share(run_id, i), encode(NeighbourShare(0, 0.0, i, (0.0, 0.0), (0.0, 0.0),
                                                          False, 0, False,
                                                          known=((0.0,) * 7,) * 50))),
        ]  # fmt: skip
        # NaN where the layout allows a float: decode must refuse it
        cmd = bytearray(encode(WheelCommand(5, 0.025, i, (1.0, 2.0))))
        struct.pack_into("<d", cmd, 4 + 8 + 8 + 4, nan)
        out.append((keys.command(run_id, i), bytes(cmd)))
        out.append((keys.control(run_id, i), encode(Control(ControlKind.STOP, wrong, 0, "x"))))
    out.append(
        (keys.control(run_id, keys.LAUNCHER), encode(Control(ControlKind.STOP, 5, 0, "exit")))
    )
    out.append(
        (keys.control(run_id, keys.PLANT), encode(Control(ControlKind.DONE, -1, 0, "{not json")))
    )
    out.append((keys.telemetry(run_id, keys.PLANT), b"\x01\x02"))
    return out


def test_hostile_messages_on_every_key_are_refused_counted_and_change_nothing():
    sc = load("paper", {"scenario.duration_s": 5.0})
    injected = {}

    def inject(session, run_id):
        for key, payload in hostile_payloads(run_id):
            session.put(key, payload)
            injected[key] = injected.get(key, 0) + 1

    launcher = Launcher(sc, LaunchOptions(scenario_args(sc), 0))
    result = launcher.run(on_started=inject)
    assert digest(result) == digest(run_inprocess(sc, 0))
    assert result.extra["processes"]["exit_codes"] == {"plant": 0, "agent/0": 0, "agent/1": 0,
                                                       "agent/2": 0}  # fmt: skip
    # Every one was refused by every subscriber that heard it: sensor/i by agent i; command/i
    # by the plant; share/i by the 3 agents; control/i by the launcher (control/*);
    # control/launcher by the plant, 3 agents and the launcher; telemetry by nobody (no
    # recorder). The forged DONE on control/plant is well formed: the launcher refuses the
    # report itself (a bad report, counted) and carries on.
    per_key = {"sensor": 1, "command": 1, "share": 3}
    expected = 0
    for key, count in injected.items():
        channel = keys.parse(key).channel.value
        sender = keys.parse(key).sender
        if channel == "control":
            expected += count * (5 if sender == keys.LAUNCHER else 0 if sender == keys.PLANT else 1)
        else:
            expected += count * per_key.get(channel, 0)
    assert result.extra["bus"]["malformed"] == expected
    bad = result.extra["processes"]["bad_reports"]
    assert len(bad) == 1 and "not JSON" in bad[0]


def test_secure_mode_refuses_outsiders_and_one_agent_cannot_speak_for_another(tmp_path):
    sc = load("paper", {"scenario.duration_s": 5.0})
    opts = LaunchOptions(scenario_args(sc), 0, secure=True, credentials_dir=str(tmp_path))
    launcher = Launcher(sc, opts)
    seen = {}

    def attack(session, run_id):
        hub = launcher.bus_args[1]
        # An outsider without credentials: a plain TCP session to the TLS hub never joins.
        plain_hub = hub.replace("tls/", "tcp/")
        with open_session(member_config(plain_hub)) as outsider:
            for _ in range(50):
                outsider.put(
                    keys.command(run_id, 2), encode(WheelCommand(1, 0.005, 2, (200.0, 200.0)))
                )
                outsider.put(keys.control(run_id, keys.LAUNCHER),
                             encode(Control(ControlKind.STOP, -2, 0, "exit")))  # fmt: skip
            seen["outsider_peers"] = len(outsider.info.peers_zid())
        # Agent 1's own credentials, used to forge agent 2's commands and the launcher's STOP.
        cfg = member_config(hub, secure=True).with_credentials(launcher.credentials, "agent/1")
        with open_session(cfg) as agent1:
            forged = publisher(agent1, keys.command(run_id, 2))
            stop = publisher(agent1, keys.control(run_id, keys.LAUNCHER))
            for k in range(200):
                forged.put(encode(WheelCommand(k, k * 0.005, 2, (200.0, 200.0))))
            stop.put(encode(Control(ControlKind.STOP, -2, 0, "exit")))

    result = launcher.run(on_started=attack)
    assert seen["outsider_peers"] == 0
    assert digest(result) == digest(run_inprocess(sc, 0))  # nothing forged took effect
    assert result.world_stats.falls == 0
    assert result.extra["processes"]["exit_codes"]["agent/0"] == 0


def test_killing_the_launcher_leaves_no_process_of_the_run(tmp_path):
    marker = f"killtest-{os.getpid()}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "formation.cli", "run", "paper", "--duration", "120",
         "--run-id", marker, "--out", str(tmp_path / "run"), "--no-record"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        # the launcher's temporary folder, which a killed launcher cannot remove, in the
        # test's own (it left an empty /tmp/formation-* behind at every test run)
        env={**os.environ, "TMPDIR": str(tmp_path)},
    )  # fmt: skip
    try:
        _wait(lambda: len(_processes_of(f"--run-id {marker}")) >= 5, 120, "the run's processes")
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        # a bound (polled): four processes closing their Zenoh sessions on 2 loaded cores took
        # more than 20 s once in a full parallel test run
        _wait(lambda: not _processes_of(f"--run-id {marker}"), 60, "the children to exit")
    finally:
        for pid in _processes_of(f"--run-id {marker}"):
            os.kill(pid, signal.SIGKILL)
        if proc.poll() is None:
            proc.kill()


def test_ctrl_c_of_an_in_process_run_writes_a_partial_summary(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "formation.cli", "run", "paper", "--mode", "inprocess",
         "--duration", "600", "--out", str(out), "--no-record"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        # Imports and set-up cost about 0.5-1 s of CPU; 2.5 s means it is inside the run.
        _wait(lambda: _cpu_seconds(proc.pid) > 2.5, 120, "the run to be under way")
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=180)  # the partial summary: a bound, not a wait
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130
    lines = err.strip().splitlines()
    assert "interrupted at tick" in lines[-1] and "partial summary" in lines[-1]
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] is False and 0 < s["ticks"] < 120000
    assert s["sim_time_s"] == pytest.approx(s["ticks"] * 0.005)
    assert math.isfinite(s["formation_error_m"]["rms"])


def test_a_plant_whose_launcher_vanishes_while_it_asks_for_a_fault_stops_on_its_own():
    """The plant asks its launcher to carry out a scheduled crash and waits for the answer; a
    launcher that dies then (it once did, with a traceback) left the plant waiting two
    minutes, after the agents had long stopped. Here the test is the launcher (and holds
    the agents' tokens), so that only the plant runs."""
    hub = loopback_endpoint(free_tcp_port())
    run_id = f"gone-{os.getpid()}"
    with open_session(hub_config(hub)) as session:
        control: Fifo[Control] = Fifo()
        sub = Subscription(session, keys.any_control(run_id), control.sink,
                           bounds=RunBounds(3, 400))  # fmt: skip
        tokens = [declare_alive(session, run_id, keys.agent_role(i)) for i in range(3)]
        readings = [session.declare_subscriber(keys.sensor(run_id, i), lambda _s: None)
                    for i in range(3)]  # fmt: skip
        launcher = declare_alive(session, run_id, keys.LAUNCHER)
        pub = publisher(session, keys.control(run_id, keys.LAUNCHER))
        plant = Child([sys.executable, "-m", "formation.cli", "plant", "paper", "--duration", "2",
                       "--crash", "1@0", "--run-id", run_id, "--connect", hub])  # fmt: skip
        try:
            assert control.wait_for(lambda c: c.kind == ControlKind.READY, 60) is not None
            assert wait_matched(pub, 30)
            pub.put(encode(Control(ControlKind.START, keys.control_sender_id(keys.LAUNCHER), 0)))
            ask = control.wait_for(lambda c: c.kind == ControlKind.FAULT, 60)
            assert ask is not None and json.loads(ask.text)["action"] == "kill"
            launcher.undeclare()  # the launcher is gone; nobody will answer
            t0 = time.monotonic()
            code = plant.proc.wait(timeout=LAUNCHER_GRACE_S + 15)
            took = time.monotonic() - t0
        finally:
            plant.stop()
            sub.close()
            for token in tokens:
                token.undeclare()
            for reading in readings:
                reading.undeclare()
    assert code != 0 and took < LAUNCHER_GRACE_S + 15
    assert "the launcher is gone (asked to kill agent 1); stopping" in plant.tail(2)


class _StarvedRecorder(Launcher):
    """A launcher whose recorder is frozen, just after it said READY, until the launcher sees
    it gone (its link lease expired): what a recorder starved on a loaded machine lives
    through. It then sees the launcher's token go, and come back when it relinks."""

    def _start_recorder(self, path):
        child = super()._start_recorder(path)
        child.signal(signal.SIGSTOP)
        try:
            assert self.watcher.wait_gone([keys.RECORDER], 30), "the lease did not expire"
        finally:
            child.signal(signal.SIGCONT)
        return child


def test_a_secure_recording_survives_a_recorder_starved_past_its_lease(tmp_path):
    """1 secure run in 5 had an empty recording (rows_received 0, stopped_by "launcher
    gone"): the recorder, starved past its link lease at start-up, took the launcher's token
    vanishing with its links for the launcher gone, and stopped before the run."""
    sc = load("paper", {"scenario.duration_s": 1.0})
    path = tmp_path / "run.rrd"
    opts = LaunchOptions(scenario_args(sc), 0, record=True, record_path=str(path), secure=True,
                         credentials_dir=str(tmp_path))  # fmt: skip
    result = _StarvedRecorder(sc, opts).run()
    rec = result.extra["recording"]
    assert rec["recorder"]["stopped_by"] == "STOP from launcher at tick 200: exit", rec["recorder"]
    assert rec["complete"] and rec["rows_received"] == rec["rows_sent"] > 0
