"""The plant: determinism, band-limited noise, collisions, falls, nonlinear model."""

import math
from dataclasses import replace

import numpy as np
import pytest

from plant.interface import WorldConfig
from plant.uncertainty import BandLimitedNoise
from plant.world import World


def config(**kw):
    base = dict(
        initial_states=np.zeros((2, 6)),
        initial_positions=np.array([[0.0, 0.0], [3.0, 0.0]]),
        robot_radii=np.array([0.5, 0.5]),
        detection_radii=np.array([3.5, 3.5]),
        obstacles=np.array([[0.0, 3.0, 1.0]]),
    )
    base.update(kw)
    return WorldConfig(**base)


def test_band_limited_noise_variance():
    noise = BandLimitedNoise(np.array([0.01, 0.04]), 0.01, np.random.default_rng(0), 1)
    samples = np.array([noise(k * 0.01)[0] for k in range(10000)])
    ratio = samples.var(axis=0) / (np.array([0.01, 0.04]) / 0.01)
    np.testing.assert_allclose(ratio, 1.0, atol=0.05)
    held = [noise(100.0 + k * 0.001)[0, 0] for k in range(5)]
    assert len(set(held[:-1])) == 1 or len(set(held)) <= 2  # held for the sample time


def test_same_seed_same_trajectory_other_seed_differs():
    from plant.uncertainty import Uncertainty

    cfg = config(uncertainty=Uncertainty(noise_power=(1e-3, 1e-3)))
    runs = []
    for seed in (5, 5, 6):
        w = World(cfg)
        w.reset(seed)
        for _ in range(200):
            obs = w.step(np.zeros((2, 2)))
        runs.append(obs.states.copy())
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])


def test_detections_collisions_and_clearance():
    w = World(config(initial_positions=np.array([[0.0, 0.0], [0.9, 0.0]])))
    obs = w.reset(0)
    kinds = sorted(obs.detections[0][:, 0])
    assert kinds == [0, 1]  # the obstacle 3 m away and the other robot
    assert w.stats.collisions == 1  # robots 0.9 m apart with radii 0.5: overlapping
    assert w.stats.min_clearance == pytest.approx(-0.1)
    w.step(np.zeros((2, 2)))
    assert w.stats.collisions == 1  # still the same contact, counted once
    far = World(config(initial_positions=np.array([[0.0, -10.0], [30.0, 0.0]])))
    obs = far.reset(0)
    assert len(obs.detections[0]) == 0 and far.stats.collisions == 0


def test_a_robot_that_tips_over_falls_stops_and_becomes_an_obstacle():
    X = np.zeros((2, 6))
    X[0, 1] = 0.3  # leaning, no feedback: it falls
    w = World(config(initial_states=X, fall_angle=0.6))
    w.reset(0)
    for _ in range(400):
        obs = w.step(np.zeros((2, 2)))
    assert obs.fallen[0] and not obs.fallen[1]
    assert w.stats.falls == 1
    frozen = obs.states[0].copy()
    obs = w.step(np.array([[5.0, 5.0], [0.0, 0.0]]))
    np.testing.assert_array_equal(obs.states[0], frozen)
    w2 = World(replace(w.config, initial_positions=np.array([[0.0, 0.0], [3.0, 0.0]])))
    w2.reset(0)
    w2.fallen[0] = True
    assert 2 in w2.observe().detections[1][:, 0]


def test_nonlinear_model_agrees_with_linear_near_upright():
    X = np.zeros((2, 6))
    X[:, 1] = 0.001
    lin = World(config(initial_states=X))
    non = World(config(initial_states=X, model="nonlinear"))
    lin.reset(0)
    non.reset(0)
    for _ in range(20):
        a = lin.step(np.full((2, 2), 0.01))
        b = non.step(np.full((2, 2), 0.01))
    np.testing.assert_allclose(a.states, b.states, atol=1e-5)


