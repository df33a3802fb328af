"""Safe motion end to end, in process: the plant stops robots at surfaces, the filter keeps the
team off everything, the navigator gets it past a local minimum, and the scene kinds work.

Short scenes (the obstacle 12 m ahead, LQR motion control for speed; the shipped scenes in
scenarios/ are the long versions, measured in docs/safety.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from formation import compiled
from formation import summary as summary_mod
from formation.inprocess import run_inprocess
from formation.scenario import load

HEAD = """
[scenario]
duration_s = {duration}
[timing]
control_period_s = 0.005
physics_dt_s = 0.005
formation_period_s = 0.05
[[robots]]
initial_state = [0, 0, 0, 0, 0, 0]
position = [1.9, 0.7]
[[robots]]
initial_state = [0, 0, 0, 0, 0, 0]
position = [1.0, -1.5]
[[robots]]
initial_state = [0, 0, 0, 0, 0, 0]
position = [-2.8, 1.0]
[controller]
motion = "lqr"
"""
TARGET = "[target]\nspeed_m_s = 1.0\nheading = 0.0\n"


def run(tmp_path, body: str, duration: float = 40.0, **overrides):
    p = tmp_path / "scene.toml"
    p.write_text(HEAD.format(duration=duration) + body)
    sc = load(p, overrides or None)
    result = run_inprocess(sc, 0)
    return sc, summary_mod.build(sc, result, "inprocess", 0), result.history.arrays()


def worst_error_after(h: dict, t0: float) -> float:
    return float(np.nanmax(h["errors"][h["t"] >= t0]))


def test_a_wide_obstacle_head_on_is_passed_without_contact_and_the_team_re_forms(tmp_path):
    """The paper's fields hold the team in front of it (the slot right behind it: a local
    minimum); the navigator takes it round on one side, the filter keeps it off."""
    body = TARGET + "[[obstacles]]\ncenter = [14.0, 0.0]\nradius_m = 3.0\n"
    sc, s, h = run(tmp_path, body, 45.0)
    assert s["collisions"] == 0 and s["min_clearance_m"] > 0.05
    assert s["stalled_at_end"] == [] and s["fallen"] == 0
    assert (h["positions"][-1, :, 0] > 14.0 + 3.0).all()  # every robot is past it
    assert worst_error_after(h, 38.0) < 0.5  # and back in its slot


def test_without_the_safety_layer_the_plant_still_stops_robots_at_the_surface(tmp_path):
    """No u3, no filter, no navigator: the slot drives through the obstacle, the robots
    cannot: contacts are resolved by the plant and counted, never an overlap."""
    body = TARGET + "[[obstacles]]\ncenter = [12.0, 0.0]\nradius_m = 2.0\n"
    sc, s, h = run(tmp_path, body, 25.0, **{"protocol.safety": "none",
                                             "protocol.navigation": "none",
                                             "protocol.k_avoid": 0.0})  # fmt: skip
    assert s["collisions"] >= 1 and s["contacts"][0]["other_kind"] == "obstacle"
    assert s["contacts"][0]["approach_speed_m_s"] > 0.2
    assert s["min_clearance_obstacle_m"] > -1e-6  # nobody ever inside it
    pos = h["positions"][:, :, :]
    d = np.hypot(pos[..., 0] - 12.0, pos[..., 1]) - 2.5
    assert d.min() > -1e-6


def test_a_corridor_between_walls_is_passed_in_the_line(tmp_path):
    body = TARGET + (
        "[[walls]]\nstart = [10.0, 1.6]\nend = [22.0, 1.6]\n"
        "[[walls]]\nstart = [10.0, -1.6]\nend = [22.0, -1.6]\n"
    )
    sc, s, h = run(tmp_path, body, 45.0)
    assert s["collisions"] == 0 and s["min_clearance_m"] > 0.05
    # The walls are detected: the line until 3 s after the last robot stops seeing them
    # (about 31.7 s), then the triangle again, re-formed some 8 s later.
    assert [sw["to"] for sw in s["formation_switches"]][:2] == ["line", "triangle"]
    inside = (h["positions"][..., 0] > 11.0) & (h["positions"][..., 0] < 21.0)
    assert (np.abs(h["positions"][..., 1][inside]) < 1.6 - 0.1 - 0.5 + 1e-6).all()
    assert worst_error_after(h, 42.0) < 0.5


def test_an_obstacle_crossing_the_path_is_let_by(tmp_path):
    body = TARGET + (
        "[[obstacles]]\ncenter = [14.0, -8.0]\nradius_m = 1.0\nvelocity = [0.0, 0.7]\n"
    )
    sc, s, h = run(tmp_path, body, 40.0)
    assert s["collisions"] == 0 and s["min_clearance_m"] > 0.05
    assert worst_error_after(h, 37.0) < 0.5


def test_the_team_follows_a_turning_path_of_waypoints_in_formation(tmp_path):
    body = (
        "[target]\nwaypoints = [[15.0, 0.0], [15.0, 15.0]]\nspeeds_m_s = [1.0, 0.8]\n"
        "corner_radius_m = 5.0\n"
    )
    sc, s, h = run(tmp_path, body, 45.0)
    assert s["collisions"] == 0 and s["formation_switches"] == []
    assert s["formation_error_m"]["final"] < 0.1  # at the end, in the triangle, turned north
    slots = h["slots"][-1] - h["target"][-1]
    heading = sc.agents[0].target.frame(45.0)[0]
    assert heading == pytest.approx(math.pi / 2)
    apex = slots[np.argmax(slots[:, 1])]  # the wedge's apex leads: it points north now
    assert abs(apex[0]) < 0.5


# -- cases of experiments/probe_safety.py (fields the other tests do not contain) -----------------
def run_probe(tmp_path, name: str, **overrides):
    from experiments.probe_safety import cases, toml

    case = {c.name: c for c in cases()}[name]
    p = tmp_path / f"{name}.toml"
    p.write_text(toml(case, "lqr", 0))
    sc = load(p, overrides or None)
    result = run_inprocess(sc, 0)
    s = summary_mod.build(sc, result, "inprocess", 0)
    from experiments.scenes import row

    return s, row(name, sc, s, result.history.arrays(), 0.0)


def test_the_probes_set_reaches_every_case_and_a_wrong_key_is_one_line(capsys):
    from experiments.probe_safety import cases, main, scenario

    case = cases()[0]
    sc = scenario(case, "lqr", 0, {"protocol.cbf.lag_s": 0.8})
    assert sc.agents[0].protocol.safety_params.lag == 0.8
    assert scenario(case, "lqr", 0, {}).agents[0].protocol.safety_params.lag == 0.65
    assert main(["--set", "protocol.bogus=1", case.name]) == 2
    err = capsys.readouterr().err.strip()
    assert "protocol.bogus: unknown key" in err and "\n" not in err


def test_the_probe_runs_a_case_that_ends_before_its_window_again_longer_unless_told_not_to():
    import dataclasses
    import math

    from experiments.probe_safety import cases, inconclusive, run_case

    case = dataclasses.replace({c.name: c for c in cases()}["head_r1"], duration=20.0)
    short = run_case((case, "lqr", 0, False, {}, False))
    assert short["duration_s"] == 20.0 and inconclusive(short)  # still in front of the disc
    longer = run_case((case, "lqr", 0, False, {}, True))
    assert longer["duration_s"] > longer["last_obstacle_s"] + 15.0
    assert not inconclusive(longer) and longer["worst_after_15s_m"] < 0.5
    assert math.isnan(short["worst_after_15s_m"])


@pytest.mark.skipif(
    compiled.running_compiled(),
    reason="the trace wraps RobotAgent.step: a compiled class cannot be wrapped",
)
def test_the_probes_trace_prints_one_robots_chain_and_unwraps_the_agent(tmp_path):
    import io

    from agents.agent import RobotAgent
    from experiments.probe_safety import traced

    step, out = RobotAgent.step, io.StringIO()
    with traced(1, 0.05, 0.15, out):
        run(tmp_path, TARGET, 0.3)
    lines = out.getvalue().splitlines()
    assert [line.split()[0] for line in lines] == ["t=", "t=", "t="]  # 0.05, 0.10, 0.15 s
    assert "p_dot=" in lines[0] and "along psi" in lines[0]
    assert RobotAgent.step is step


def test_the_traces_rows_name_each_barriers_object_and_whether_it_is_hard():
    import numpy as np

    from agents.safety import OBSTACLE, ROBOT, SafetyFilter
    from experiments.probe_safety import _rows_along

    # A disc behind, a robot closing ahead that takes its share: (x, y, r, vx, vy, kind, id, s)
    objs = [
        (-1.15, 0.0, 0.5, 0.0, 0.0, OBSTACLE, 4, 1.0),
        (1.3, 0.0, 0.5, -1.5, 0.0, ROBOT, 2, 0.5),
    ]
    res = SafetyFilter(0.5).filter(np.zeros(2), np.zeros(2), np.array([0.5, 0.0]), objs)
    disc, robot = _rows_along(res, objs, 0.0).split("; ")
    assert disc.startswith("O4h a=-1.00") and ">= -0.05" in disc  # may back 0.05 m/s at most
    assert robot.startswith("R2s a=+1.00") and "<= -0.90" in robot
    assert _rows_along(res, objs, math.pi / 2).split("; ")[0].endswith("any")  # across: free


@pytest.mark.long
def test_a_jittered_field_with_gaps_of_1_5_m_is_passed_and_the_team_re_forms(tmp_path):
    """Five staggered columns of 0.6 m discs, gaps 1.4-1.6 m (1.2 m needed): through it."""
    s, r = run_probe(tmp_path, "dense_gap15_j")
    assert s["collisions"] == 0 and s["stalled_at_end"] == [] and s["fallen"] == 0
    assert r["worst_after_15s_m"] < 0.5


@pytest.mark.long
def test_a_fast_head_on_approach_from_120_degrees_is_passed(tmp_path):
    """1.5 m/s at 120 degrees onto a 2 m obstacle: the stopping distance is most of the
    sensing range, the filter must still keep the team off it."""
    s, r = run_probe(tmp_path, "head_r2_h120_v1.5")
    assert s["collisions"] == 0 and s["stalled_at_end"] == [] and s["fallen"] == 0
    assert s["min_clearance_m"] > 0.05 and r["worst_after_15s_m"] < 0.5


@pytest.mark.long
def test_a_robot_backing_along_an_offset_disc_turns_round_without_touching_it(tmp_path):
    """offset_h120_v1.5: robot 0 backs up along a disc's edge and must turn round to face
    V; turned the short way at its speed, its backing swung into the disc (a contact at
    0.24 m/s without the turn plan, docs/safety.md round 4); the turn plan picks the way
    round. Since rounds 8-9 (the turn window, a turn round rolled out with the whole lag)
    the run without the plan has no contact either: the key still changes the run."""
    s, r = run_probe(tmp_path, "offset_h120_v1.5")
    assert s["collisions"] == 0 and s["stalled_at_end"] == [] and s["fallen"] == 0
    assert s["min_clearance_m"] > 0.1 and r["worst_after_15s_m"] < 0.5
    s_off, _ = run_probe(tmp_path, "offset_h120_v1.5", **{"protocol.turn_plan": "none"})
    assert s_off["collisions"] == 0
    assert s_off["min_clearance_m"] != s["min_clearance_m"]  # the key acts


TEAM8 = """
[scenario]
duration_s = 40.0
[timing]
control_period_s = 0.005
physics_dt_s = 0.005
formation_period_s = 0.05
[team]
count = 8
layout = "grid"
spacing_m = 2.4
center = [-4.0, 0.0]
[controller]
motion = "lqr"
[formations.triangle]
shape = "wedge"
spacing_m = 3.0
[formations.line]
shape = "line"
spacing_m = 3.0
[target]
speed_m_s = 1.0
heading = 0.0
[[obstacles]]
center = [16.0, 0.3]
radius_m = 2.0
"""


def test_a_team_of_eight_keeps_its_wedge_round_an_obstacle_and_re_forms(tmp_path):
    """[switching] avoid = "auto" (the default) keeps a team larger than the paper's three in
    its formation: no 21 m reshuffle into a line at the obstacle (docs/model.md)."""
    p = tmp_path / "eight.toml"
    p.write_text(TEAM8)
    sc = load(p)
    result = run_inprocess(sc, 0)
    s, h = summary_mod.build(sc, result, "inprocess", 0), result.history.arrays()
    assert (h["formations"] == 0).all() and s["formation_switches"] == []
    assert s["collisions"] == 0 and s["stalled_at_end"] == [] and s["fallen"] == 0
    assert (h["positions"][-1, :, 0] > 16.0 + 2.0).all()  # every robot is past it
    assert worst_error_after(h, 35.0) < 0.5


def test_the_probes_random_scenes_are_drawn_by_family_and_all_passable(capsys, tmp_path):
    """experiments/probe_safety.py --random: the families in turn, the same scenes for a seed,
    other scenes for another, every field's gaps at least 1.25 m (a robot with the filter's
    margin needs 1.2 m), and each scene a scenario that loads."""
    from experiments import probe_safety as ps

    drawn = ps.random_cases(9, 3)
    assert [c.name.split("_")[2] for c in drawn] == list(ps.FAMILIES) * 3
    assert drawn == ps.random_cases(9, 3) and drawn != ps.random_cases(9, 4)
    for case in drawn:
        discs = np.array(case.obstacles)
        d = np.hypot(*(discs[:, None, :2] - discs[None, :, :2]).transpose(2, 0, 1))
        gaps = d - discs[:, None, 2] - discs[None, :, 2] + np.eye(len(discs)) * 99
        if "_dense_" in case.name:
            assert gaps.min() >= 1.25 - 1e-6, case.name
        assert case.n in (3, 5, 8) and 0.8 <= case.speed <= 1.5
    assert ps.main(["--random", "9", "--random-seed", "3", "--print-toml", drawn[2].name]) == 0
    p = tmp_path / "drawn.toml"
    p.write_text(capsys.readouterr().out)
    assert load(p).n_agents == drawn[2].n
    # --team N: the same scenes with N robots each; refused without --random
    four = ps.random_cases(9, 3, team=4)
    assert [c.n for c in four] == [4] * 9
    assert [c.obstacles for c in four] == [c.obstacles for c in drawn]
    assert ps.main(["--team", "4", "--print-toml", drawn[2].name]) == 2
    assert "--team: needs --random" in capsys.readouterr().err


def test_the_probe_writes_its_rows_as_json(capsys, tmp_path):
    """--json PATH: the rows of the table, one per case (every figure of docs/safety.md's
    probe tables came through it)."""
    import json

    from experiments import probe_safety as ps

    out = tmp_path / "rows.json"
    args = ["head_r1", "u_walls", "--set", "scenario.duration_s=1.5", "--json", str(out)]
    assert ps.main(args) == 0
    rows = json.loads(out.read_text())
    assert [r["scene"] for r in rows] == ["head_r1", "u_walls"]
    assert all(r["collisions"] == 0 and r["robots"] == 3 for r in rows)
    assert "| head_r1 | 3 | 0 |" in capsys.readouterr().out  # the table says the same
