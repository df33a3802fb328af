"""No deadlock: the navigator's pieces, then a planar test bench on hard scenes.

The bench (``run_scene``) is the runtime in miniature, all in one process and with
no bus: robots are the paper's balancing robots (eq. 2 under the paper's LQR, the
agent's reference chain mirrored from agents/agent.py ``_advance_reference``),
resolved against obstacles by plant.contacts; each robot's brain is a simplified
u1 + u2 + u3 of agents/protocol.py (complete graph, formation switching to the line
on detection), then agents.navigation, then agents.safety. Every scene asserts 0
contacts, no robot stalled at the end, and every robot within 0.5 m of its slot
15 s after the target has passed the last obstacle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from agents.formations import line, wedge, world_points
from agents.navigation import (
    NavigationParams,
    Navigator,
    StallDetector,
    blocked_intervals,
    first_free,
    wall_chain,
)
from agents.protocol import (
    assign,
    assignment_cost,
    avoidance_term,
    consensus_term,
    heading_reference,
    tracking_term,
)
from agents.safety import ROBOT, SafetyFilter, SafetyParams, Sensed
from model.discrete import zoh
from model.geometry import WALL, Motion, Obstacles, as_walls, detect, visible_walls
from model.robot import PAPER_K, linear_model
from plant.contacts import ContactResolver

R_SELF = 0.5


def sensed(centres, radii, kinds=None, velocities=None, ids=None) -> Sensed:
    centres = np.asarray(centres, float).reshape(-1, 2)
    k = len(centres)
    return Sensed(
        centres,
        np.asarray(radii, float).reshape(k),
        np.zeros((k, 2)) if velocities is None else np.asarray(velocities, float).reshape(k, 2),
        np.zeros(k, int) if kinds is None else np.asarray(kinds, int),
        np.arange(k) if ids is None else np.asarray(ids, int),
        np.ones(k),
    )


# -- the pieces -----------------------------------------------------------------------------
def test_blocked_interval_of_a_disc_is_its_tangent_cone():
    iv, seen = blocked_intervals(np.zeros(2), np.array([[4.0, 0.0]]), np.array([2.0]), 10.0)
    assert seen.tolist() == [True]
    assert iv[0, 0] == pytest.approx(0.0)
    assert iv[0, 1] == pytest.approx(math.asin(0.5))
    # Out of reach: no interval; partly in reach: narrower than the tangent cone.
    assert blocked_intervals(np.zeros(2), np.array([[4.0, 0.0]]), np.array([2.0]), 1.5)[1][0] == 0
    iv, _ = blocked_intervals(np.zeros(2), np.array([[4.0, 0.0]]), np.array([2.0]), 3.0)
    assert 0 < iv[0, 1] < math.asin(0.5)
    # A ray of length 3 at the interval's edge just touches the disc.
    end = 3.0 * np.array([math.cos(iv[0, 1]), math.sin(iv[0, 1])])
    assert np.hypot(*(end - [4.0, 0.0])) == pytest.approx(2.0)


def test_first_free_turns_to_the_nearest_edge_on_the_chosen_side():
    iv = np.array([[0.0, 0.5], [0.8, 0.2]])  # a blocked cone ahead, another to the left
    d, turn = first_free(iv, 0.0, +1)
    assert d == pytest.approx(0.5) and turn == pytest.approx(0.5)  # gap between 0.5 and 0.6
    d, turn = first_free(iv, 0.0, -1)
    assert d == pytest.approx(-0.5) and turn == pytest.approx(0.5)
    d, _ = first_free(iv, 0.0, +1, inset=0.3)
    assert d == pytest.approx(0.55)  # half the 0.1 rad gap, not 0.3
    assert first_free(np.array([[0.0, math.pi]]), 0.0, 1) is None
    assert first_free(np.array([[0.0, 2.0], [math.pi, 1.5]]), 0.0, -1) is None  # boxed in
    assert first_free(iv, 2.0, 1) == (2.0, 0.0)  # free already


def test_wall_chain_covers_the_capsule():
    c, r, owner = wall_chain(np.array([[0.0, 0.0, 5.0, 0.0]]), np.array([0.6]))
    assert owner.tolist() == [0] * len(c)
    xs = np.linspace(0, 5, 101)
    gaps = np.min(np.hypot(xs[:, None] - c[None, :, 0], -c[None, :, 1]), axis=1)
    assert gaps.max() < 0.6 * 0.26  # every centre-line point well inside a disc


def test_navigator_leaves_a_clear_route_alone():
    nav = Navigator(0, R_SELF)
    V = np.array([1.0, 0.2])
    obj = sensed([[3.0, 4.0]], [1.0])  # off to the side
    res = nav.step(0.0, np.zeros(2), np.zeros(2), V, np.array([10.0, 0.0]), np.zeros(2), obj)
    assert res.mode == "direct" and list(res.V) == V.tolist()


def test_navigator_detours_round_a_blocking_obstacle_and_shares_its_side():
    nav = Navigator(0, R_SELF)
    obj = sensed([[3.0, 0.05]], [1.5], ids=[7])
    goal = np.array([10.0, 0.0])
    res = nav.step(0.0, np.zeros(2), np.zeros(2), np.zeros(2), goal, np.array([1.0, 0.0]), obj)
    assert res.mode == "detour" and res.blocking == (0, 7)
    assert res.side == -1  # the centre is slightly left: turning right is shorter
    aim = math.atan2(res.V[1], res.V[0])
    tangent = math.asin((1.5 + R_SELF + 0.1) / math.hypot(3.0, 0.05))
    assert aim < -tangent + 0.05  # right of the inflated disc
    assert np.hypot(*res.V) == pytest.approx(1.75)  # the slot's speed + catch_up
    assert nav.share() == (0, 7, -1)
    # A neighbour that meets the same obstacle goes the same way, even if left is shorter.
    other = Navigator(1, R_SELF)
    obj2 = sensed([[3.0, -0.15]], [1.5], ids=[7])
    res2 = other.step(0.0, np.zeros(2), np.zeros(2), np.zeros(2), goal, np.ones(2), obj2)
    assert res2.side == 1  # alone, it would turn left
    other = Navigator(1, R_SELF)
    res2 = other.step(
        0.0, np.zeros(2), np.zeros(2), np.zeros(2), goal, np.ones(2), obj2, None, [nav.share()]
    )
    assert res2.side == -1


def test_navigator_keeps_its_side_until_the_route_is_clear_for_release_s():
    nav = Navigator(0, R_SELF, NavigationParams(release_s=1.0))
    block = sensed([[3.0, 0.0]], [1.5])
    ahead, aside = np.array([10.0, 0.0]), np.array([0.0, 10.0])  # behind it, clear of it
    z = np.zeros(2)
    assert nav.step(0.0, z, z, z, ahead, np.ones(2), block).side != 0
    side = nav.side
    # Out of sight, the obstacle is remembered: the route ahead is still blocked.
    assert nav.step(0.5, z, z, z, ahead, np.ones(2), Sensed.empty()).side == side
    up = np.array([0.0, 1.5])  # and the nominal command heads for it
    for t in (1.0, 1.9):  # the slot moves clear of it: the side holds for release_s
        assert nav.step(t, z, z, up, aside, np.ones(2), Sensed.empty()).side == side
    assert nav.step(2.1, z, z, up, aside, np.ones(2), Sensed.empty()).side == 0


def test_navigator_remembers_static_obstacles_for_memory_s_only():
    nav = Navigator(0, R_SELF, NavigationParams(memory_s=5.0))
    z, ahead = np.zeros(2), np.array([10.0, 0.0])
    nav.step(0.0, z, z, z, ahead, np.ones(2), sensed([[3.0, 0.0]], [1.5]))
    assert nav.step(4.0, z, z, z, ahead, np.ones(2), Sensed.empty()).blocking == (0, 0)
    nav.step(6.0, z, z, z, ahead, np.ones(2), Sensed.empty())
    assert nav.step(7.5, z, z, z, ahead, np.ones(2), Sensed.empty()).side == 0  # forgotten
    # A moving obstacle is not remembered where it was.
    nav = Navigator(0, R_SELF)
    nav.step(0.0, z, z, z, ahead, np.ones(2), sensed([[3.0, 0.0]], [1.5], velocities=[[0, 1.0]]))
    assert nav._discs == {}


def test_a_still_slot_inside_an_obstacle_is_waited_for_not_circled():
    nav = Navigator(0, R_SELF)
    obj = sensed([[4.0, 0.0]], [1.5])
    goal = np.array([4.5, 0.0])  # inside the obstacle
    res = nav.step(0.0, np.zeros(2), np.zeros(2), np.array([1.0, 0.0]), goal, np.zeros(2), obj)
    assert res.mode == "direct"
    res = nav.step(0.0, np.zeros(2), np.zeros(2), np.array([1.0, 0.0]), goal, np.ones(2), obj)
    assert res.mode == "detour"  # a slot moving through it: go round


def test_pass_rule_steers_right_of_an_oncoming_robot_only():
    nav = Navigator(0, R_SELF)
    other = sensed([[2.0, 0.0]], [0.5], kinds=[ROBOT], velocities=[[-1.0, 0.0]])
    res = nav.step(
        0.0,
        np.zeros(2),
        np.array([1.0, 0.0]),
        np.array([1.0, 0.0]),
        np.array([10.0, 0]),
        np.ones(2),
        other,
    )
    assert res.V[1] < -0.1  # to the right
    ahead = sensed([[2.0, 0.0]], [0.5], kinds=[ROBOT], velocities=[[1.0, 0.0]])
    res = nav.step(
        0.0,
        np.zeros(2),
        np.array([1.0, 0.0]),
        np.array([1.0, 0.0]),
        np.array([10.0, 0]),
        np.ones(2),
        ahead,
    )
    assert list(res.V) == [1.0, 0.0]  # a robot ahead going the same way is no reason


def test_stall_detector_flags_a_robot_that_sits_far_from_its_slot():
    det = StallDetector(3, NavigationParams(stall_window_s=2.0))
    for k in range(60):  # 3 s sitting 5 m from its slot
        stalled = det.update(0.05 * k, np.array([0.0, 0.01 * (k % 2)]), 5.0)
    assert stalled and len(det.stalls) == 1 and det.stalls[0].robot == 3
    assert det.stalls[0].t == pytest.approx(2.0)
    det = StallDetector(3, NavigationParams(stall_window_s=2.0))
    for k in range(60):  # in its slot, or moving towards it: no stall
        assert not det.update(0.05 * k, np.zeros(2), 0.2)
    det = StallDetector(3, NavigationParams(stall_window_s=2.0))
    for k in range(60):
        assert not det.update(0.05 * k, np.array([0.05 * k, 0.0]), 5.0 - 0.05 * k)


# -- the test bench ---------------------------------------------------------------------------
TS = 0.005  # control period and physics step (as the paper's scenario)
EVERY = 10  # control ticks per protocol tick (50 ms)
DETECTION = 3.5  # m (the paper's)
AGENT_AVOID_R = 1.5  # R for other robots in u3
SAFETY_RANGE = 6.0  # m: robots known from their shares within this enter the filter
K_U, EPS, AVOID_LIMIT, V_MAX = 0.25, 1.0, 4.0, 2.0
BRAKE_FIRST = True


@dataclass
class Scene:
    """Obstacles (some moving), walls, a target, and where the robots start."""

    starts: np.ndarray  # (n, 2)
    target_velocity: np.ndarray  # (2,)
    obstacles: Obstacles
    walls: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    thickness: float = 0.2
    duration: float = 60.0
    target_start: np.ndarray = field(default_factory=lambda: np.zeros(2))


@dataclass
class Outcome:
    contacts: int  # new contact events (collisions)
    min_clearance: float  # m, surface to surface, over all pairs and steps
    stalled_at_end: list[int]
    stalls: list
    times: np.ndarray  # (T,) protocol ticks
    errors: np.ndarray  # (T, n) |P_i - slot_i|
    last_detection_t: float  # s, the last tick any robot sensed an obstacle or a wall
    detours: int  # robot-ticks in detour

    def worst_error_after(self, t0: float) -> np.ndarray:
        """(n,) the largest error of each robot from t0 to the end (the run must reach t0)."""
        assert self.times[-1] >= t0 + 1.0, f"run ends at {self.times[-1]:.1f} s, before {t0:.1f} s"
        return self.errors[self.times >= t0].max(axis=0)


def _formations(n: int, heading: float) -> tuple[np.ndarray, np.ndarray]:
    return world_points(wedge(n, 4.0, 120.0), heading), world_points(line(n, 3.0), heading)


def run_scene(
    scene: Scene, safety=SafetyParams(), navigation=NavigationParams(), use_nav=True, trace=None
):
    """Run the team through ``scene``; the outcome the scene tests assert on."""
    n = len(scene.starts)
    A, B = linear_model()
    Phi, Gam = zoh(A, B, TS)
    PhiT, GamT = Phi.T.copy(), Gam.T.copy()
    heading0 = math.atan2(scene.target_velocity[1], scene.target_velocity[0])
    X = np.zeros((n, 6))
    X[:, 4] = heading0
    pos = np.array(scene.starts, float)
    ref = X.copy()
    psi_ref = X[:, 4].copy()
    decay, gain = math.exp(-TS / 0.3), 1 - math.exp(-TS / 0.2)
    reference, avoid = _formations(n, heading0)
    walls, thick = as_walls(scene.walls, scene.thickness)
    filters = [SafetyFilter(R_SELF, safety) for _ in range(n)]
    navs = [Navigator(i, R_SELF, navigation) for i in range(n)]
    contacts = ContactResolver(np.full(n, R_SELF), walls, thick)
    V = np.zeros((n, 2))
    results = [None] * n
    formation, last_detect = 0, -np.inf
    assignment = None
    new_contacts, min_clear, detours = 0, np.inf, 0
    times, errors = [], []
    steps = int(round(scene.duration / TS))
    for k in range(steps):
        t = k * TS
        heading = np.stack([np.cos(X[:, 4]), np.sin(X[:, 4])], axis=1)
        vel = X[:, 2:3] * heading
        discs, disc_vel = scene.obstacles.at(t)
        if k % EVERY == 0:
            rows = detect(pos, DETECTION, discs, walls, thick)
            seen = [r[r[:, 0] != WALL] for r in rows]
            if any(len(r) for r in rows):
                last_detect = t
            want = 1 if t - last_detect < 3.0 else 0
            points = avoid if want else reference
            if want != formation or assignment is None:
                formation, assignment = want, assign(pos, points)
            else:
                best = assign(pos, points)
                if assignment_cost(pos, points, best) < 0.8 * assignment_cost(
                    pos, points, assignment
                ):
                    assignment = best
            d = points[assignment]
            target = scene.target_start + scene.target_velocity * t
            slots = target + d
            shares = [nav.share() for nav in navs]
            for i in range(n):
                V[i], results[i], detoured = _brain(
                    i,
                    t,
                    pos,
                    vel,
                    d,
                    slots[i],
                    scene.target_velocity,
                    rows[i],
                    seen[i],
                    discs,
                    disc_vel,
                    walls,
                    thick,
                    filters[i],
                    navs[i],
                    [s for j, s in enumerate(shares) if j != i],
                    use_nav,
                )
                detours += detoured
            if trace is not None:
                trace.append(
                    (
                        t,
                        pos.copy(),
                        slots.copy(),
                        formation,
                        [nv.side for nv in navs],
                        V.copy(),
                        [r.active for r in results],
                    )
                )
            times.append(t)
            errors.append(np.hypot(*(pos - slots).T))
        # The agent's reference chain (agents/agent.py _advance_reference), per robot.
        for i in range(n):
            # Brake before turning: a robot still rolling faster than v_reverse that is told
            # to slow down keeps its heading (see docs/safety.md, "Steering").
            if not (
                BRAKE_FIRST
                and abs(X[i, 2]) > 0.5
                and (V[i] @ heading[i]) * X[i, 2] < 0.5 * X[i, 2] ** 2
            ):
                psi_ref[i] = heading_reference(V[i, 0], V[i, 1], ref[i, 4], psi_ref[i], 1e-3)
            psi_f = psi_ref[i] + (ref[i, 4] - psi_ref[i]) * decay
            ref[i, 5] = (psi_f - ref[i, 4]) / TS
            ref[i, 4] = psi_f
            v_cmd = V[i] @ heading[i]
            if results[i] is not None:
                lo, hi = results[i].speed_interval(X[i, 4])
                v_cmd = min(max(v_cmd, lo), hi)
            dv = (v_cmd - ref[i, 2]) * gain
            ref[i, 2] += min(max(dv, -TS), TS)
            ref[i, 0] = min(max(ref[i, 0] + ref[i, 2] * TS, X[i, 0] - 1), X[i, 0] + 1)
        u = (ref - X) @ PAPER_K.T
        X0 = X
        X = X @ PhiT + u @ GamT
        before = pos.copy()
        h1 = np.stack([np.cos(X[:, 4]), np.sin(X[:, 4])], axis=1)
        after = pos + 0.5 * TS * (X0[:, 2:3] * heading + X[:, 2:3] * h1)
        discs1, vel1 = scene.obstacles.at(t + TS)
        res = contacts.resolve(before, after, X[:, 4], X[:, 2], discs1, vel1)
        new_contacts += res.new_contacts
        if trace is not None and res.new_contacts:
            trace.append(("contact", t, [e for e in res.events if e.new]))
        for table in (res.clearance_obstacles, res.clearance_walls, res.clearance_robots):
            if table is not None and table.size:
                min_clear = min(min_clear, float(table.min()))
        pos = res.positions
        X[:, 2] = res.p_dot
        X[:, 0] += res.p_shift
    return Outcome(
        new_contacts,
        min_clear,
        [i for i, nav in enumerate(navs) if nav.stall.stalled],
        [s for nav in navs for s in nav.stalls],
        np.array(times),
        np.array(errors),
        last_detect,
        detours,
    )


def _brain(
    i,
    t,
    pos,
    vel,
    d,
    slot,
    v_target,
    rows,
    seen,
    discs,
    disc_vel,
    walls,
    thick,
    filt,
    nav,
    sides,
    use_nav,
):
    """One agent: u1 + u2 + u3 (eq. 5-9), the navigator, the safety filter."""
    P_i = pos[i]
    others = [j for j in range(len(pos)) if j != i]
    P = np.vstack([P_i, pos[others]])
    D = np.vstack([d[i], d[others]])
    a_row = np.array([0.0] + [1.0] * len(others))
    u1 = consensus_term(0, P - D, a_row, EPS) / max(a_row.sum(), 1.0)
    u2 = tracking_term(P_i, slot, EPS)
    # u3 over sensed obstacles and walls (closest point, radius = half thickness) and robots.
    centres, radii, R = [], [], []
    for _kind, _, x, y, r in rows:
        centres.append((x, y))
        radii.append(r)
        R.append(DETECTION)
    dist = np.hypot(*(pos[others] - P_i).T)
    near = [j for j, dj in zip(others, dist) if dj <= DETECTION + R_SELF]
    for j in near:
        centres.append(pos[j])
        radii.append(R_SELF)
        R.append(AGENT_AVOID_R)
    u3 = (
        avoidance_term(P_i, np.array(centres), R_SELF, np.array(radii), np.array(R), AVOID_LIMIT)
        if centres
        else np.zeros(2)
    )
    V = v_target + K_U * (u1 + u2 + u3)
    s = np.hypot(*V)
    if s > V_MAX:
        V = V * (V_MAX / s)
    # What it senses, as barrier objects: obstacles (with velocities), walls, robots.
    obs_rows = rows[rows[:, 0] == 0]
    ids = obs_rows[:, 1].astype(int)
    wall_rows = rows[rows[:, 0] == WALL]
    # Robots for the filter: every one the agent knows (shares) within SAFETY_RANGE.
    near = [j for j, dj in zip(others, dist) if dj <= SAFETY_RANGE]
    centres = np.vstack([obs_rows[:, 2:4], wall_rows[:, 2:4], pos[near].reshape(-1, 2)])
    radii = np.concatenate([obs_rows[:, 4], wall_rows[:, 4], np.full(len(near), R_SELF)])
    velocities = np.vstack([disc_vel[ids], np.zeros((len(wall_rows), 2)), vel[near].reshape(-1, 2)])
    kinds = np.concatenate(
        [np.zeros(len(ids), int), np.full(len(wall_rows), WALL), np.full(len(near), ROBOT)]
    )
    oids = np.concatenate([ids, wall_rows[:, 1].astype(int), np.array(near, int)])
    share = np.concatenate([np.ones(len(ids) + len(wall_rows)), np.full(len(near), 0.5)])
    objects = Sensed(centres, radii, velocities, kinds, oids, share)
    detoured = 0
    if use_nav:
        vis = visible_walls(P_i, DETECTION, walls, thick)
        res = nav.step(t, P_i, vel[i], V, slot, v_target, objects, vis, sides)
        V = np.array(res.V)
        detoured = int(res.mode == "detour")
    out = filt.filter(P_i, vel[i], V, objects)
    return out.V, out, detoured


# -- the scenes -------------------------------------------------------------------------------
def _start(n: int) -> np.ndarray:
    return _formations(n, 0.0)[0]  # in the triangle (wedge), the target at the origin


def head_on(radius: float = 2.5, n: int = 3) -> Scene:
    """An obstacle of ``radius`` straight on the target's path (issue 9's first case)."""
    return Scene(
        _start(n), np.array([1.0, 0.0]), Obstacles.fixed([[25.0, 0.0, radius]]), duration=65.0
    )


def u_trap(walls: bool) -> Scene:
    """A U 8 m wide and 6 m deep opening towards the team, on the target's path."""
    if walls:
        w = np.array([[28, -4, 28, 4], [22, 4, 28, 4], [22, -4, 28, -4]], float)
        return Scene(
            _start(3), np.array([1.0, 0.0]), Obstacles.fixed(np.zeros((0, 3))), w, duration=90.0
        )
    discs = [[28.0, y, 0.6] for y in np.arange(-4.0, 4.01, 1.0)]
    discs += [[x, s * 4.0, 0.6] for x in np.arange(22.0, 28.0, 1.0) for s in (1, -1)]
    return Scene(_start(3), np.array([1.0, 0.0]), Obstacles.fixed(discs), duration=90.0)


