"""The Rerun recorder: a short run recorded in process and read back with Rerun's reader.

Every check reads the .rrd with rerun's own Python API (``rerun.chunk``
through ``dashboards.report.read_recording``) or its CLI (``rerun rrd
verify``). The run is the paper's team with two obstacles moved onto its
path, so it detects, switches to the line and, with the safety layer off
(the paper's protocol alone), collides within 10 s.
"""

from __future__ import annotations

import dataclasses
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rerun.chunk as rrc

from bus.messages import Telemetry
from dashboards.paths import Paths, column_groups
from dashboards.recorder import Recorder
from dashboards.recording import RecordingStatus
from dashboards.report import Recording, read_recording, switches_from_recording
from dashboards.routes import ROBOT_SERIES, WORLD_SERIES
from dashboards.rrd import inspect_recording, verify_recording
from formation import telemetry as tm
from formation.history import team_error
from formation.inprocess import RunResult, run_inprocess
from formation.scenario import Scenario, load
from formation.summary import team_switches

pytestmark = pytest.mark.timeout(120)

NEAR = [{"center": [7.0, 8.5], "radius_m": 1.0}, {"center": [9.5, 6.5], "radius_m": 1.0}]


def short_run(duration: float = 10.0, **overrides: Any) -> Scenario:
    """The paper's team meeting two obstacles at ~5 s (it switches to the line at 5.25 s),
    with the paper's protocol alone (no CBF filter, no navigator) so that it collides."""
    return load(
        "paper",
        {
            "scenario.duration_s": duration,
            "obstacles": NEAR,
            "protocol.safety": "none",
            "protocol.navigation": "none",
            "target.pace": "fixed",  # the paper's c(t): a target that waits spaces them out
            **overrides,
        },
    )


def nonzero(sent: dict) -> dict:
    return {s: {k: c for k, c in per.items() if c["batches"]} for s, per in sent.items()}


@dataclasses.dataclass
class Recorded:
    scenario: Scenario
    result: RunResult
    recorder: Recorder
    tee: list[Telemetry]  # every batch the run sent, in order
    path: Path
    rec: Recording


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Recorded:
    """A 10 s run recorded in process; the telemetry is kept too (a tee sink)."""
    sc = short_run()
    path = tmp_path_factory.mktemp("rec") / "run.rrd"
    tee: list[Telemetry] = []
    recorder = Recorder.for_scenario(path, sc, "test-run")

    def sink(msg: Telemetry) -> None:
        tee.append(msg)
        recorder.on_telemetry(msg)

    result = run_inprocess(sc, 0, telemetry=sink)
    recorder.close()
    return Recorded(sc, result, recorder, tee, path, read_recording(path))


def test_every_robot_pose_on_every_tick(recorded: Recorded) -> None:
    sc, result, rec = recorded.scenario, recorded.result, recorded.rec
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


def test_the_recording_is_complete_and_says_what_it_holds(recorded: Recorded) -> None:
    sent = recorded.result.extra["telemetry_sent"]
    assert recorded.recorder.counts() == nonzero(sent)
    status = RecordingStatus.from_counts(sent, recorded.recorder.counts())
    assert status.complete and not status.missing and not status.unexpected
    assert status.rows_received == status.rows_sent > 0
    assert recorded.recorder.stats()["errors"] == 0
    # the file's own checkpoint says the same (what a cut file would be judged by)
    insp = inspect_recording(recorded.path)
    assert insp.has_footer and insp.received == recorded.recorder.counts()
    assert insp.rows == status.rows_received and insp.entity_rows > insp.rows


def test_missing_batches_make_it_incomplete(recorded: Recorded) -> None:
    sent = nonzero(recorded.result.extra["telemetry_sent"])
    sent["plant"]["robot/0"] = {
        "batches": sent["plant"]["robot/0"]["batches"] + 2,  # two the recorder never saw
        "rows": sent["plant"]["robot/0"]["rows"] + 100,
    }
    status = RecordingStatus.from_counts(sent, recorded.recorder.counts())
    assert not status.complete and status.missing == ("plant:robot/0",)
    top = sent["plant"]["robot/0"]["batches"]
    assert recorded.recorder.missing_seq(sent) == {"plant:robot/0": [top - 2, top - 1]}


