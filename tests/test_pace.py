"""The target's pace (agents/pace.py): it waits for a team that lags behind it."""

import math

import numpy as np
import pytest

from agents.agent import RobotAgent
from agents.pace import PaceParams, Schedule, along_path_lag, merged_delay, pace
from bus.messages import NeighbourShare, RunBounds, SensorReading, decode, encode, validate
from formation.inprocess import run_inprocess
from formation.scenario import ScenarioError, load

ALL = frozenset({0, 1, 2})


def test_pace_is_one_up_to_the_slow_lag_zero_from_the_stop_lag_linear_between():
    p = PaceParams(4.0, 8.0)
    assert [pace(lag, p) for lag in (0.0, 4.0, 5.0, 6.0, 8.0, 20.0)] == [1, 1, 0.75, 0.5, 0, 0]


def test_the_target_is_never_faster_than_lets_a_robot_at_its_speed_limit_close_the_lag():
    p = PaceParams(4.0, 20.0, catch_up_s=5.0)
    # a 1.5 m/s path for robots of 2 m/s: v_path pace <= 2 - lag / 5 s
    got = [pace(lag, p, 1.5, 2.0) for lag in (0.0, 2.5, 3.0, 5.0, 10.0, 12.0)]
    assert got == pytest.approx([1.0, 1.0, 1.4 / 1.5, 1.0 / 1.5, 0.0, 0.0])
    # the paper's 1 m/s path: the cap binds only above 5 m, where the lags' ramp is lower
    assert [pace(lag, p, 1.0, 2.0) for lag in (3.7, 5.0)] == [1.0, pytest.approx(15 / 16)]
    # a path faster than the robots: the target slows to what they can drive
    assert pace(0.0, p, 4.0, 2.0) == pytest.approx(0.5)
    # off (0), or without a path speed: the lags' ramp alone
    off = PaceParams(4.0, 20.0, catch_up_s=0.0)
    assert [pace(lag, off, 1.5, 2.0) for lag in (3.0, 5.0)] == [1.0, pytest.approx(15 / 16)]
    assert pace(5.0, p) == pytest.approx(15 / 16)
    with pytest.raises(ValueError, match="catch_up_s"):
        PaceParams(4.0, 20.0, catch_up_s=-1.0)


def test_the_lag_is_measured_along_the_paths_heading_and_never_negative():
    h = math.radians(45.0)
    ahead = (math.cos(h) * 3, math.sin(h) * 3)
    assert along_path_lag((0.0, 0.0), ahead, h) == pytest.approx(3.0)  # slot 3 m ahead
    assert along_path_lag(ahead, (0.0, 0.0), h) == 0.0  # the robot ahead of its slot
    assert along_path_lag((0.0, 0.0), (-2.0, 2.0), h) == pytest.approx(0.0, abs=1e-12)  # beside


def test_the_merged_delay_is_the_largest_known():
    assert merged_delay(1.0, [0.5, 2.5, 2.0]) == 2.5
    assert merged_delay(3.0, []) == 3.0


def test_lags_that_do_not_rise_are_refused():
    with pytest.raises(ValueError, match="slow < stop"):
        PaceParams(5.0, 5.0)


def reading(tick, t, pos):
    return SensorReading(tick, t, 0, False, (*pos, 0.0, 0.0, 0.0, 0.0, math.pi / 4, 0.0), ())


def test_an_agent_far_behind_its_slot_holds_the_target_and_one_near_it_does_not():
    far = RobotAgent(load("paper", {"target.start": [20.0, 20.0]}).agents[0])
    near = RobotAgent(load("paper").agents[0])
    every, Ts = far.cfg.formation_every, far.cfg.control_period
    alone = frozenset({0})  # a team of one: it knows every member, so its lag counts
    for k in range(0, 10 * every, every):
        far.step(k, k * Ts, reading(k, k * Ts, (0.0, 0.0)), alone)
        near.step(k, k * Ts, reading(k, k * Ts, (1.9, 0.7)), ALL)
    # 28 m behind: stopped from the start
    assert far.schedule.behind == pytest.approx(9 * every * Ts)
    assert near.schedule.behind == 0.0
    assert far.schedule.time(0.5) == pytest.approx(0.5 - far.schedule.behind)
    # the target it tracks is the path at t - D, moving at the team's pace (held: still)
    t_now = 9 * every * Ts
    x, y, _, _ = far.cfg.target.at(far.schedule.time(t_now))
    assert far.telemetry.target == (x, y, 0.0, 0.0)
    assert near.telemetry.target == near.cfg.target.at(t_now)
    # Its share says so. A neighbour, in step with the team since the start, hears a D
    # 0.5 s larger than its own: its target stands until it has caught up, never going back.
    _, share = far.step(10 * every, 10 * every * Ts, reading(10 * every, 0.5, (0.0, 0.0)), alone)
    assert share is not None and share.behind == far.schedule.behind
    near.receive(share._replace(agent_id=1))
    rates, speeds = [], []
    for k in range(10 * every, 20 * every, every):  # 10 protocol ticks: 0.5 s
        near.step(k, k * Ts, reading(k, k * Ts, (1.9, 0.7)), ALL)
        rates.append(near.schedule.rate)
        speeds.append(math.hypot(*near.telemetry.target[2:]))
    assert max(rates) < 1e-9 and max(speeds) < 1e-9
    assert near.schedule.behind == pytest.approx(share.behind)  # caught up


