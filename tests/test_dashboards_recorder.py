"""The Rerun recorder: a short paper run recorded in process and read back with Rerun's reader.

Every check reads the .rrd with rerun's own Python API (``rerun.chunk``
through ``dashboards.report.read_recording``) or its CLI (``rerun rrd
verify``). Child processes are stopped by their context managers; waits are
on printed lines, never sleeps.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import sys
import threading

import numpy as np
import pytest
import rerun.chunk as rrc

from bus.messages import Telemetry
from bus.procs import Child
from dashboards.blueprint import Paths
from dashboards.commands import add_view_parser, cmd_view, record_run_inprocess
from dashboards.recorder import (
    Recorder,
    repair_recording,
    verify_recording,
    viewer_listening,
)
from dashboards.report import read_recording, switches_from_recording
from formation.history import team_error
from formation.inprocess import run_inprocess
from formation.scenario import load
from formation.summary import team_switches
from formation.telemetry import EVENT_KINDS

pytestmark = pytest.mark.timeout(120)

DURATION = 40.0  # the team reaches the obstacles and switches to the line at ~34 s


def nonzero(sent: dict) -> dict:
    return {s: {k: c for k, c in per.items() if c["batches"]} for s, per in sent.items()}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A 40 s paper run recorded in process; the telemetry is kept too (a tee sink)."""
    sc = dataclasses.replace(load("paper"), duration=DURATION)
    path = tmp_path_factory.mktemp("rec") / "run.rrd"
    tee: list[Telemetry] = []
    recorder = Recorder(path, sc, "test-run")

    def sink(msg: Telemetry) -> None:
        tee.append(msg)
        recorder.on_telemetry(msg)

    result = run_inprocess(sc, 0, telemetry=sink)
    recorder.close()
    return sc, result, recorder, tee, path, read_recording(path)


def test_every_robot_pose_on_every_tick(recorded) -> None:
    sc, result, _, _, _, rec = recorded
    ticks = np.arange(result.ticks)
    assert rec.robots() == list(range(sc.n_agents))
    for i in range(sc.n_agents):
        for path in (Paths.robot(i), Paths.heading(i), Paths.robot_plot(i, "tilt")):
            ent = rec.entity(path)
            assert len(ent) == result.ticks, path
            assert np.array_equal(ent.ticks, ticks), path
            assert np.allclose(ent.times, ticks * sc.control_period), path
    final = rec.entity(Paths.robot(0)).vec2()[-1]
    # the last row is the observation at the last tick (before the final step)
    assert np.all(np.isfinite(final)) and np.linalg.norm(final - result.final_states[0, :2]) < 0.1


def test_counts_received_equal_telemetry_sent(recorded) -> None:
    _, result, recorder, _, _, _ = recorded
    sent = result.extra["telemetry_sent"]
    assert recorder.counts() == nonzero(sent)
    cmp = recorder.compare(sent)
    assert cmp["ok"], cmp
    assert all(s["missing"] == 0 for s in cmp["streams"].values())
    assert recorder.stats()["errors"] == 0


def test_compare_reports_missing_batches(recorded) -> None:
    _, result, recorder, _, _, _ = recorded
    sent = json.loads(json.dumps(result.extra["telemetry_sent"]))
    sent["plant"]["robot/0"]["batches"] += 2  # two batches the recorder never saw
    sent["plant"]["robot/0"]["rows"] += 100
    cmp = recorder.compare(sent)
    top = sent["plant"]["robot/0"]["batches"]
    assert not cmp["ok"]
    assert cmp["streams"]["plant:robot/0"]["missing_seq"] == [top - 2, top - 1]