def test_switch_events_at_the_run_switch_times(recorded: Recorded) -> None:
    sc, result, rec = recorded.scenario, recorded.result, recorded.rec
    ent = rec.entity(Paths.event("switch"))
    got = sorted((round(t, 9), text) for t, text in zip(ent.times, ent.texts()))
    names = [f.name for f in sc.agents[0].formations]
    want = [
        (
            round(s.t, 9),
            f"[agent/{i}] switch: robot {i} {names[s.from_formation]} -> {names[s.to_formation]}",
        )  # fmt: skip
        for i, sws in enumerate(result.switches)
        for s in sws
    ]
    assert want, "the run must switch formation within the test duration"
    assert got == sorted(want)
    # three robots switch at the same tick: all three rows are in the file
    team = team_switches(result.switches, names, sc.agents[0].reference_formation)
    assert switches_from_recording(rec, rec.info()) == team


def test_obstacle_detection_events(recorded: Recorded) -> None:
    det = tm.EVENT_KINDS.index("detection")
    rows = [
        (int(tk), line)
        for m in recorded.tee
        if m.source == "plant" and m.stream == "events"
        for tk, v, line in zip(m.ticks, m.values, m.text.split("\n"))
        if int(v[0]) == det
    ]
    ent = recorded.rec.entity(Paths.event("detection"))
    assert rows and len(ent) == len(rows)
    assert sorted(zip(ent.ticks.tolist(), ent.texts())) == sorted(
        (tk, f"[plant] {line}") for tk, line in rows
    )
    first_switch = min(s.t for sws in recorded.result.switches for s in sws)
    assert ent.times[0] <= first_switch + 1e-9  # detecting is what makes the team switch
    assert set(ent.column("TextLog:level")[0]) == {"INFO"}


def test_collisions_are_events_and_markers_at_the_robot(recorded: Recorded) -> None:
    events = [e for e in recorded.result.world_stats.events if e.kind == "collision"]
    assert events, "the obstacles are placed so that the run collides"
    logged = recorded.rec.entity(Paths.event("collision"))
    assert logged.ticks.tolist() == [e.tick for e in events]
    assert logged.column("TextLog:level")[0] == ["ERROR"]
    markers = recorded.rec.entity(Paths.COLLISIONS)
    assert markers.ticks.tolist() == [e.tick for e in events]
    pos = recorded.rec.entity(Paths.robot(events[0].robot))
    k = int(np.searchsorted(pos.ticks, events[0].tick))
    assert np.allclose(markers.vec2()[0], pos.vec2()[k], atol=1e-5)


def test_team_error_is_formation_history_team_error(recorded: Recorded) -> None:
    h = recorded.result.history.arrays()
    ent = recorded.rec.entity(Paths.TEAM_ERROR)
    assert len(ent) == len(h["t"])
    assert np.allclose(ent.times, h["t"])
    assert np.allclose(ent.scalars()[:, 0], team_error(h["errors"]), equal_nan=True)
    for i in range(h["errors"].shape[1]):
        e = recorded.rec.entity(Paths.robot_error(i)).scalars()[:, 0]
        assert np.allclose(e, h["errors"][:, i], equal_nan=True)


def test_protocol_controller_and_world_series(recorded: Recorded) -> None:
    sc, result, rec = recorded.scenario, recorded.result, recorded.rec
    n_proto = result.ticks // sc.agents[0].formation_every
    from agents.motion import make_controller

    groups = column_groups(make_controller(sc.agents[0].motion).columns)
    for i in range(sc.n_agents):
        assert rec.entity(Paths.slot(i)).vec2().shape == (n_proto, 2)
        for q in ("u1", "u2", "u3", "V"):
            assert rec.entity(Paths.robot_plot(i, q)).scalars().shape == (n_proto, 2)
        for group, columns in groups.items():
            ent = rec.entity(Paths.controller(i, "l1", group))
            assert ent.scalars().shape == (n_proto, len(columns)), group
            assert ent.static["SeriesLines:names"] == [f"{c} {i}" for c in columns]
        for q, _ in ROBOT_SERIES:
            assert len(rec.entity(Paths.robot_plot(i, q))) == result.ticks
        # The safety layer is off in this run: both modes read "off" at every protocol tick.
        for q, modes in (("navigation", tm.NAVIGATION_MODES), ("safety", tm.SAFETY_MODES)):
            levels = rec.entity(Paths.robot_plot(i, q)).scalars()
            assert levels.shape[0] == n_proto and (levels == modes.index("off")).all()
    target = rec.entity(Paths.TARGET)
    assert len(target) == n_proto and len(set(target.ticks)) == n_proto  # one row per tick
    cfg = sc.agents[0]
    want = cfg.target_start + cfg.target_velocity * target.times[:, None]
    assert np.allclose(target.vec2(), want, atol=1e-5)
    clear = rec.entity(Paths.MIN_CLEARANCE).scalars()
    world = np.vstack([m.values for m in recorded.tee if m.stream == "world"])
    sent = world[:, [tm.WORLD_COLUMNS.index(c) for c in WORLD_SERIES]]
    assert np.allclose(clear, np.where(np.isfinite(sent), sent, np.nan), equal_nan=True)
    assert len(rec.entity(Paths.trail(0)).column("LineStrips2D:strips")[-1][0]) > 30