def test_the_share_carries_the_delay_and_a_bad_one_is_refused():
    s = NeighbourShare(10, 2.0, 1, (0.0, 0.0), (0.0, 0.0), False, 0, False, behind=1.25)
    got = decode(encode(s))
    assert isinstance(got, NeighbourShare) and got.behind == 1.25
    validate(got, RunBounds(3, 100))
    for bad in (-0.5, 2.5):  # negative, or more than the sender's time
        with pytest.raises(ValueError, match="schedule delay"):
            validate(decode(encode(s._replace(behind=bad))), RunBounds(3, 100))
    with pytest.raises(ValueError, match="non-finite"):
        decode(encode(s._replace(behind=math.nan)))


def test_pace_keys_are_read_and_their_mistakes_refused():
    sc = load("paper", {"target.pace_lag_m": [2.0, 6.0]})
    assert sc.agents[0].pace == PaceParams(2.0, 6.0)
    assert load("paper", {"target.pace": "fixed"}).agents[0].pace is None
    with pytest.raises(ScenarioError, match=r"target.pace_lag_m.*no effect"):
        load("paper", {"target.pace": "fixed", "target.pace_lag_m": [2.0, 6.0]})
    with pytest.raises(ScenarioError, match=r"target.pace_lag_m.*slow < stop"):
        load("paper", {"target.pace_lag_m": [6.0, 2.0]})
    with pytest.raises(ScenarioError, match=r"target.pace"):
        load("paper", {"target.pace": "wait"})
    assert load("paper").agents[0].pace.catch_up_s == 5.0
    assert load("paper", {"target.pace_catch_up_s": 0.0}).agents[0].pace.catch_up_s == 0.0
    with pytest.raises(ScenarioError, match=r"target.pace_catch_up_s"):
        load("paper", {"target.pace_catch_up_s": -2.0})
    with pytest.raises(ScenarioError, match=r"target.pace_catch_up_s.*no effect"):
        load("paper", {"target.pace": "fixed", "target.pace_catch_up_s": 5.0})


def field(pace_mode: str, **more):
    """A staggered field (4 columns, discs of 0.89 m, 1.86 m gaps: a robot passes with
    0.33 m to spare each side) across the path of a target at 1.43 m/s, the paper's team
    and switching: the field holds a robot to a third of the target's speed for 25 s (95 s:
    the team that waits leaves it at 74 s, at 61 s before round 16's heading rule of
    docs/safety.md, a robot backing as its barriers ask)."""
    pitch, r = 3.64, 0.89
    dx = pitch * math.sqrt(0.75)
    discs = [{"center": [24.0 + c * dx, (i - 1.5) * pitch + (pitch / 2 if c % 2 else 0.0)],
              "radius_m": r} for c in range(4) for i in range(4 - c % 2)]  # fmt: skip
    over = {"scenario.duration_s": 95.0, "obstacles": discs, "target.pace": pace_mode,
            "target.heading": 0.0, "target.speed_m_s": 1.43,
            "robots": [{"initial_state": [0, 0, 0, 0, 0, 0], "position": p}
                       for p in ([1.9, 0.7], [1.0, -1.5], [-2.8, 1.0])]}  # fmt: skip
    result = run_inprocess(load("paper", {**over, **more}), 0)
    back = [s.t for s in result.switches[0] if s.to_formation == 0]  # to the triangle
    return result.history.arrays(), back[-1] - 3.0  # the last detection: 3 s before