def test_switch_events_at_the_run_switch_times(recorded) -> None:
    sc, result, _, _, _, rec = recorded
    ent = rec.entity(Paths.event("switch"))
    got = sorted((round(t, 9), text) for t, text in zip(ent.times, ent.texts()))
    want = []
    names = [f.name for f in sc.agents[0].formations]
    for i, sws in enumerate(result.switches):
        for s in sws:
            text = f"switch: robot {i} {names[s.from_formation]} -> {names[s.to_formation]}"
            want.append((round(s.t, 9), f"[agent/{i}] {text}"))
    assert want, "the run must switch formation within the test duration"
    assert got == sorted(want)
    # three robots switch at the same tick: all three rows are in the file
    team = team_switches(result.switches, names, sc.agents[0].reference_formation)
    assert switches_from_recording(rec, rec.info()) == team


def test_obstacle_detection_events(recorded) -> None:
    _, result, _, tee, _, rec = recorded
    det = EVENT_KINDS.index("detection")
    rows = [
        (int(tk), line)
        for m in tee
        if m.source == "plant" and m.stream == "events"
        for tk, v, line in zip(m.ticks, m.values, m.text.split("\n"))
        if int(v[0]) == det
    ]
    ent = rec.entity(Paths.event("detection"))
    assert rows and len(ent) == len(rows)
    assert sorted(zip(ent.ticks.tolist(), ent.texts())) == sorted(
        (tk, f"[plant] {line}") for tk, line in rows
    )
    first_switch = min(s.t for sws in result.switches for s in sws)
    assert ent.times[0] <= first_switch + 1e-9  # detecting is what makes the team switch
    assert set(ent.column("TextLog:level")[0]) == {"INFO"}


def test_team_error_is_the_rms_over_standing_robots(recorded) -> None:
    _, result, _, _, _, rec = recorded
    h = result.history.arrays()
    ent = rec.entity(Paths.TEAM_ERROR)
    assert len(ent) == len(h["t"])
    assert np.allclose(ent.times, h["t"])
    assert np.allclose(ent.scalars()[:, 0], team_error(h["errors"]), equal_nan=True)
    for i in range(h["errors"].shape[1]):
        e = rec.entity(Paths.robot_error(i)).scalars()[:, 0]
        assert np.allclose(e, h["errors"][:, i], equal_nan=True)


def test_protocol_controller_and_world_series(recorded) -> None:
    sc, result, _, _, _, rec = recorded
    n_proto = result.ticks // sc.agents[0].formation_every
    for i in range(sc.n_agents):
        assert rec.entity(Paths.slot(i)).vec2().shape == (n_proto, 2)
        for q in ("u1", "u2", "u3", "V"):
            assert rec.entity(Paths.robot_plot(i, q)).scalars().shape == (n_proto, 2)
        assert rec.entity(Paths.l1(i, "x_tilde")).scalars().shape == (n_proto, 6)
        assert rec.entity(Paths.l1(i, "theta_hat_1")).scalars().shape == (n_proto, 6)
        assert rec.entity(Paths.l1(i, "w_hat")).static["SeriesLines:names"] == [
            "w_hat_0",
            "w_hat_1",
        ]
        for q in ("C_L", "C_R", "speed", "tilt_rate"):
            assert len(rec.entity(Paths.robot_plot(i, q))) == result.ticks
    target = rec.entity(Paths.TARGET)
    assert len(target) == n_proto and len(set(target.ticks)) == n_proto  # one row per tick
    cfg = sc.agents[0]
    want = cfg.target_start + cfg.target_velocity * target.times[:, None]
    assert np.allclose(target.vec2(), want, atol=1e-5)
    clear = rec.entity(Paths.MIN_CLEARANCE).scalars()
    assert clear.shape == (result.ticks, 3)
    assert np.nanmin(clear[:, 2]) == pytest.approx(result.world_stats.min_clearance, abs=1e-6)
    assert len(rec.entity(Paths.trail(0)).column("LineStrips2D:strips")[-1][0]) > 100