def test_the_recorder_reads_the_columns_formation_telemetry_names() -> None:
    """A renamed column in formation/telemetry.py must fail here, not vanish from the viewer."""
    assert {c for _, c in ROBOT_SERIES} | {"x", "y", "psi", "fallen"} <= set(tm.ROBOT_COLUMNS)
    assert set(WORLD_SERIES) <= set(tm.WORLD_COLUMNS)
    proto = set(tm.PROTOCOL_COLUMNS)
    assert {f"{q}_{a}" for q in ("u1", "u2", "u3", "V", "slot", "target") for a in "xy"} <= proto
    assert {"error", "formation", "detecting", "navigation", "safety", "behind_s"} <= proto
    assert {"src", "sent", "delivered", "dropped", "duplicated"} <= set(tm.BUS_COLUMNS)
    assert tm.EVENT_COLUMNS[0] == "robot"


def test_static_world_scenario_and_blueprint(recorded: Recorded) -> None:
    sc, rec = recorded.scenario, recorded.rec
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
    assert info["formations"] == ["triangle", "line"] and info["reference_formation"] == 0
    assert "duration_s" in rec.entity(Paths.SCENARIO).static["TextDocument:text"][0]
    for f in sc.agents[0].formations:
        pts = rec.entity(Paths.formation(f.name)).static["Points2D:positions"]
        assert np.allclose(pts, f.points(sc.n_agents), atol=1e-6)
    # the layout, then again once the controller's groups are known from its first batch,
    # and once the plant's bus stream shows the command links
    assert rec.blueprints == 3
    assert len(rec.entity(Paths.robot(0))) and not rec.entity(Paths.OBSTACLES).table


def test_rrd_verify_passes(recorded: Recorded) -> None:
    ok, out = verify_recording(recorded.path)
    assert ok, out


def synthetic(source, stream, seq, columns, ticks, values, text="") -> Telemetry:
    ticks = np.asarray(ticks, dtype=np.int64)
    return Telemetry(source, stream, seq, tuple(columns), ticks, ticks * 0.005,
                     np.asarray(values, dtype=float).reshape(len(ticks), len(columns)), text)  # fmt: skip


