"""One agent: formation switching timing, stale neighbours, membership, lost readings,
the target estimate of an uninformed robot."""

import math
import subprocess
import sys
from pathlib import Path

import pytest

from agents.agent import RobotAgent
from bus.messages import Detected, NeighbourShare, SensorReading
from formation.scenario import load

ALL = frozenset({0, 1, 2})


def agent(i=0, **overrides):
    return RobotAgent(load("paper", overrides or None).agents[i])


def reading(tick, t, pos=(0.0, 0.0), detections=None, agent_id=0):
    state = (*pos, 0.0, 0.0, 1.0, 0.0, math.pi / 4, 0.0)
    det = () if detections is None else tuple(tuple(float(v) for v in row) for row in detections)
    return SensorReading(tick, t, agent_id, False, state, det)


def share(tick, t, j, pos, detecting=False, target=(0.0, 0.0, 0.0, 0.0), informed=True):
    return NeighbourShare(tick, t, j, pos, (0.0, 0.0), detecting, 0, False, target, informed)


def step(a, tick, members=ALL, **kw):
    Ts = a.cfg.control_period
    return a.step(tick, tick * Ts, reading(tick, tick * Ts, **kw), members)


def test_switches_to_the_line_on_detection_and_back_after_3_s():
    a = agent()
    every = a.cfg.formation_every
    Ts = a.cfg.control_period
    obstacle = [[Detected.OBSTACLE, 3, 3.0, 1.0, 1.0]]
    tick = 0
    for _ in range(5):
        step(a, tick)
        tick += every
    assert a.formation == a.cfg.reference_formation
    step(a, tick, detections=obstacle)
    t_detect = tick * Ts
    assert a.formation == a.cfg.avoid_formation
    assert a.switches[-1].t == pytest.approx(t_detect)
    tick += every
    while tick * Ts < t_detect + 3.0 - 1e-9:
        step(a, tick)
        assert a.formation == a.cfg.avoid_formation, tick * Ts
        tick += every
    step(a, tick)
    assert a.formation == a.cfg.reference_formation
    assert a.switches[-1].t == pytest.approx(t_detect + 3.0, abs=a.cfg.control_period * every)


def test_a_neighbours_detection_also_switches_and_robots_do_not():
    a = agent()
    robot_only = [[Detected.ROBOT, 1, 2.0, 0.0, 0.5]]
    step(a, 0, detections=robot_only)
    assert a.formation == a.cfg.reference_formation  # robots with a brain are not obstacles
    a.receive(share(0, 0.0, 1, (1.0, 1.0), detecting=True))
    step(a, a.cfg.formation_every)
    assert a.formation == a.cfg.avoid_formation


def test_a_robot_without_a_brain_is_an_obstacle():
    a = agent()
    step(a, 0, detections=[[Detected.INERT_ROBOT, 1, 2.0, 0.0, 0.5]])
    assert a.formation == a.cfg.avoid_formation
    assert math.hypot(*a.telemetry.u3) > 0  # and it is avoided with the detection radius


def test_silent_and_non_member_neighbours_are_left_out_without_stalling():
    a = agent()
    every, Ts = a.cfg.formation_every, a.cfg.control_period
    a.receive(share(0, 0.0, 1, (-2.0, 0.0)))
    a.receive(share(0, 0.0, 2, (2.0, 0.0)))
    step(a, 0)
    assert a.telemetry.team == 3
    step(a, every, members=frozenset({0, 1}))  # robot 2 left the roster
    assert a.telemetry.team == 2
    late = int(2.0 / Ts) // every * every
    cmd, out = step(a, late)
    assert a.telemetry.team == 1  # 2 s without a share: left out, and the agent still commands
    assert all(math.isfinite(v) for v in cmd.torques) and out is not None


def test_older_shares_do_not_replace_newer_ones():
    a = agent()
    new = share(10, 0.5, 1, (1.0, 0.0))
    old = share(5, 0.25, 1, (9.0, 0.0))
    a.receive(new)
    a.receive(old)
    assert a.latest[1] is new


def test_without_any_reading_it_holds_and_shares_that_it_is_blind():
    a = agent()
    cmd, out = a.step(0, 0.0, None, ALL)
    assert cmd.hold and out is not None and out.blind
    b = agent(1)
    b.receive(out)
    assert 0 not in b.latest  # a blind share carries no position