def test_static_world_scenario_and_blueprint(recorded) -> None:
    sc, _, _, _, path, rec = recorded
    obs = sc.world.obstacles
    st = rec.entity(Paths.OBSTACLES).static
    assert np.allclose(st["Points2D:positions"], obs[:, :2])
    assert np.allclose(st["Points2D:radii"], obs[:, 2])
    rings = rec.entity(Paths.DETECTION_RINGS).static["LineStrips2D:strips"]
    assert len(rings) == len(obs)
    ring0 = np.array(rings[0])
    r = np.hypot(*(ring0 - obs[0, :2]).T)
    assert np.allclose(r, obs[0, 2] + sc.world.detection_radii[0], atol=1e-4)
    info = rec.info()
    assert info["n_robots"] == sc.n_agents and info["controller"] == "l1"
    assert info["formations"] == ["triangle", "line"]
    assert "duration_s" in rec.entity(Paths.SCENARIO).static["TextDocument:text"][0]
    for f in ("triangle", "line"):
        assert len(rec.entity(Paths.formation(f)).static["Points2D:positions"]) == sc.n_agents
    assert rec.blueprints == 1
    assert len(rec.entity(Paths.robot(0))) and not rec.entity(Paths.OBSTACLES).table


def test_rrd_verify_passes(recorded) -> None:
    ok, out = verify_recording(recorded[4])
    assert ok, out


def synthetic(source, stream, seq, columns, ticks, values, text="") -> Telemetry:
    ticks = np.asarray(ticks, dtype=np.int64)
    return Telemetry(source, stream, seq, tuple(columns), ticks, ticks * 0.005,
                     np.asarray(values, dtype=float).reshape(len(ticks), len(columns)), text)  # fmt: skip


def test_bus_stream_events_markers_and_bad_batches(tmp_path) -> None:
    """Streams the in-process run does not make yet, and garbage, with one call per batch."""
    path = tmp_path / "s.rrd"
    rec = Recorder(path, None, "synthetic", coalesce_s=0)
    cols = ("x", "y", "p", "theta", "p_dot", "theta_dot", "psi", "psi_dot", "C_L", "C_R", "fallen")
    for seq in range(3):
        ticks = np.arange(seq * 10, seq * 10 + 10)
        v = np.zeros((10, len(cols)))
        v[:, 0] = ticks
        rec.on_telemetry(synthetic("plant", "robot/0", seq, cols, ticks, v))
    bus_cols = ("src", "sent", "delivered", "dropped", "duplicated", "delay_median",
                "delay_p99", "delay_max")  # fmt: skip
    rows = [[1, 10, 9, 1, 0, 0.01, 0.02, 0.03], [2, 10, 10, 0, 0, 0.01, 0.01, 0.01]]
    rec.on_telemetry(synthetic("agent/0", "bus", 0, bus_cols, [20, 20], rows))
    ev = ("kind", "robot", "other", "clearance")
    det, col = EVENT_KINDS.index("detection"), EVENT_KINDS.index("collision")
    rec.on_telemetry(
        synthetic(
            "plant",
            "events",
            0,
            ev,
            [5, 5, 7],
            [[det, 0, 1, 3], [det, 0, 2, 3], [col, 0, 1, -0.1]],
            "detection: a\ndetection: b\ncollision: robot 0 with obstacle 1",
        )  # fmt: skip
    )
    rec.on_telemetry(
        synthetic("agent/1", "events", 0, ("kind",), [9], [[99]], "fault: link 0->1 cut")
    )
    rec.on_telemetry(synthetic("agent/3", "weird", 0, ("a", "b"), [1, 2], [[1, 2], [3, 4]]))
    bad = Telemetry("plant", "robot/0", 3, cols, np.array([40]), np.array([0.2]), np.zeros((1, 2)))
    rec.on_telemetry(bad)  # wrong shape: counted, never raised
    rec.on_telemetry(synthetic("plant", "robot/0", 1, cols, [10], np.zeros((1, len(cols)))))  # dup
    rec.close()
    rec.on_telemetry(synthetic("plant", "world", 0, ("a",), [1], [[1]]))  # after close: ignored
    st = rec.stats()
    assert st["streams"]["plant:robot/0"]["errors"] == 1
    assert st["streams"]["plant:robot/0"]["duplicates"] == 1
    assert st["late"] == 1
    r = read_recording(path)
    assert len(r.entity(Paths.robot(0))) == 30  # the bad and the duplicate batch: not logged
    chunks = [c.entity_path for c in rrc.RrdReader(path).stream()]
    assert chunks.count("/world/robots/0") == 4  # static + one send per batch
    counts = r.entity(Paths.bus_link(1, 0, "counts")).scalars()
    assert counts.tolist() == [[10, 9, 1, 0]]
    assert r.entity(Paths.bus_link(2, 0, "delay")).scalars().shape == (1, 3)
    d = r.entity(Paths.event("detection"))
    assert d.ticks.tolist() == [5, 5] and d.texts() == [
        "[plant] detection: a",
        "[plant] detection: b",
    ]
    assert r.entity(Paths.event("fault")).texts() == ["[agent/1] fault: link 0->1 cut"]
    assert r.entity(Paths.event("collision")).column("TextLog:level") == [["ERROR"]]
    marker = r.entity(Paths.COLLISIONS)
    assert marker.ticks.tolist() == [7] and marker.vec2()[0].tolist() == [7.0, 0.0]
    assert r.entity(Paths.misc("agent/3", "weird")).scalars().tolist() == [[1, 2], [3, 4]]