def test_events_markers_misc_and_bad_batches(tmp_path) -> None:
    """One call per batch; garbage is counted, never raised, never logged."""
    path = tmp_path / "s.rrd"
    rec = Recorder(path, None, "synthetic", coalesce_s=0)
    cols = tm.ROBOT_COLUMNS
    x = cols.index("x")
    for seq in range(3):
        ticks = np.arange(seq * 10, seq * 10 + 10)
        v = np.zeros((10, len(cols)))
        v[:, x] = ticks
        rec.on_telemetry(synthetic("plant", "robot/0", seq, cols, ticks, v))
    ev = ("kind", *tm.EVENT_COLUMNS)
    det, col = tm.EVENT_KINDS.index("detection"), tm.EVENT_KINDS.index("collision")
    rec.on_telemetry(synthetic(
        "plant", "events", 0, ev, [5, 5, 7], [[det, 0, 1, 3], [det, 0, 2, 3], [col, 0, 1, -0.1]],
        "detection: a\ndetection: b\ncollision: robot 0 with obstacle 1",
    ))  # fmt: skip
    rec.on_telemetry(synthetic("agent/1", "events", 0, ("kind",), [9], [[99]], "odd: thing"))
    rec.on_telemetry(synthetic("agent/3", "weird", 0, ("a", "b"), [1, 2], [[1, 2], [3, 4]]))
    bad = Telemetry("plant", "robot/0", 3, cols, np.array([40]), np.array([0.2]), np.zeros((1, 2)))
    rec.on_telemetry(bad)  # wrong shape: counted, never raised
    rec.on_telemetry(synthetic("plant", "robot/0", 1, cols, [10], np.zeros((1, len(cols)))))  # dup
    rec.close()
    rec.on_telemetry(synthetic("plant", "world", 0, ("a",), [1], [[1]]))  # after close: ignored
    st = rec.stats()
    assert st["streams"]["plant:robot/0"]["errors"] == 1
    assert st["streams"]["plant:robot/0"]["duplicates"] == 1
    assert st["streams"]["plant:robot/0"]["batches"] == 3  # neither the bad nor the duplicate
    assert st["late"] == 1
    r = read_recording(path)
    assert len(r.entity(Paths.robot(0))) == 30
    chunks = [c.entity_path for c in rrc.RrdReader(path).stream()]
    assert chunks.count("/world/robots/0") == 4  # static + one send per batch
    d = r.entity(Paths.event("detection"))
    assert d.ticks.tolist() == [5, 5]
    assert d.texts() == ["[plant] detection: a", "[plant] detection: b"]
    assert r.entity(Paths.OTHER_EVENTS).texts() == ["[agent/1] odd: thing"]  # kind 99: unknown
    assert r.entity(Paths.event("collision")).column("TextLog:level") == [["ERROR"]]
    marker = r.entity(Paths.COLLISIONS)
    assert marker.ticks.tolist() == [7] and marker.vec2()[0].tolist() == [7.0, 0.0]
    assert r.entity(Paths.misc("agent/3", "weird")).scalars().tolist() == [[1, 2], [3, 4]]


def test_event_kinds_added_at_run_time_get_their_own_entity(tmp_path, monkeypatch) -> None:
    kinds = (*tm.EVENT_KINDS, "crash", "stall")
    monkeypatch.setattr(tm, "EVENT_KINDS", kinds)
    rec = Recorder(tmp_path / "k.rrd", None, "kinds", coalesce_s=0)
    ev = ("kind", *tm.EVENT_COLUMNS)
    rows = [
        [kinds.index("crash"), 1, -1, 0],
        [kinds.index("stall"), 2, -1, 0],
        [len(kinds), 0, 0, 0],
    ]
    rec.on_telemetry(synthetic("plant", "events", 0, ev, [3, 4, 5], rows, "a\nb\nc"))
    rec.close()
    r = read_recording(tmp_path / "k.rrd")
    assert r.entity(Paths.event("crash")).texts() == ["[plant] a"]
    assert r.entity(Paths.event("crash")).column("TextLog:level") == [["ERROR"]]
    assert r.entity(Paths.event("stall")).texts() == ["[plant] b"]
    assert r.entity(Paths.OTHER_EVENTS).ticks.tolist() == [5]


def test_any_controller_columns_are_grouped_by_their_prefix(tmp_path) -> None:
    """A controller the recorder has never heard of: its groups, and a blueprint for them."""
    cols = ("gain", "v_hat_0", "v_hat_1", "v_hat_2", "k_0_0", "k_0_1", "residual_0")
    rec = Recorder(tmp_path / "c.rrd", None, "ctrl", coalesce_s=0)
    values = np.arange(2 * len(cols)).reshape(2, len(cols))
    rec.on_telemetry(synthetic("agent/4", "controller", 0, cols, [0, 10], values))
    rec.close()
    r = read_recording(tmp_path / "c.rrd")
    got = {p.rsplit("/", 1)[1] for p in r.under("plots/robots/4/controller")}
    assert got == {"gain", "v_hat", "k_0", "residual"}
    v_hat = r.entity(Paths.controller(4, "controller", "v_hat"))
    assert v_hat.scalars().tolist() == [[1, 2, 3], [8, 9, 10]]
    assert v_hat.static["SeriesLines:names"] == ["v_hat_0 4", "v_hat_1 4", "v_hat_2 4"]
    assert rec.router.layout.controller_groups == ("gain", "v_hat", "k_0", "residual")
    assert r.blueprints == 2  # re-sent with a view per group