def test_a_lost_reading_is_predicted_with_the_nominal_model():
    a = agent()
    Ts = a.cfg.control_period
    r0 = reading(0, 0.0)
    a.step(0, 0.0, r0, ALL)
    cmd, _ = a.step(1, Ts, r0, ALL)  # tick 1 without a reading of tick 1
    assert a.predicted_ticks == 1
    est = a.predictor.state
    # p_dot = 1 m/s along psi = 45 deg: the prediction moved the robot about Ts * 1 m/s.
    assert math.hypot(est[0], est[1]) == pytest.approx(Ts, rel=0.2)
    assert all(math.isfinite(v) for v in cmd.torques)


def test_a_reading_older_than_blind_hold_s_hands_the_robot_to_its_firmware():
    """Balancing on a prediction for long fells the robot: past ``blind_hold_s`` the agent
    holds (the firmware balances it) and shares that it is blind; the first recent reading
    starts the controller again from what it reads."""
    a = agent()
    Ts, limit, every = a.cfg.control_period, a.cfg.blind_hold, a.cfg.formation_every
    assert limit == round(0.2 / Ts)  # the default, 0.2 s
    for k in range(40):
        step(a, k)
    last = reading(39, 39 * Ts)
    assert a.X_ref[2] > 0.01  # its speed reference has ramped up
    cmd, _ = a.step(39 + limit, (39 + limit) * Ts, last, ALL)  # as old as allowed: predicted
    assert not cmd.hold and a.predictor.blind_ticks == 0
    late = ((39 + limit) // every + 1) * every  # a protocol tick past the limit
    cmd, out = a.step(late, late * Ts, last, ALL)
    assert cmd.hold and out is not None and out.blind and a.predictor.blind_ticks == 1
    cmd, _ = step(a, late + 1)
    # Started again from the reading: the speed reference from 0, one rate-limited step.
    assert not cmd.hold and 0.0 < a.X_ref[2] <= a.cfg.protocol.accel_max * Ts + 1e-12
    never = agent(**{"controller.blind_hold_s": "none"})
    never.step(0, 0.0, reading(0, 0.0), ALL)
    cmd, _ = never.step(late, late * Ts, reading(0, 0.0), ALL)
    assert not cmd.hold and never.predictor.blind_ticks == 0


class Told:
    """A motion controller that notes what it is told (``correct``) and otherwise is the
    one it wraps (a wrapper: a compiled controller's methods cannot be replaced)."""

    def __init__(self, inner, learnt):
        self.inner, self.learnt = inner, learnt

    def step(self, X, X_ref):
        return self.inner.step(X, X_ref)

    def correct(self, v, lag_s):
        self.learnt.append((v, lag_s))


def test_a_command_the_plant_applied_otherwise_is_learnt_by_the_controller():
    """The reading reports the torques applied over the last period (SensorReading.applied);
    only when they differ from the command sent then does the controller learn them."""
    a = agent()
    Ts = a.cfg.control_period
    learnt = []
    first, _ = a.step(0, 0.0, reading(0, 0.0), ALL)
    assert first.torques != (0.0, 0.0)
    a.controller = Told(a.controller, learnt)
    sent, _ = a.step(1, Ts, reading(1, Ts)._replace(applied=(0.0, 0.0)), ALL)
    assert learnt == [((0.0, 0.0), math.inf)] and a.overridden == 1  # none of its commands
    a.step(2, 2 * Ts, reading(2, 2 * Ts)._replace(applied=sent.torques), ALL)
    assert len(learnt) == 1  # applied as sent: nothing to learn
    a.step(4, 4 * Ts, reading(3, 3 * Ts)._replace(applied=(1.0, 1.0)), ALL)
    assert len(learnt) == 1  # a late reading reports an older period: not the last command
    a.step(5, 5 * Ts, reading(5, 5 * Ts)._replace(applied=(1.0, -1.0)), ALL)
    assert learnt[-1] == ((0.0, 2.0), math.inf) and a.overridden == 2  # v = (C_L + C_R, C_L - C_R)
    a.step(6, 6 * Ts, reading(6, 6 * Ts)._replace(applied=sent.torques), ALL)
    a_1, b_1 = sent.torques
    assert learnt[-1] == ((a_1 + b_1, a_1 - b_1), 4 * Ts)  # tick 1's command, held at tick 5


def test_readings_always_one_tick_late_are_each_taken_in():
    """A constant sensor delay of one control period: each tick's newest reading is the
    previous tick's. The prediction was compared with the tick it had reached, not the
    reading it started from, so no reading after the first was ever used: the agent ran
    open loop and every robot fell within a second."""
    a = agent()
    Ts = a.cfg.control_period
    for k in range(1, 40):
        late = reading(k - 1, (k - 1) * Ts, pos=(0.1 * k, 0.0))  # the robot moves 0.1 m a tick
        a.step(k, k * Ts, late, ALL)
        assert a.predictor.start == k - 1  # predicted from this reading, one period ahead
        assert a.predictor.state[0] == pytest.approx(0.1 * k, abs=0.01)


def test_a_scan_that_arrives_late_is_used_at_the_next_protocol_tick():
    """The plant scans on protocol ticks; with every reading one tick late the scan of tick
    0 arrives at tick 1, between protocol ticks. Only a protocol tick's own scan was used, so
    such a robot never saw an obstacle (no switch to the line, contacts in the paper's
    scenario with a 5 ms sensor delay)."""
    a = agent()
    Ts, every = a.cfg.control_period, a.cfg.formation_every
    obstacle = [[Detected.OBSTACLE, 3, 3.0, 1.0, 1.0]]
    a.step(0, 0.0, None, ALL)  # nothing has arrived yet
    for k in range(1, every + 1):  # the scan of tick 0 (with the obstacle) arrives at tick 1
        scan = obstacle if k - 1 == 0 else None
        a.step(k, k * Ts, reading(k - 1, (k - 1) * Ts, detections=scan), ALL)
    assert a.formation == a.cfg.avoid_formation  # seen at the protocol tick of tick 10
    assert a.switches[-1].t == pytest.approx(every * Ts)


def test_a_prediction_over_late_readings_applies_the_command_of_each_tick_it_steps():
    a = agent()
    a.step(0, 0.0, reading(0, 0.0), ALL)
    a.predictor.command(0, (2.0, 0.0))  # as if tick 0 had sent these, tick 1 others
    a.predictor.command(1, (-2.0, 0.0))
    a.predictor.at(2, reading(0, 0.0), last=(9.0, 9.0))
    other = agent()
    other.step(0, 0.0, reading(0, 0.0), ALL)
    other.predictor.command(0, (2.0, 0.0))
    other.predictor.command(1, (2.0, 0.0))
    other.predictor.at(2, reading(0, 0.0), last=(9.0, 9.0))
    assert a.predictor.state != other.predictor.state  # tick 1's own command, not tick 0's


def test_a_fallen_robots_late_readings_are_not_predicted_into_overflow():
    """100 ms sensor delay and a fall: predicting a lying robot with the balancing model
    diverged to inf within seconds, and the protocol then raised on the NaN position."""
    a = agent()
    Ts = a.cfg.control_period
    lying = (1.0, 2.0, 0.3, 1.4, -0.8, 0.0, 0.7, 0.0)  # tilted past the fall angle
    late = SensorReading(0, 0.0, 0, True, lying, ())
    for k in range(0, 4000, 1):  # 20 s on the one reading of tick 0
        cmd, _ = a.step(k, k * Ts, late, ALL)
        assert all(math.isfinite(v) for v in cmd.torques)
    assert a.predictor.state == list(lying)  # where it lies


def test_an_uninformed_robot_learns_the_target_from_its_neighbours():
    a = agent(1, **{"target.informed": [0]})
    assert not a.cfg.informed
    every, Ts = a.cfg.formation_every, a.cfg.control_period
    true = a.cfg.target
    for n in range(40):
        k = n * every
        t = k * Ts
        a.receive(share(k, t, 0, (0.0, 0.0), target=true.at(t), informed=True))
        a.step(k + every, (k + every) * Ts, reading(k + every, (k + every) * Ts, agent_id=1), ALL)
    t_end = 40 * every * Ts
    est, tr = a.telemetry.target, true.at(t_end)
    assert math.hypot(est[0] - tr[0], est[1] - tr[1]) < 0.05
    assert math.hypot(est[2] - tr[2], est[3] - tr[3]) < 0.01


def test_an_uninformed_robot_that_heard_nobody_holds_still():
    a = agent(1, **{"target.informed": [0]})
    step(a, 0, agent_id=1)
    assert a.telemetry.target == (0.0, 0.0, 0.0, 0.0)  # it forms around where it stands


# -- the safety layer wired in (agents/safe_motion.py, issue 9) --------------------------------
def moving_reading(tick, t, pos=(0.0, 0.0), speed=1.0, detections=(), agent_id=0, walls=()):
    state = (*pos, 0.0, 0.0, speed, 0.0, math.pi / 4, 0.0)
    det = tuple(tuple(float(v) for v in row) for row in detections)
    return SensorReading(tick, t, agent_id, False, state, det, (), walls)


def test_with_nothing_in_reach_the_command_is_eq9s_and_nothing_is_clipped():
    a = agent()
    a.step(0, 0.0, moving_reading(0, 0.0), frozenset({0}))
    assert a.V == a.telemetry.V_nom and a.telemetry.safety == "nominal"
    assert a.safe.rows == []  # no barrier: the control ticks clip nothing


def test_the_filter_cuts_a_command_that_heads_into_an_obstacle():
    a = agent(**{"protocol.k_avoid": 0.0})  # without u3 the paper's law drives straight at it
    obstacle = [(Detected.OBSTACLE, 0, 2.0, 2.0, 1.0)]  # 1.3 m ahead, closing at 1 m/s
    for k in range(3):  # two scans: the obstacle stands still
        tick = k * a.cfg.formation_every
        a.step(tick, tick * a.cfg.control_period, moving_reading(tick, 0.0, detections=obstacle),
               frozenset({0}))  # fmt: skip
    n = (math.sqrt(0.5), math.sqrt(0.5))  # towards the obstacle
    closing = a.V[0] * n[0] + a.V[1] * n[1]
    closing_nom = a.telemetry.V_nom[0] * n[0] + a.telemetry.V_nom[1] * n[1]
    assert a.telemetry.safety == "filtered" and closing < closing_nom - 0.3
    assert a.safe.result.active_constraints == [(Detected.OBSTACLE, 0)]


def test_safety_and_navigation_none_leave_the_papers_law_alone():
    a = agent(**{"protocol.safety": "none", "protocol.navigation": "none"})
    obstacle = [(Detected.OBSTACLE, 0, 2.0, 2.0, 1.0)]
    a.step(0, 0.0, moving_reading(0, 0.0, detections=obstacle), frozenset({0}))
    assert not a.safe.on and a.V == a.telemetry.V_nom
    assert a.telemetry.safety == "off" and a.telemetry.navigation == "off"


def test_a_detour_is_shared_and_a_neighbour_hears_it():
    a = agent()
    every = a.cfg.formation_every
    ahead = [(Detected.OBSTACLE, 4, -8.0, -8.0, 3.0)]  # between the robot and its slot
    share_out = None
    for k in range(4):
        tick = k * every
        _, share_out = a.step(tick, tick * a.cfg.control_period,
                              moving_reading(tick, 0.0, (-12.0, -12.0), 0.0, ahead), ALL)  # fmt: skip
    kind, oid, side = share_out.detour
    assert (kind, oid) == (Detected.OBSTACLE, 4) and side in (-1, 1)
    b = agent(1)
    b.receive(share_out)
    assert b._detours(share_out.t) == [share_out.detour]


def test_a_moving_obstacles_velocity_comes_from_two_scans():
    a = agent()
    objs = a.safe.objects(0.0, (0.0, 0.0), [(0, 3, 5.0, 0.0, 1.0)], [], True)
    assert objs[0][3:5] == (0.0, 0.0)  # first scan: assumed still
    objs = a.safe.objects(0.05, (0.0, 0.0), [(0, 3, 5.0, 0.03, 1.0)], [], True)
    assert objs[0][3:5] == pytest.approx((0.0, 0.6))


def test_robots_heard_of_enter_the_filter_with_half_the_barrier():
    a = agent()
    a.receive(NeighbourShare(0, 0.0, 1, (3.0, 0.0), (-0.5, 0.0), False, 0, False))
    heard = a._heard(0.0, a.known(), ALL)
    objs = a.safe.objects(0.0, (0.0, 0.0), [], heard, True)
    assert objs == [(3.0, 0.0, a.cfg.robot_radius, -0.5, 0.0, Detected.ROBOT, 1, 0.5)]
    seen_not_heard = a.safe.objects(0.0, (0.0, 0.0), [(Detected.ROBOT, 2, 0, 3.0, 0.5)], [], True)
    assert seen_not_heard[0][7] == 1.0  # a robot only seen takes the whole barrier


def test_a_robot_that_says_it_is_boxed_in_enters_the_filter_as_a_standing_obstacle():
    # Robot 1 flees at 0.8 m/s from robot 0, 0.3 m apart (surfaces); robot 0 follows at 0.8.
    def command(boxed, rule="obstacle"):
        a = agent(**{"protocol.cbf.boxed": rule})
        share = NeighbourShare(0, 0.0, 1, (1.3, 0.0), (0.8, 0.0), False, 0, False, boxed=boxed)
        a.receive(share)
        heard = a._heard(0.0, a.known(), ALL)
        objs = a.safe.objects(0.0, (0.0, 0.0), [], heard, True)
        return objs, a.safe.filter.filter((0.0, 0.0), (0.8, 0.0), (0.8, 0.0), objs, 0.0)

    objs, free = command(False)
    assert objs[0][3:] == (0.8, 0.0, Detected.ROBOT, 1, 0.5)  # counted on to move away
    assert free.mode == "nominal" and free.V == (0.8, 0.0)
    objs, held = command(True)
    assert objs[0][3:] == (0.0, 0.0, Detected.ROBOT, 1, 1.0)  # standing, the whole barrier
    assert held.V[0] < 0.0  # it must not close on a robot that cannot get out of the way
    assert command(True, "share")[1].V == (0.8, 0.0)  # the rule off: as any robot
    from formation.scenario.sections import ScenarioError

    with pytest.raises(ScenarioError, match="boxed: must be one of obstacle, share"):
        agent(**{"protocol.cbf.boxed": "maybe"})


def test_a_robot_pressed_between_two_others_says_it_is_boxed_in():
    def pressed(gap, speed):  # two robots closing from both sides, `gap` m from it
        a = agent()
        step(a, 0)
        assert a.safe.boxed is False
        for j, side in ((1, 1.0), (2, -1.0)):
            a.receive(NeighbourShare(1, 0.005, j, (side * (1.0 + gap + 0.005 * speed), 0.0),
                                     (-side * speed, 0.0), False, 0, False))  # fmt: skip
        _, share = a.step(10, 0.05, reading(10, 0.05), ALL)
        assert share.boxed == a.safe.boxed
        return a.safe.result.mode, a.safe.boxed

    assert pressed(0.25, 1.0) == ("robot_slack", True)  # no command keeps both barriers
    # Metres apart, closing fast: the barriers (stopping distances) cannot both hold either,
    # but that is an approach, not a jam.
    assert pressed(1.5, 1.5) == ("robot_slack", False)


def test_a_robot_pressed_against_a_disc_by_another_says_it_is_boxed_in():
    # Pressed against a disc it must not touch, it cannot take its half of the barrier with
    # the robot behind it (docs/safety.md round 15): its neighbours must take it whole.
    def pressed(gap, speed):  # robot 1 closing from +x, a disc's surface `gap` m behind
        a = agent()
        step(a, 0)
        r = a.cfg.robot_radius
        a.receive(NeighbourShare(1, 0.005, 1, (1.0 + gap + 0.005 * speed, 0.0),
                                 (-speed, 0.0), False, 0, False))  # fmt: skip
        disc = [(Detected.OBSTACLE, 7, -(r + gap + 0.5), 0.0, 0.5)]
        _, share = a.step(10, 0.05, reading(10, 0.05, detections=disc), ALL)
        assert share.boxed == a.safe.boxed
        return a.safe.result.mode, a.safe.boxed

    assert pressed(0.1, 1.0) == ("robot_slack", True)
    # Both 0.5 m off (surfaces), closing fast: no command keeps both, but nothing presses yet.
    assert pressed(0.5, 1.5) == ("robot_slack", False)


def test_the_formation_turns_with_a_path_of_waypoints():
    from dataclasses import replace

    from agents.target import TargetPath
    from model.trajectory import Motion

    motion = Motion.along([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]], 1.0, corner_radius=2.0)
    cfg = load("paper").agents[0]
    a = RobotAgent(replace(cfg, target=TargetPath((0.0, 0.0), (1.0, 0.0), motion)))
    path = a.cfg.target
    assert path.turns and path.at(5.0) == pytest.approx((5.0, 0.0, 1.0, 0.0))
    heading, rate = path.frame(9.0)  # on the corner arc: turning left at 1 m/s / 2 m
    assert rate == pytest.approx(0.5) and 0 < heading < math.pi / 2
    far = path.frame(30.0)
    assert far[0] == pytest.approx(math.pi / 2) and far[1] == 0.0
    pts0 = a._formation_points(3, 0.0)
    pts90 = a._formation_points(3, math.pi / 2)
    assert pts90[0] == pytest.approx((-pts0[0][1], pts0[0][0]))  # turned a quarter