def test_coalesced_batches_keep_every_row(tmp_path) -> None:
    cols = ("x", "y", "psi", "theta", "fallen")
    rec = Recorder(tmp_path / "c.rrd", None, "c", coalesce_s=60, max_rows=25)
    for seq in range(6):
        ticks = np.arange(seq * 10, seq * 10 + 10)
        rec.on_telemetry(synthetic("plant", "robot/1", seq, cols, ticks, np.ones((10, len(cols)))))
    rec.close()
    chunks = [
        c for c in rrc.RrdReader(tmp_path / "c.rrd").stream() if c.entity_path == "/world/robots/1"
    ]
    assert [c.num_rows for c in chunks if not c.is_static] == [30, 30]  # 3 + 3 batches
    assert read_recording(tmp_path / "c.rrd").entity(Paths.robot(1)).ticks.tolist() == list(
        range(60)
    )


def test_on_telemetry_from_several_threads(recorded, tmp_path) -> None:
    sc, result, _, tee, _, _ = recorded
    rec = Recorder(tmp_path / "t.rrd", sc, "threads")
    parts = [tee[k::4] for k in range(4)]
    threads = [threading.Thread(target=lambda p=p: [rec.on_telemetry(m) for m in p]) for p in parts]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    rec.close()
    assert rec.compare(result.extra["telemetry_sent"])["ok"]
    r = read_recording(tmp_path / "t.rrd")
    assert np.array_equal(r.entity(Paths.robot(2)).ticks, np.arange(result.ticks))
    # the team error does not depend on the order the batches came in
    h = result.history.arrays()
    assert np.allclose(
        r.entity(Paths.TEAM_ERROR).scalars()[:, 0], team_error(h["errors"]), equal_nan=True
    )


def test_record_run_inprocess_adds_the_recording_to_the_summary(tmp_path) -> None:
    sc = dataclasses.replace(load("paper"), duration=2.0)
    result, counts = record_run_inprocess(sc, 0, tmp_path / "r.rrd")
    assert counts == nonzero(result.extra["telemetry_sent"])
    rec = result.extra["recording"]
    assert rec["complete"] and rec["errors"] == 0 and rec["file_bytes"] > 10_000