def test_the_target_waits_for_a_team_a_dense_field_slows_and_it_re_forms_in_time():
    (team, last_team), (fixed, last_fixed) = field("team"), field("fixed")
    t = team["t"]
    assert fixed["behind"].max() == 0.0
    assert team["behind"][-1] > 5.0  # it waited
    # the target the error is measured against is the path at t - D (agents/pace.py)
    tau = np.maximum(t - team["behind"], 0.0)
    assert np.allclose(team["target"], np.stack([1.43 * tau, 0 * tau], axis=1), atol=1e-9)
    # 15 s after the last obstacle (issue 9's check) the team is 4 times closer to its
    # slots, and at the end every robot is within 0.5 m of its slot; keeping time, it is not
    assert last_team + 15.0 < t[-1] and last_fixed + 15.0 < t[-1]
    worst_team = np.nanmax(team["errors"][t >= last_team + 15.0])
    assert worst_team < 0.25 * np.nanmax(fixed["errors"][t >= last_fixed + 15.0])
    # issue 9's check itself (0.15 m; 1.2 m without pace_catch_up_s: the 1.43 m/s target ran
    # on at full speed with robots 4 m behind, closing at 0.57 m/s)
    assert worst_team < 0.5
    uncapped, last_uncapped = field("team", **{"target.pace_catch_up_s": 0.0})
    assert last_uncapped + 15.0 < uncapped["t"][-1]
    assert np.nanmax(uncapped["errors"][uncapped["t"] >= last_uncapped + 15.0]) > 0.5
    assert np.nanmax(team["errors"][t >= t[-1] - 2.0]) < 0.5
    assert np.nanmax(fixed["errors"][t >= t[-1] - 2.0]) > 2.0


def test_a_larger_delay_heard_later_stops_the_target_and_never_sends_it_back():
    s = Schedule(PaceParams(), 0.05)
    s.merge(1.0, [])  # a brain started late (a restart) that heard nobody yet
    s.merge(1.05, [0.5])  # the first share: the team's D at once
    assert s.behind == 0.5
    for k in range(4):  # a partition heals: the other part waited 2 s longer
        s.merge(1.1 + 0.05 * k, [2.5])
        assert s.rate == 0.0  # its target stands, it does not jump back
    assert s.behind == pytest.approx(0.7)
    for k in range(36):
        s.merge(1.3 + 0.05 * k, [2.5])
    assert s.behind == pytest.approx(2.5) and s.time(10.0) == pytest.approx(7.5)
    s.merge(3.2, [2.5])
    assert s.rate == pytest.approx(1.0)  # caught up: the target moves on with the team


def test_from_the_runs_start_a_larger_delay_never_sends_the_target_back():
    """Shares lost at the start (a partition from t = 0): every D was 0 then, so the
    robot is synced from the start and a larger D heard later stops its target."""
    s = Schedule(PaceParams(), 0.05)
    s.merge(0.0, [])
    for k in range(1, 20):
        s.merge(0.05 * k, [])  # nobody heard
    s.merge(1.0, [0.9])
    assert s.behind == pytest.approx(0.05) and s.rate == 0.0


def test_no_delay_heard_or_kept_exceeds_the_time_and_a_target_held_at_its_start_stands():
    s = Schedule(PaceParams(), 0.05)
    s.merge(0.0, [])
    s.merge(0.05, [1e6])  # garbage, or rounding: capped at t
    assert s.behind == 0.05 and s.time(0.05) == 0.0
    assert s.rate == 0.0  # held at the path's start: no feed-forward runs on
    for k in range(2, 100_000):  # stopped since the start, for 5000 s of protocol ticks
        s.lagged(30.0)
        s.merge(k * 0.05, [])
    assert s.behind <= 99_999 * 0.05


def test_a_robot_out_of_reach_on_a_distance_graph_does_not_hold_back_its_own_target():
    """Robot 2 starts 17 m behind, beyond a 10 m graph radius: it hears nobody and knows of
    no one. Were its lag to count, its own target would stop and leave it behind for good
    (its D is nobody else's); it catches up as with a target that keeps time."""
    over = {"scenario.duration_s": 80.0, "obstacles": [], "graph.kind": "distance",
            "graph.radius_m": 10.0,
            "robots": [{"initial_state": [0, 0, 0, 0, 45, 0], "position": p}
                       for p in ([1.9, 0.7], [1.0, -1.5], [-12.0, -12.0])]}  # fmt: skip
    team = run_inprocess(load("paper", over), 0).history.arrays()
    fixed = run_inprocess(load("paper", {**over, "target.pace": "fixed"}), 0).history.arrays()
    assert np.nanmax(fixed["errors"][-20:]) < 0.5
    assert np.nanmax(team["errors"][-20:]) < 0.5
    assert team["behind"][-1] < 5.0  # it waited only once robot 2 was within reach