# -- turning at speed near barriers (SafeMotion.choose_turn) -----------------------------------
def pocket(turn_plan="rollout"):
    """A robot at the origin facing +x at 0.6 m/s, a disc ahead (surface 0.85 m away) and
    one at +60 deg (0.3 m), told to go to 150 deg: the short (left) turn sweeps its speed
    across the disc at +60 deg, the long (right) one across nothing."""
    from agents.safe_motion import SafeMotion

    safe = SafeMotion(0, 0.5, navigation="none", turn_plan=turn_plan)
    discs = [(Detected.OBSTACLE, 0, 1.85, 0.0, 0.5), (Detected.OBSTACLE, 1, 0.65, 1.126, 0.5)]
    V = (0.6 * math.cos(2.618), 0.6 * math.sin(2.618))
    V = safe.plan(0.0, (0.0, 0.0), (0.6, 0.0), V, (-5.0, 3.0), (0.0, 0.0), discs, (), [], [],
                  True, 0.0)  # fmt: skip
    psi_to = math.atan2(V[1], V[0])
    return safe, V, psi_to


def test_a_turn_that_sweeps_the_speed_across_a_disc_goes_the_other_way_or_brakes_first():
    safe, V, psi_to = pocket()
    assert safe.rows and psi_to > 1.5  # the filter leaves V pointing back left
    choice = safe.choose_turn((0.0, 0.0), 0.0, 0.6, V, 0.0, psi_to)
    assert choice in ("other", "brake")
    asked = safe._rollout((0.0, 0.0), 0.0, 0.6, V, 0.0, psi_to, False)
    other = safe._rollout((0.0, 0.0), 0.0, 0.6, V, 0.0, psi_to - 2 * math.pi, False)
    brake = safe._rollout((0.0, 0.0), 0.0, 0.6, V, 0.0, psi_to, True)
    margin = safe.safety_params.margin
    assert asked < margin < max(other, brake)  # the short way would cut into the margin
    assert safe._rollout((0.0, 0.0), 0.0, 0.6, V, 0.0, *{"other": (psi_to - 2 * math.pi, False),
                         "brake": (psi_to, True)}[choice]) == max(other, brake)  # fmt: skip