@pytest.mark.parametrize("model_noise", [(0.0, 0.0), (1e-3, 2e-3)])
def test_the_scalar_step_of_small_teams_agrees_with_the_vectorised_one(model_noise):
    """Small teams step robot by robot on floats; the vectorised step must give the same."""
    from plant.uncertainty import PAPER_THETA, Uncertainty

    rng = np.random.default_rng(4)
    unc = Uncertainty(w=(0.9, 1.1), theta=PAPER_THETA, noise_power=model_noise,
                      delta_bias=(0.2, -0.1))  # fmt: skip
    X = rng.normal(scale=0.05, size=(3, 6))
    cfg = config(initial_states=X, initial_positions=rng.normal(scale=5, size=(3, 2)),
                 robot_radii=np.full(3, 0.5), detection_radii=np.full(3, 3.5), uncertainty=unc,
                 physics_dt=0.0025, control_period=0.005)  # fmt: skip
    fast, slow = World(cfg), World(cfg)
    assert fast.scalar
    slow.scalar = False
    fast.reset(3)
    slow.reset(3)
    from model.robot import PAPER_K

    for _ in range(400):  # one step at a time from the same state: the same formulas
        tq = (-(fast.S[:, 2:]) @ PAPER_K.T) @ np.array([[0.5, 0.5], [0.5, -0.5]])
        slow.S = fast.S.copy()
        a, b = fast.step(tq), slow.step(tq)
        np.testing.assert_allclose(a.states, b.states, rtol=1e-12, atol=1e-12)
    c_a, c_b = fast.last_clearances(), slow.last_clearances()
    np.testing.assert_allclose(c_a[0], c_b[0], atol=1e-12)
    assert [d.tolist() for d in a.detections] == [d.tolist() for d in b.detections]
    for w, (c_obs, c_rob) in ((fast, c_a), (slow, c_b)):  # what the telemetry reports
        assert w.last_minima == (float(c_obs.min()) if c_obs.size else np.inf, float(c_rob.min()))


# -- contacts, walls and moving obstacles (issue 9) -------------------------------------------
def _drive(w, refs, steps, v_ref):
    """Every robot under the paper's LQR, its reference ramped to v_ref[i] along its heading
    (the agent's p_window anti-windup); per step the clearances seen."""
    from model.robot import PAPER_K

    n = w.config.n_robots
    ref = np.zeros((n, 6))
    ref[:, 4] = w.S[:, 6]
    worst = np.inf
    for k in range(steps):
        ref[:, 2] = np.minimum(np.asarray(v_ref), k * 0.005)  # 1 m/s^2
        ref[:, 0] = np.clip(ref[:, 0] + ref[:, 2] * 0.005, w.S[:, 2] - 1, w.S[:, 2] + 1)
        v = (ref - w.S[:, 2:]) @ PAPER_K.T
        w.step(v @ np.array([[0.5, 0.5], [0.5, -0.5]]))
        c_obs, c_rob = w.last_clearances()
        worst = min(worst, float(c_obs.min()) if c_obs.size else np.inf, float(c_rob.min()))
    return worst


def one_robot(pos=(0.0, 0.0), psi=0.0, **kw):
    X = np.zeros((1, 6))
    X[0, 4] = psi
    base = dict(initial_states=X, initial_positions=np.array([pos]), robot_radii=np.array([0.5]),
                detection_radii=np.array([3.5]), obstacles=np.zeros((0, 3)),
                control_period=0.005, physics_dt=0.005)  # fmt: skip
    base.update(kw)
    return WorldConfig(**base)


def test_the_reading_reports_the_torques_the_motor_drivers_applied():
    """World.applied: the command within the torque limit, and the firmware's hold once a
    robot's commands stop for its timeout (SensorReading.applied carries it to the brain)."""
    from plant.firmware import FirmwareConfig

    w = World(config(wheel_torque_max=2.0, firmware=FirmwareConfig(timeout_s=0.01)))
    w.reset(0)
    assert w.applied == [(0.0, 0.0), (0.0, 0.0)]
    w.step([(1.0, -3.0), (0.5, 0.25)])
    assert w.applied == [(1.0, -2.0), (0.5, 0.25)]  # clipped at 2 N m
    for _ in range(3):  # robot 1 silent for more than 0.01 s: its firmware holds it
        w.step([(0.1, 0.1), (0.5, 0.25)], fresh=[True, False])
    assert w.firmware.active.tolist() == [False, True]
    assert w.applied[0] == (0.1, 0.1)
    held = w.applied[1]
    assert held != (0.5, 0.25) and all(abs(x) <= 2.0 for x in held)


def test_a_fallen_robots_drivers_apply_nothing_on_either_step_path():
    for firmware_on in (False, True):  # the float step of a small team, the numpy one
        from plant.firmware import FirmwareConfig

        w = World(config(firmware=FirmwareConfig(timeout_s=0.01), fall_angle=0.3))
        w.reset(0)
        w.S[0, 3] = 0.5  # robot 0 tipped past the fall angle
        w.step([(1.0, 1.0), (0.5, 0.5)])
        fresh = [True, not firmware_on]
        for _ in range(4):
            w.step([(1.0, 1.0), (0.5, 0.5)], fresh=fresh)
        assert w.fallen.tolist() == [True, False]
        assert w.firmware.active.tolist() == [False, firmware_on]
        assert w.applied[0] == (0.0, 0.0), firmware_on