def test_view_without_display_only_records(tmp_path, monkeypatch, capsys) -> None:
    if viewer_listening():
        pytest.skip("a Rerun viewer is listening on this machine")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    sc = dataclasses.replace(load("paper"), duration=1.0)
    rec = Recorder(tmp_path / "v.rrd", sc, "view", view=True)
    assert not rec.viewing
    run_inprocess(sc, 0, telemetry=rec.on_telemetry)
    rec.close()
    assert "not viewing live" in capsys.readouterr().err
    assert len(read_recording(tmp_path / "v.rrd").entity(Paths.robot(0))) == sc.ticks


def test_formation_view_without_display_says_so(recorded, monkeypatch, capsys) -> None:
    import argparse

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    parser = argparse.ArgumentParser()
    add_view_parser(parser.add_subparsers(dest="command"))
    assert cmd_view(parser.parse_args(["view", str(recorded[4])])) == 1
    err = capsys.readouterr().err.strip()
    assert "no display" in err and len(err.splitlines()) == 1
    assert cmd_view(parser.parse_args(["view", "/nonexistent.rrd"])) == 2


def test_formation_view_with_a_display_spawns_the_viewer(recorded, monkeypatch) -> None:
    import argparse

    import dashboards.commands as commands

    started = []
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setattr(commands.subprocess, "Popen", lambda argv, **kw: started.append(argv))
    parser = argparse.ArgumentParser()
    add_view_parser(parser.add_subparsers(dest="command"))
    assert cmd_view(parser.parse_args(["view", str(recorded[4].parent)])) == 2  # no recording.rrd
    assert cmd_view(parser.parse_args(["view", str(recorded[4])])) == 0
    (argv,) = started
    assert argv[0].endswith("rerun") and argv[1:] == [str(recorded[4])]  # its own blueprint


CUT_CHILD = r"""
import sys
from formation.scenario import load
from dashboards.commands import record_run_inprocess
said, at = [], int(sys.argv[2])
def progress(tick, ticks):
    if tick >= at and not said:
        said.append(tick)
        print("RUNNING", tick, flush=True)
record_run_inprocess(load("paper"), 0, sys.argv[1], progress=progress)
print("FINISHED", flush=True)
"""


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_recording_cut_short_by_a_signal_is_finalised(tmp_path, sig) -> None:
    path = tmp_path / "cut.rrd"
    with Child([sys.executable, "-c", CUT_CHILD, str(path), "1000"]) as child:
        child.wait_line("RUNNING", 60)
        child.signal(sig)
        # SIGINT: KeyboardInterrupt (Python then exits by SIGINT); SIGTERM: exit 143
        assert child.proc.wait(30) in (128 + sig, -sig)
    assert "FINISHED" not in child.output
    ok, out = verify_recording(path)
    assert ok, out  # the footer was written
    rec = read_recording(path)
    ticks = rec.entity(Paths.robot(0)).ticks
    assert len(ticks) >= 1000 and np.array_equal(ticks, np.arange(len(ticks)))
    assert len(ticks) < load("paper").ticks
    assert rec.blueprints == 1 and len(rec.entity(Paths.OBSTACLES).static)


def test_a_killed_recording_loads_and_can_be_repaired(tmp_path) -> None:
    path = tmp_path / "killed.rrd"
    with Child([sys.executable, "-c", CUT_CHILD, str(path), "6000"]) as child:
        child.wait_line("RUNNING", 60)
        child.signal(signal.SIGKILL)
        child.proc.wait(30)
    ok, _ = verify_recording(path)
    assert not ok  # no footer
    with pytest.warns(Warning):  # rerun warns about the missing footer, then scans
        ticks = read_recording(path).entity(Paths.robot(0)).ticks
    assert len(ticks) > 0 and np.array_equal(ticks, np.arange(len(ticks)))  # what was written
    fixed = repair_recording(path)
    ok, out = verify_recording(fixed)
    assert ok, out
    assert np.array_equal(read_recording(fixed).entity(Paths.robot(0)).ticks, ticks)