def test_turning_round_while_backing_fast_is_planned_with_the_filters_whole_lag():
    # Backing at 0.6 m/s along V, a disc 0.3 m off its left side, told to face V: the short
    # way (clockwise) swings the backing velocity towards the disc while the robot brakes
    # late (traced: eight_dense_gap16, robot 4 at 35.55 s, the probe's last LQR contact).
    from agents.safe_motion import TURN_LAG, SafeMotion

    safe = SafeMotion(0, 0.5, navigation="none")
    discs = [(Detected.OBSTACLE, 0, -0.3, 1.3, 0.5)]
    V = safe.plan(0.0, (0.0, 0.0), (-0.6, 0.0), (-0.6, 0.0), (-5.0, 0.0), (0.0, 0.0), discs, (),
                  [], [], True, 0.0)  # fmt: skip
    psi_to = -math.pi  # faces V the short way
    assert safe.rows and V == pytest.approx((-0.6, 0.0))
    margin, lag = safe.safety_params.margin, safe.safety_params.lag

    def asked(reaction: float) -> float:
        return safe._rollout((0.0, 0.0), 0.0, -0.6, V, 0.0, psi_to, False, reaction)

    assert asked(lag) < margin <= asked(TURN_LAG)  # the short lag found the turn safe
    assert safe.choose_turn((0.0, 0.0), 0.0, -0.6, V, 0.0, psi_to) != "asked"
    # A smaller turn, or one from a crawl, keeps the short lag: the same clearance as before.
    assert safe.choose_turn((0.0, 0.0), 0.0, -0.15, V, 0.0, psi_to) == "asked"