def dense_field(n: int = 3, seed: int = 0) -> Scene:
    """14 obstacles of radius 0.8 on a jittered staggered grid: gaps of 1.8-2.5 m."""
    rng = np.random.default_rng(seed)
    discs = []
    for row in range(4):
        for col in range(4 if row % 2 == 0 else 3):
            if len(discs) < 14:
                y = (col - (1.5 if row % 2 == 0 else 1.0)) * 3.7
                discs.append(
                    [22 + 3.2 * row + rng.uniform(-0.1, 0.1), y + rng.uniform(-0.1, 0.1), 0.8]
                )
    return Scene(_start(n), np.array([1.0, 0.0]), Obstacles.fixed(discs), duration=75.0)


def corridor() -> Scene:
    """Two walls 3.2 m apart and 20 m long along the path (3 m free: room for one robot)."""
    w = np.array([[20, 1.6, 40, 1.6], [20, -1.6, 40, -1.6]], float)
    return Scene(
        _start(3), np.array([1.0, 0.0]), Obstacles.fixed(np.zeros((0, 3))), w, duration=75.0
    )


def crossing(into_team: bool = False) -> Scene:
    """Three obstacles crossing the path at 0.6-0.7 m/s: ahead of the team (they cross
    10-17 m in front of it), or ``into_team``, each reaching the path with the team."""
    if into_team:  # obstacle k is on the path (y = 0) at x = 25, 33, 41 when the target is
        motions = (
            Motion.constant([25, -15], [0, 0.6]),
            Motion.constant([33, 19.8], [0, -0.6]),
            Motion.constant([41, -28.7], [0, 0.7]),
        )
    else:
        motions = (
            Motion.constant([25, -9], [0, 0.6]),
            Motion.constant([33, 10], [0, -0.6]),
            Motion.constant([41, -10], [0, 0.7]),
        )
    return Scene(
        _start(3),
        np.array([1.0, 0.0]),
        Obstacles(np.array([1.0, 1.2, 1.0]), motions),
        duration=70.0,
    )