def test_a_robot_driven_straight_at_an_obstacle_stops_at_its_surface():
    w = World(one_robot(obstacles=np.array([[5.0, 0.0, 1.0]])))
    w.reset(0)
    worst = _drive(w, None, 2000, [1.0])
    assert worst > -1e-9  # never inside it, not even for a step
    assert w.S[0, 0] == pytest.approx(3.5, abs=1e-3)  # at its surface
    assert not w.fallen[0] and abs(w.S[0, 3]) < 0.6  # pushing, still upright
    first = w.stats.events[0]
    assert first.kind == "collision" and first.other_kind == "obstacle" and first.other == 0
    assert first.speed == pytest.approx(1.0, abs=0.15)  # the approach speed, along the normal
    assert w.stats.collisions == sum(e.kind == "collision" for e in w.stats.events) >= 1
    assert w.stats.min_clearance > -1e-9


def test_two_robots_driven_at_each_other_do_not_overlap():
    X = np.zeros((2, 6))
    X[1, 4] = math.pi
    w = World(config(initial_states=X, initial_positions=np.array([[0.0, 0.0], [6.0, 0.0]]),
                     obstacles=np.zeros((0, 3)), control_period=0.005, physics_dt=0.005))  # fmt: skip
    w.reset(0)
    worst = _drive(w, None, 1600, [1.0, 1.0])
    assert worst > -1e-9
    assert np.hypot(*(w.S[1, :2] - w.S[0, :2])) == pytest.approx(1.0, abs=1e-3)
    robot_hits = [e for e in w.stats.events if e.kind == "collision"]
    assert robot_hits and all(e.other_kind == "robot" for e in robot_hits)
    assert 1.7 < robot_hits[0].speed < 2.8  # both closing at about 1 m/s (with overshoot)


def test_a_wall_is_sensed_at_its_closest_point_and_stops_a_robot_that_slides_along_it():
    from bus.messages import Detected

    walls = np.array([[-10.0, 2.0, 40.0, 2.0]])
    cfg = one_robot(psi=math.radians(30), walls=walls, wall_thickness=np.array([0.4]))
    w = World(cfg)
    obs = w.reset(0)
    (row,) = obs.detections[0]
    assert row.tolist() == [Detected.WALL, 0, 0.0, 2.0, 0.2]  # closest point, half thickness
    (part,) = obs.walls[0]
    half = math.sqrt((3.5 + 0.2) ** 2 - 2.0**2)
    np.testing.assert_allclose(part, [0, -half, 2.0, half, 2.0, 0.4])  # what it sees of it
    worst = _drive(w, None, 1600, [1.0])
    assert worst > -1e-9
    assert w.S[0, 1] == pytest.approx(2.0 - 0.2 - 0.5, abs=1e-3)  # pressed against its surface
    assert w.S[0, 0] > 1.3 / math.tan(math.radians(30)) + 0.1  # and slid on after it met it
    assert [e.other_kind for e in w.stats.events if e.kind == "collision"][0] == "wall"


def test_a_moving_obstacle_is_sensed_where_it_is_and_pushes_a_robot_aside():
    from model.trajectory import Motion

    cfg = one_robot(obstacles=np.array([[0.0, -4.0, 1.0]]),
                    obstacle_motions=(Motion.constant([0.0, -4.0], [0.0, 1.0]),))  # fmt: skip
    w = World(cfg)
    w.reset(0)
    for _ in range(200):  # 1 s: it has come 1 m closer
        obs = w.step(np.zeros((1, 2)))
    assert obs.detections[0][0, 2:4] == pytest.approx([0.0, -3.0])
    for _ in range(800):  # it drives through where the robot stands
        w.step(np.zeros((1, 2)))
        assert w.last_clearances()[0].min() > -1e-9
    assert w.S[0, 1] > 1.0 or abs(w.S[0, 0]) >= 1.5 - 1e-6  # pushed ahead or aside
    assert w.stats.collisions >= 1


def test_the_broad_phase_leaves_the_resolver_alone_when_nothing_is_near():
    w = World(config(obstacles=np.array([[0.0, 30.0, 1.0]]),
                     walls=np.array([[50.0, -5.0, 50.0, 5.0]]), wall_thickness=np.array([0.2])))  # fmt: skip
    w.reset(0)
    calls = []
    w.contacts.resolve = lambda *a, **k: calls.append(1)
    for _ in range(100):
        w.step(np.zeros((2, 2)))
    assert calls == []