def test_a_robot_pushed_back_along_its_heading_keeps_it_until_the_push_ends():
    """keeps_heading (round 16): a robot whose barriers leave it only speeds backwards along
    its heading (a robot or its own stopping distance closing in front), and which backs
    as they ask, keeps its heading whatever V asks, at any speed: turning would swing that
    retreat into what pushes it (traced: r16_07_offset_n3)."""
    from agents.safe_motion import SafeMotion, _interval, keeps_heading

    assert keeps_heading(-0.2, 1.0, -math.inf, -0.17)  # backing from a robot in front
    assert keeps_heading(-0.1, 1.0, -math.inf, -0.05)  # slower than BRAKE_SPEED too
    assert not keeps_heading(-0.1, 1.0, -math.inf, -0.17)  # slower than the push asks
    assert not keeps_heading(-0.1, 1.0, -1.0, 0.5)  # 0 is safe: free to turn
    # Pushed on from behind it may turn (measured: holding that too left teams of eight
    # 1-4 m from their slots 15 s after a field, docs/safety.md round 16).
    assert not keeps_heading(0.15, -0.5, 0.1, 1.0)
    # Brake first, as before: faster than BRAKE_SPEED and told to reverse or to slow to
    # less than half its speed; told 0.5 m/s at 0.6 m/s it turns.
    assert keeps_heading(0.6, -0.5, -1.0, 1.0) and keeps_heading(0.6, 0.2, -1.0, 1.0)
    assert not keeps_heading(0.6, 0.5, -1.0, 1.0)

    # Wired: robot 1 closes from in front at 0.8 m/s; robot 0, its heading 0, backs at
    # 0.6 m/s, and V asks it to turn round (back and to the left).
    safe = SafeMotion(0, 0.5, navigation="none")
    robots = [(1, 1.6, 0.0, -0.8, 0.0, False)]
    safe.plan(0.0, (0.0, 0.0), (-0.6, 0.0), (-0.5, 0.3), (-5.0, 3.0), (0.0, 0.0),
              [(Detected.ROBOT, 1, 1.6, 0.0, 0.5)], (), robots, [], True, 0.0)  # fmt: skip
    lo, hi = _interval(safe.rows, 1.0, 0.0)
    assert lo <= -0.6 <= hi < 0.0  # pushed back: it must back on, and does
    assert safe.hold_heading(-0.6, -0.5, 1.0, 0.0)
    assert not safe.hold_heading(0.0, -0.5, 1.0, 0.0)  # standing: outside the push's speeds


