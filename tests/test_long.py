"""The checks of the issues on the full paper scenario (90 s) as processes. Long: run with
``python -m pytest -m long`` (about a minute each on 2 cores)."""

import pytest

from formation import summary as summary_mod
from formation.inprocess import run_inprocess
from formation.launcher import LaunchOptions, run_processes, scenario_args
from formation.scenario import load

pytestmark = pytest.mark.long


def test_full_paper_lockstep_equals_inprocess():
    sc = load("paper")
    result = run_processes(sc, LaunchOptions(scenario_args(sc), 0))
    ref = run_inprocess(sc, 0)
    assert summary_mod.state_digest(result.final_states) == summary_mod.state_digest(
        ref.final_states
    )
    s = summary_mod.build(sc, result, "processes", 0)
    assert s["collisions"] == 0 and s["fallen"] == 0
    assert s["formation_error_m"]["final"] < 0.05


def test_full_paper_with_30_percent_loss_and_100_ms_delay():
    sc = load("paper", {"faults.loss": 0.3, "faults.delay_ms": 100.0})
    result = run_processes(sc, LaunchOptions(scenario_args(sc), 0))
    s = summary_mod.build(sc, result, "processes", 0)
    assert s["collisions"] == 0
    for name, link in s["bus"]["links"].items():
        if "plant" in name:
            continue
        assert link["dropped"] / link["sent"] == pytest.approx(0.3, abs=0.05), name
        assert link["median_s"] == pytest.approx(0.1, abs=1e-6)


def test_full_paper_with_a_crash_and_restart_as_processes():
    """The issue's check: a crash and restart of an agent, 0 falls, final error < 0.05 m."""
    sc = load("paper", {"faults.crashes": [{"agent": 1, "at_s": 15.0, "down_s": 5.0}]})
    result = run_processes(sc, LaunchOptions(scenario_args(sc), 0))
    s = summary_mod.build(sc, result, "processes", 0)
    assert s["fallen"] == 0 and s["collisions"] == 0
    assert s["formation_error_m"]["final"] < 0.05
    assert summary_mod.state_digest(result.final_states) == summary_mod.state_digest(
        run_inprocess(sc, 0).final_states
    )


def test_a_team_of_eight_for_a_minute_reports_as_processes():
    """Its reports (samples, delays) are megabytes, more than one control message holds: they
    go in parts (bus.messages.control_parts). Before, the plant's was dropped and the run
    ended by the watchdog."""
    sc = load("paper", {"robots": [], "team.count": 8, "graph.kind": "distance",
                        "scenario.duration_s": 60.0})  # fmt: skip
    result = run_processes(sc, LaunchOptions(scenario_args(sc), 0))
    assert result.ticks == sc.ticks and result.extra["processes"]["bad_reports"] == []
    ref = run_inprocess(sc, 0)
    assert summary_mod.state_digest(result.final_states) == summary_mod.state_digest(
        ref.final_states
    )


def test_a_robot_boxed_in_a_dense_field_follows_a_route_as_processes_too(tmp_path):
    """experiments/probe_safety.py's r1_29_dense_n8 (8 robots, a staggered field of narrow
    gaps): a robot boxed in a pocket follows a grid route from t = 82.1 s (agents/route.py,
    scipy imported in the agent process when first needed), and lock-step processes give
    the in-process run bit for bit. (The case was five_dense_h200_v1.5 until rounds 12-14 of
    docs/safety.md changed how that team meets its field, then r2_02_dense_n8 until round
    16: nobody follows a route there now.)"""
    from bus.messages import Telemetry
    from experiments.probe_safety import random_cases, toml
    from formation import telemetry as tm

    case = random_cases(30, 1)[29]
    assert case.name == "r1_29_dense_n8"
    path = tmp_path / "dense.toml"
    path.write_text(toml(case, "lqr", 0))
    sc = load(path, {"scenario.duration_s": 83.0})
    rows: list[Telemetry] = []
    ref = run_inprocess(sc, 0, telemetry=rows.append)
    col = tm.PROTOCOL_COLUMNS.index("navigation")
    modes = {int(v) for m in rows if m.stream == "protocol" for v in m.values[:, col]}
    assert tm.NAVIGATION_MODES.index("route") in modes
    result = run_processes(sc, LaunchOptions(scenario_args(sc), 0))
    assert summary_mod.state_digest(result.final_states) == summary_mod.state_digest(
        ref.final_states
    )


def test_two_robots_stopped_abreast_in_a_gap_one_gives_way(tmp_path):
    """experiments/probe_safety.py's r16_08_dense_n8 (8 robots, a staggered field of 1.8 m
    gaps, LQR): robots 0 and 2 stand abreast in one gap from t = 38 s, each pushing into the
    other's way round its disc. Only robot 0 sees the standoff (robot 2's command points
    past it), and robot 0 has the lower id: round 16's fallback makes it give way after
    2 hold_s (docs/safety.md). Without the give-way rule (``standoff = "none"``) both stand
    there from 45 s to the end; with it robot 0 gives way at 40.45 s and both are moving on
    at 45-60 s. (The case was r2_23_dense_n8, then r2_02_dense_n8 with a target that keeps
    the path's time, until round 16 unjammed that one.)"""
    import numpy as np

    from experiments.probe_safety import random_cases, toml

    case = random_cases(30, 16)[8]
    assert case.name == "r16_08_dense_n8"
    path = tmp_path / "gap.toml"
    path.write_text(toml(case, "lqr", 0))
    speeds = {}
    pair = [0, 2]
    for standoff in ("none", "give_way"):
        sc = load(path, {"scenario.duration_s": 60.0, "protocol.standoff": standoff})
        result = run_inprocess(sc, 0)
        h = result.history.arrays()
        late = h["t"] >= 45.0
        travelled = np.linalg.norm(h["positions"][late][-1] - h["positions"][late][0], axis=-1)
        speeds[standoff] = travelled[pair] / (h["t"][-1] - 45.0)
        summary = summary_mod.build(sc, result, "inprocess", 0)
        assert summary["collisions"] == 0
        gave = {e["robot"] for e in summary["safety_filter"]["gave_way"]}
        assert gave == (set() if standoff == "none" else {0})
    assert (speeds["none"] < 0.05).all(), speeds
    assert (speeds["give_way"] > 0.3).all(), speeds