def test_bus_links_with_and_without_a_channel_column(tmp_path) -> None:
    rec = Recorder(tmp_path / "b.rrd", None, "bus", coalesce_s=0)
    # An older stream without the channel column (the share links of an agent) ...
    legacy = ("src", "sent", "delivered", "dropped", "duplicated", "delay_median", "delay_p99",
              "delay_max")  # fmt: skip
    rows = [[1, 10, 9, 1, 0, 0.01, 0.02, 0.03], [2, 10, 10, 0, 0, 0.01, 0.01, 0.01]]
    rec.on_telemetry(synthetic("agent/0", "bus", 0, legacy, [20, 20], rows))
    # ... and today's: channel, src, dst, counts, delays (formation.telemetry.BUS_COLUMNS).
    assert tm.BUS_COLUMNS[:3] == ("channel", "src", "dst")
    rows = [
        [2, 1, 0, 10, 9, 1, 0, 0, 0, 0.01, 0.02, 0.03],
        [0, -1, 0, 5, 5, 0, 0, 0, 0, 0.0, 0.0, 0.0],
    ]
    rec.on_telemetry(synthetic("agent/0", "bus", 1, tm.BUS_COLUMNS, [40, 40], rows))
    commands = [
        [1, 0, -1, 7, 6, 1, 0, 0, 0, 0.0, 0.0, 0.0],
        [1, 2, -1, 7, 7, 0, 0, 0, 0, 0.0, 0.0, 0.0],
    ]
    rec.on_telemetry(synthetic("plant", "bus", 0, tm.BUS_COLUMNS, [40, 40], commands))
    rec.close()
    r = read_recording(tmp_path / "b.rrd")
    assert r.entity(Paths.bus_link(1, 0, "counts")).scalars().tolist() == [[10, 9, 1, 0]]
    assert r.entity(Paths.bus_link(2, 0, "delay")).scalars().shape == (1, 3)
    assert r.entity(Paths.bus_link(1, 0, "counts", "share")).scalars().tolist() == [[10, 9, 1, 0]]
    assert r.entity(Paths.bus_link("plant", 0, "counts", "sensor")).ticks.tolist() == [40]
    assert r.entity(Paths.bus_link(0, "plant", "counts", "command")).scalars().tolist() == [
        [7, 6, 1, 0]
    ]
    assert len(r.entity(Paths.bus_link(2, "plant", "delay", "command"))) == 1
    assert rec.router.layout.command_links and r.blueprints == 2  # a view for the plant's links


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
    ticks = read_recording(tmp_path / "c.rrd").entity(Paths.robot(1)).ticks
    assert ticks.tolist() == list(range(60))


def test_the_last_ticks_world_row_logs_what_is_held(tmp_path) -> None:
    """With the run's last tick known, the plant's world batch of it logs every held batch
    (as closing would), and what comes after goes out batch by batch: every row kept."""
    cols = ("x", "y", "psi", "theta", "fallen")
    rec = Recorder(tmp_path / "e.rrd", None, "e", coalesce_s=60, end_tick=29)
    for seq in range(3):
        ticks = np.arange(seq * 10, seq * 10 + 10)
        rec.on_telemetry(synthetic("plant", "robot/1", seq, cols, ticks, np.ones((10, 5))))
        world = synthetic("plant", "world", seq, tm.WORLD_COLUMNS, ticks, np.ones((10, 3)))
        assert rec.sends == 0
        rec.on_telemetry(world)
    assert rec.sends > 0 and not rec._held  # tick 29: both streams logged
    sends = rec.sends
    rec.on_telemetry(synthetic("plant", "robot/1", 3, cols, np.arange(30, 32), np.ones((2, 5))))
    assert rec.sends > sends and not rec._held  # after the end, not held
    rec.close()
    r = read_recording(tmp_path / "e.rrd")
    assert r.entity(Paths.robot(1)).ticks.tolist() == list(range(32))
    assert len(r.entity(Paths.MIN_CLEARANCE).ticks) == 30


def test_on_telemetry_from_several_threads(recorded: Recorded, tmp_path) -> None:
    result = recorded.result
    rec = Recorder.for_scenario(tmp_path / "t.rrd", recorded.scenario, "threads")
    parts = [recorded.tee[k::4] for k in range(4)]
    threads = [threading.Thread(target=lambda p=p: [rec.on_telemetry(m) for m in p]) for p in parts]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    rec.close()
    assert RecordingStatus.from_counts(result.extra["telemetry_sent"], rec.counts()).complete
    r = read_recording(tmp_path / "t.rrd")
    assert np.array_equal(r.entity(Paths.robot(2)).ticks, np.arange(result.ticks))
    # the team error does not depend on the order the batches came in
    h = result.history.arrays()
    team = r.entity(Paths.TEAM_ERROR).scalars()[:, 0]
    assert np.allclose(team, team_error(h["errors"]), equal_nan=True)