def test_turns_that_are_safe_small_or_far_from_barriers_are_left_alone():
    safe, V, psi_to = pocket()
    assert safe.choose_turn((0.0, 0.0), 0.0, 0.6, V, 0.0, 0.3) == "asked"  # < TURN_MIN
    assert safe.choose_turn((0.0, 0.0), 0.0, 0.0, V, 0.0, psi_to) == "asked"  # at rest: clear
    off, V, psi_to = pocket("none")
    assert off.choose_turn((0.0, 0.0), 0.0, 0.6, V, 0.0, psi_to) == "asked"
    open_field = agent()
    open_field.step(0, 0.0, moving_reading(0, 0.0), frozenset({0}))
    assert open_field._turn == "asked" and open_field.safe.rows == []


def test_turn_plan_is_a_protocol_key_and_bad_values_are_refused():
    from formation.scenario.sections import ScenarioError

    assert agent().cfg.protocol.turn_plan == "rollout"
    assert agent(**{"protocol.turn_plan": "none"}).safe.turn_plan == "none"
    with pytest.raises(ScenarioError, match="turn_plan: must be one of rollout, none"):
        agent(**{"protocol.turn_plan": "maybe"})
    with pytest.raises(ScenarioError, match='safety = "none"'):
        agent(**{"protocol.turn_plan": "rollout", "protocol.safety": "none"})
    with pytest.raises(ValueError, match="turn_plan must be one of"):
        pocket("sideways")