def test_the_scalar_and_vectorised_steps_agree_with_walls_and_moving_obstacles():
    from model.trajectory import Motion

    motions = (None, Motion.along([[1.0, -2.0], [1.0, 2.0]], 0.5, "reverse"))
    cfg = config(initial_positions=np.array([[0.0, 0.0], [1.0, 0.9]]),
                 obstacles=np.array([[0.0, 3.0, 1.0], [1.0, -2.0, 0.3]]), obstacle_motions=motions,
                 walls=np.array([[-3.0, -1.2, 3.0, -1.2]]), wall_thickness=np.array([0.2]))  # fmt: skip
    fast, slow = World(cfg), World(cfg)
    slow.scalar = False
    fast.reset(0)
    slow.reset(0)
    from model.robot import PAPER_K

    for k in range(600):  # balancing, and driven into each other, the wall and the obstacles
        ref = np.array([[0.002 * k, 0, 0.4, 0, 0, 0], [-0.002 * k, 0, -0.4, 0, 0, 0]])
        v = (ref - fast.S[:, 2:]) @ PAPER_K.T
        push = v @ np.array([[0.5, 0.5], [0.5, -0.5]])
        slow.S = fast.S.copy()  # one step at a time from the same state: the same formulas
        a, b = fast.step(push), slow.step(push)
        np.testing.assert_allclose(a.states, b.states, rtol=1e-12, atol=1e-12)
    for da, db in zip(a.detections, b.detections):
        np.testing.assert_allclose(da, db, atol=1e-9)
    assert fast.stats.collisions == slow.stats.collisions


def test_a_large_teams_detections_equal_the_per_robot_ones():
    """The vectorised step's detections (one array comparison for who sees whom) are the
    rows the per-robot scan gives, bit for bit, fallen and firmware-held robots included."""
    rng = np.random.default_rng(7)
    n = 30
    cfg = config(initial_states=np.zeros((n, 6)), initial_positions=rng.uniform(-8, 8, (n, 2)),
                 robot_radii=rng.uniform(0.3, 0.6, n), detection_radii=rng.uniform(2, 4, n),
                 obstacles=np.array([[0.0, 3.0, 1.0], [4.0, -2.0, 0.5]]),
                 walls=np.array([[-6.0, 5.0, 6.0, 5.0]]), wall_thickness=np.array([0.2]))  # fmt: skip
    w = World(cfg)
    assert not w.scalar
    w.reset(0)
    w.fallen[3] = True
    w.firmware.active[5] = True
    mine = w._detect_all()
    theirs = [w._detect(i) for i in range(n)]
    assert sum(len(d) for d in mine) > n  # robots and objects were seen
    for a, b in zip(mine, theirs, strict=True):
        assert a.shape == b.shape and a.tobytes() == b.tobytes()


def test_the_broad_phase_minima_are_the_whole_tables_minima():
    """Between range-sensor scans the scalar step computes only the pairs that can hold the
    minimum (plant.clearances): the same floats as the minima over the whole tables, with
    still and moving obstacles and walls, robots moving far between scans."""
    from model.trajectory import Motion
    from plant.clearances import FloatClearances
    from plant.obstacles import Surroundings

    rng = np.random.default_rng(11)
    for moving in (False, True):
        motions = (None, Motion.along([[1.0, -2.0], [1.0, 2.0]], 0.5, "reverse")) if moving else ()
        sur = Surroundings(np.array([[0.0, 3.0, 1.0], [1.0, -2.0, 0.3]]), motions,
                           np.array([[-3.0, -1.2, 3.0, -1.2]]), np.array([0.2]))  # fmt: skip
        r = [0.5, 0.4, 0.3]
        fc, whole = FloatClearances(sur, r), FloatClearances(sur, r)
        pos = rng.uniform(-4, 4, (3, 2))
        fc.full(pos.tolist())
        for k in range(2000):
            pos += rng.normal(scale=0.05 if k % 300 else 2.0, size=(3, 2))  # now and then a jump
            sur.move_to(0.01 * k)
            rows = [[x, y, 0.0] for x, y in pos.tolist()]
            c_obs, c_rob = whole.full(pos.tolist())
            lo_obs, lo_rob = fc.minima(rows)
            assert lo_obs == min(map(min, c_obs)) and lo_rob == min(map(min, c_rob))
            if k % 10 == 0:
                fc.full(pos.tolist())  # a scan: the rows are taken anew


def test_noise_drawn_in_batches_is_the_stream_drawn_sample_by_sample():
    std = np.sqrt(np.array([1e-4, 4e-4]) / 0.01)
    noise = BandLimitedNoise(np.array([1e-4, 4e-4]), 0.01, np.random.default_rng(3), 3)
    rng = np.random.default_rng(3)
    for k in range(300):  # past several batches; floats and arrays alike
        t = k * 0.005
        rows = noise.rows(t)
        if k % 2 == 0:
            expected = rng.standard_normal((3, 2)) * std
        assert noise(t).tobytes() == expected.tobytes() and rows == expected.tolist()