def test_view_without_display_only_records(tmp_path, monkeypatch, capsys) -> None:
    from dashboards.viewer import viewer_listening

    if viewer_listening():
        pytest.skip("a Rerun viewer is listening on this machine")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    sc = short_run(1.0)
    rec = Recorder.for_scenario(tmp_path / "v.rrd", sc, "view", view=True)
    assert not rec.viewing
    run_inprocess(sc, 0, telemetry=rec.on_telemetry)
    rec.close()
    assert "not viewing live" in capsys.readouterr().err
    assert len(read_recording(tmp_path / "v.rrd").entity(Paths.robot(0))) == sc.ticks


def test_event_levels_and_markers_name_kinds_the_runtime_emits() -> None:
    """A level or marker keyed by a kind no event has never applies (it once named
    "contact", "stall" and "firmware", which are not event kinds)."""
    from dashboards.routes import EVENT_LEVELS, MARKERS
    from formation.telemetry import EVENT_KINDS

    assert set(EVENT_LEVELS) <= set(EVENT_KINDS)
    assert set(MARKERS) <= set(EVENT_KINDS)


def test_coalescing_does_not_change_what_is_recorded(recorded: Recorded, tmp_path) -> None:
    """One call per batch, or batches coalesced by rows only (a file's child): every entity
    holds the same rows, the trail too (a row at the end of each batch either way)."""
    paths = []
    for name, coalesce in (("each", 0.0), ("rows", float("inf"))):
        rec = Recorder.for_scenario(tmp_path / f"{name}.rrd", recorded.scenario, "same",
                                    coalesce_s=coalesce)  # fmt: skip
        for msg in recorded.tee:
            rec.on_telemetry(msg)
        rec.close()
        paths.append(tmp_path / f"{name}.rrd")
    a, b = (read_recording(p) for p in paths)
    assert set(a.entities) == set(b.entities)
    for name, entity in a.entities.items():
        if entity.table is not None:  # rows as text: NaN (a gap) equal to NaN
            other = b.entities[name].table
            assert other is not None and rows(entity.table) == rows(other), name
    trail = a.entity(Paths.trail(0))
    plant = sum(1 for m in recorded.tee if m.source == "plant" and m.stream == "robot/0")
    assert len(trail) == plant  # one row per batch of the plant's robot/0 stream


def rows(table) -> list[str]:
    return sorted(repr(row) for row in table.to_pylist())


def test_the_maps_target_is_the_teams_where_the_agents_delays_differ(tmp_path) -> None:
    """With the target waiting for the team (agents/pace.py), agents hold different delays D
    while a partition of their shares lasts and until they catch up: the map's target is
    c(t - D) with the largest D, as the history measures, not whichever agent came first."""
    sc = load("paper", {"scenario.duration_s": 12.0, "target.pace_lag_m": [0.5, 2.0],
                        "faults.partitions": [{"links": "all", "channels": ["share"],
                                               "start_s": 0.0, "end_s": 6.0}]})  # fmt: skip
    path = tmp_path / "run.rrd"
    recorder = Recorder.for_scenario(path, sc, "test-pace")
    tee: list[Telemetry] = []

    def sink(msg: Telemetry) -> None:
        tee.append(msg)
        recorder.on_telemetry(msg)

    result = run_inprocess(sc, 0, telemetry=sink)
    recorder.close()
    h = result.history.arrays()
    target = read_recording(path).entity(Paths.TARGET)
    assert len(target) == len(h["t"])
    assert np.allclose(target.times, h["t"]) and np.allclose(target.vec2(), h["target"], atol=1e-5)
    # the agents' delays did differ at some tick (else this would test nothing)
    col = tm.PROTOCOL_COLUMNS.index("behind_s")
    by_tick: dict[int, set[float]] = {}
    for m in tee:
        if m.stream == "protocol":
            for tick, d in zip(m.ticks.tolist(), m.values[:, col].tolist()):
                by_tick.setdefault(tick, set()).add(round(d, 6))
    assert max(len(ds) for ds in by_tick.values()) > 1