def test_turning_round_the_position_reference_stays_within_p_window_turn():
    # A robot that braked for a disc ahead: at rest, p_ref 0.65 m behind it (the brake's
    # pull). Told to go back the way it came it turns round; the pull along its old heading
    # would roll it backwards into the disc while it turns (traced: round 8).
    def lag_after(a, V):
        a.X_ref[0], a.X_ref[4], a.psi_ref = 1.35, 0.0, 0.0
        a.V = V
        X = [2.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        a._advance_reference(X)
        return X[0] - a.X_ref[0]

    near = [[Detected.OBSTACLE, 3, 3.0, 1.0, 1.0]]
    a = agent()
    step(a, 0, detections=near)
    assert lag_after(a, (-1.0, 0.0)) == pytest.approx(a.cfg.protocol.p_window_turn) == 0.1
    assert abs(a.psi_ref) > math.pi / 2  # it does turn round
    b = agent()
    step(b, 0, detections=near)
    assert lag_after(b, (0.1, 0.0)) == pytest.approx(0.65, abs=1e-3)  # no turn: the pull brakes it
    c = agent(**{"protocol.p_window_turn_m": 1.0})  # off: as before round 8
    step(c, 0, detections=near)
    assert lag_after(c, (-1.0, 0.0)) == pytest.approx(0.65, abs=1e-3)


def test_reforming_in_the_open_the_position_reference_lags_the_robot_by_p_window_reform_only():
    # A robot that overran its decelerating reference after a catch-up: p_ref 2 m behind it.
    def lag_after(a):
        a.X_ref[0] = 0.0
        X = [2.0, 0.0, 1.0, 0.0, math.pi / 4, 0.0]
        a._advance_reference(X)
        return X[0] - a.X_ref[0]

    a = agent()
    step(a, 0)  # in the triangle, nothing detected: the open
    assert a.formation == a.cfg.reference_formation
    assert lag_after(a) == pytest.approx(a.cfg.protocol.p_window_reform) == pytest.approx(0.3)
    b = agent()
    step(b, 0, detections=[[Detected.OBSTACLE, 3, 3.0, 1.0, 1.0]])  # near an obstacle
    assert lag_after(b) == pytest.approx(b.cfg.protocol.p_window)  # the full pull, to brake
    c = agent(**{"protocol.p_window_reform_m": 1.0})  # as before round 5
    step(c, 0)
    assert lag_after(c) == pytest.approx(1.0)


@pytest.mark.parametrize(("count", "imported"), [(3, False), (10, True)])
def test_a_large_teams_assignment_solver_is_imported_when_the_robot_is_built(count, imported):
    """scipy.optimize (linear_sum_assignment, teams above ENUMERATE_UP_TO) is imported when
    the robot is built, in process as in an agent process, not on its first protocol tick.
    A team of three never imports it."""
    code = (
        "import sys\n"
        "from agents.agent import RobotAgent\n"
        "from formation.scenario import load\n"
        f"sc = load('paper', {{'robots': [], 'team.count': {count}, 'team.layout': 'grid'}})\n"
        "RobotAgent(sc.agents[0])\n"
        "print('scipy.optimize' in sys.modules)\n"
    )
    root = Path(__file__).resolve().parent.parent
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True,
                         check=True)  # fmt: skip
    assert out.stdout.strip() == str(imported)