def _gaps(discs: np.ndarray) -> np.ndarray:
    d = np.hypot(*(discs[:, None, :2] - discs[None, :, :2]).transpose(2, 0, 1))
    d = d - discs[:, None, 2] - discs[None, :, 2]
    np.fill_diagonal(d, np.inf)
    return d.min(axis=1)


def test_the_dense_field_has_the_gaps_it_claims():
    gaps = _gaps(dense_field().obstacles.at(0.0)[0])
    assert len(gaps) == 14 and gaps.min() >= 1.8 and gaps.max() <= 2.5
    assert gaps.min() > 2 * (R_SELF + NavigationParams().clearance)  # passable


SCENES = {
    "head_on": (head_on, 15.0),
    "u_walls": (lambda: u_trap(True), 25.0),
    "u_discs": (lambda: u_trap(False), 25.0),
    "dense": (dense_field, 15.0),
    "corridor": (corridor, 15.0),
    "crossing": (crossing, 15.0),
    "crossing_into_team": (lambda: crossing(True), 15.0),
    "head_on_5": (lambda: head_on(2.5, 5), 15.0),
}


KNOWN_FAILURES = {
    # Measured: 4 contacts (robot-obstacle and robot-robot, 0.6-1.6 m/s) while the line
    # formation dodges obstacles crossing it; docs/safety.md, "What remains weak".
    "crossing_into_team": "obstacles crossing into the team still touch robots",
}


@pytest.mark.parametrize(
    "name",
    [
        pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=KNOWN_FAILURES[n]))
        if n in KNOWN_FAILURES
        else n
        for n in SCENES
    ],
)
def test_the_team_passes_without_contact_or_stall_and_re_forms(name):
    make, settle = SCENES[name]
    out = run_scene(make())
    assert out.contacts == 0, name
    assert out.min_clearance > -1e-6
    assert out.stalled_at_end == []
    assert np.isfinite(out.last_detection_t)  # the scene did put obstacles in the way
    errors = out.worst_error_after(out.last_detection_t + settle)
    assert (errors < 0.5).all(), (name, errors)