def test_near_a_barrier_the_position_reference_leads_no_further_than_the_filter_lets_it_pull():
    # A robot whose reference ran 0.5 m ahead before the filter slowed it, 0.06 m from a disc
    # straight ahead, still rolling at 0.3 m/s: the lead's pull (0.5 m / 1.92 s) would drive
    # it on into the disc while its speed command is 0 (traced: r2_02_dense_n8, round 13).
    # Near the disc the pull is held to what the filter allows: none forward, so it brakes.
    def lead_after(a, V):
        a.X_ref[0], a.X_ref[2], a.X_ref[4], a.psi_ref = 2.5, 0.3, math.pi / 4, math.pi / 4
        a.V = V
        X = [2.0, 0.0, 0.3, 0.0, math.pi / 4, 0.0]
        a._advance_reference(X)
        return a.X_ref[0] - X[0], a.safe.rows

    ahead = [[Detected.OBSTACLE, 3, 0.75, 0.75, 0.5]]  # 1.06 m centre to centre
    a = agent(**{"protocol.reference_pull": "filter"})
    step(a, 0, detections=ahead)
    lead, rows = lead_after(a, (0.02, 0.02))
    assert rows  # the filter holds the disc
    assert a._lead_s == pytest.approx(1.92, abs=0.01)
    assert lead < -0.3  # behind it: the reference brakes it (was 0.5 ahead: the window's 1 m)
    b = agent(**{"protocol.reference_pull": "filter"})
    step(b, 0)  # nothing in reach: the lead is the window's to hold
    assert lead_after(b, (0.02, 0.02))[0] == pytest.approx(0.5, abs=0.01)
    c = agent()  # the default, "window": the window's bounds only, as before round 13
    step(c, 0, detections=ahead)
    assert c._lead_s == 0.0 and lead_after(c, (0.02, 0.02))[0] == pytest.approx(0.5, abs=0.01)


def test_reference_pull_is_a_protocol_key_and_what_cannot_act_is_refused():
    from formation.scenario.sections import ScenarioError

    assert agent().cfg.protocol.reference_pull == "window"
    assert agent(**{"protocol.reference_pull": "filter"})._lead_s > 0.0
    with pytest.raises(ScenarioError, match="reference_pull: must be one of window, filter"):
        agent(**{"protocol.reference_pull": "brake"})
    with pytest.raises(ScenarioError, match='safety = "none"'):  # no filter: nothing to hold to
        agent(**{"protocol.reference_pull": "filter", "protocol.safety": "none"})
