"""The world: robots, obstacles, uncertainties and collisions, behind reset/step.

Gymnasium-like and bus-agnostic: ``reset(seed)`` returns the first
observation, ``step(torques, fresh)`` holds each robot's wheel torques for one
control period and returns the next. Deterministic for a given seed.

Integration (a fixed internal step ``physics_dt`` independent of the control
period):

* ``model = "linear"`` (eq. 2): exact zero-order-hold discretisation of (A, B)
  over ``physics_dt``. It is exact for the held torques, so the step size only
  matters for the time-varying uncertainty (held over one internal step) and
  for the planar kinematics (trapezoidal rule on p_dot cos psi, p_dot sin psi).
* ``model = "nonlinear"`` (eq. 1 with sin/cos kept): classical RK4 on the full
  state, since there is no closed-form step.

A robot whose tilt |theta| passes ``fall_angle`` has fallen: it stops where it
is, is counted, and from then on is an obstacle for the others. A robot whose
commands stop is held by its firmware (:mod:`plant.firmware`). Wheel torques
are clipped at the motors' limit.

Obstacles are discs, still or moving (:class:`model.trajectory.Motion`: a velocity or
waypoints); walls are segments with a thickness. **Contacts** (:mod:`plant.contacts`,
docs/safety.md): a robot cannot enter an obstacle, a wall or another robot. After every
control period the overlaps the step made are removed along the contact normal (the
tangential motion is kept) and the wheel speed loses the closing part; each new contact is
a collision event with its time, pair and approach speed. The broad phase is the
clearances the world computes every tick anyway: when nothing overlaps and nothing was
touching, the resolver is not called at all (the common case costs nothing extra).

The step runs once per control tick for the whole team: every robot's state
lives in one (n, 8) array ``[x, y, p, theta, p_dot, theta_dot, psi, psi_dot]``
and each stage is a handful of array operations whatever the team size. For
small teams of the linear model (``SCALAR_UP_TO`` robots) the same formulas run
robot by robot on Python floats instead: a numpy call on a 3-row array costs
more than the arithmetic it does, and this loop is the simulation's hot path.
``tests/test_world.py`` checks that both agree.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from bus.messages import Detected
from model.discrete import zoh
from model.robot import linear_model
from plant.clearances import FloatClearances
from plant.contacts import ContactResolver
from plant.firmware import Firmware
from plant.interface import Event, Observation, WorldConfig, WorldStats
from plant.obstacles import Surroundings
from plant.robot import nonlinear_accelerations
from plant.uncertainty import BandLimitedNoise

OBSTACLE, ROBOT, FALLEN_ROBOT, INERT_ROBOT, WALL = (
    Detected.OBSTACLE, Detected.ROBOT, Detected.FALLEN_ROBOT, Detected.INERT_ROBOT, Detected.WALL,
)  # fmt: skip
_NO_DETECTIONS = np.zeros((0, 5))
_NO_DETECTIONS.flags.writeable = False
_NO_WALLS = np.zeros((0, 6))
_NO_WALLS.flags.writeable = False
# v = [C_L + C_R, C_L - C_R] = torques @ _WHEELS_TO_V
_WHEELS_TO_V = np.array([[1.0, 1.0], [1.0, -1.0]])
_V_TO_WHEELS = np.array([[0.5, 0.5], [0.5, -0.5]])
SCALAR_UP_TO = 12  # robots: above this the vectorised step is cheaper


class World:
    """The robots and obstacles of one scenario."""

    def __init__(self, config: WorldConfig):
        if abs(config.substeps * config.physics_dt - config.control_period) > 1e-12:
            raise ValueError("control_period must be a whole multiple of physics_dt")
        self.config = config
        A, B = linear_model(config.params)
        Phi, Gamma = zoh(A, B, config.physics_dt)
        # The ZOH step on the eq. 2 part of the (n, 8) state; x, y are carried over and then
        # advanced by the planar kinematics.
        self._PhiT = np.eye(8)
        self._PhiT[2:, 2:] = Phi.T
        self._GammaT = np.zeros((2, 8))
        self._GammaT[:, 2:] = Gamma.T
        unc = config.uncertainty
        # theta(t)^T X, entry by entry: (state column in S, channel, amplitude, omega, phase).
        self._theta = [(t.state + 2, t.channel, t.amplitude, t.omega, t.phase) for t in unc.theta]
        r = np.asarray(config.robot_radii, dtype=float)
        self._r = r
        self._r_list = r.tolist()
        self._reach_rob = r[:, None] + r[None, :]
        self._walls = (np.asarray(config.walls, dtype=float).reshape(-1, 4),
                       np.asarray(config.wall_thickness, dtype=float).reshape(-1))  # fmt: skip
        # The scalar step writes the ZOH out with eq. 2's structure: p and psi do not act on
        # the dynamics (A's columns 0 and 4 are zero) and yaw is driven by the second input
        # alone. Any other structure takes the vectorised step.
        zero = [(r, 0) for r in range(1, 6)] + [(r, c) for r in (0, 1, 2, 3) for c in (4, 5)]
        zero += [(r, c) for r in (4, 5) for c in (0, 1, 2, 3)] + [(5, 4)]
        structured = all(Phi[r, c] == 0.0 for r, c in zero) and not Gamma[:4, 1].any()
        structured = structured and not Gamma[4:, 0].any()
        self.scalar = config.model == "linear" and config.n_robots <= SCALAR_UP_TO and structured
        self._Phi = [[float(v) for v in row] for row in Phi]
        self._Gamma = [[float(v) for v in row] for row in Gamma]
        # The clearances of the current state: lists (scalar step) or arrays, kept by _measure.
        self._c_obs: list[list[float]] | np.ndarray = []
        self._c_rob: list[list[float]] | np.ndarray = []
        self._c_arrays: tuple[np.ndarray, np.ndarray] | None = None
        self._c_stale = False  # the scalar step kept only the minima of the current state
        # The states as floats (rows of 8) and the array they are (the scalar step reads them
        # instead of converting the array again; an array changed in place drops them).
        self._rows: list[list[float]] = []
        self._rows_of: np.ndarray | None = None
        self.reset(0)

    # -- the Gymnasium-like API -------------------------------------------------
    def reset(self, seed: int) -> Observation:
        cfg = self.config
        n = cfg.n_robots
        self.tick = 0
        self.t = 0.0
        self.S = np.concatenate(
            [
                np.asarray(cfg.initial_positions, dtype=float),
                np.asarray(cfg.initial_states, dtype=float),
            ],
            axis=1,
        )
        self.fallen = np.zeros(n, dtype=bool)
        self.stats = WorldStats()
        unc = cfg.uncertainty
        self._noise = BandLimitedNoise(
            np.array(unc.noise_power),
            unc.noise_sample_time,
            np.random.default_rng([seed, 0xD17A]),
            n,
        )
        self._w = np.array(unc.w, dtype=float)
        self._w_on = bool(np.any(self._w != 1.0))
        self._noise_on = any(unc.noise_power)
        self._bias = np.array(unc.delta_bias, dtype=float)
        self._bias_on = bool(np.any(self._bias))
        self._scalar_constants()
        self.surroundings = Surroundings(cfg.obstacles, cfg.obstacle_motions, *self._walls)
        self.contacts = ContactResolver(self._r, *self._walls)
        self._float = FloatClearances(self.surroundings, self._r_list)
        self.firmware = Firmware(cfg.firmware, n)
        # Per robot the wheel torques [C_L, C_R] its motor driver applied over the last step:
        # the brain's command within the torque limit, or the firmware's (the driver's
        # setpoints, which the drive reports; eq. 10's w, theta and delta act after them).
        self.applied: list[tuple[float, float]] = [(0.0, 0.0)] * n
        self._all_fresh = np.ones(n, dtype=bool)
        self._update_contacts(None)
        return self.observe()

    @property
    def X(self) -> np.ndarray:
        """The eq. 2 states (n, 6), a view."""
        return self.S[:, 2:]

    @property
    def pos(self) -> np.ndarray:
        """The planar positions (n, 2), a view."""
        return self.S[:, :2]

    def step(
        self,
        torques: np.ndarray | Sequence[Sequence[float]],
        fresh: np.ndarray | list[bool] | None = None,
    ) -> Observation:
        """Hold wheel torques ``(n, 2)`` = [C_L, C_R] for one control period.

        ``fresh`` marks the robots whose command arrived for this step (default:
        all); a robot without one for ``firmware.timeout_s`` is held by its
        firmware.
        """
        cfg = self.config
        fw = self.firmware
        switched = fw.update(self._all_fresh if fresh is None else fresh, self.t)
        if self.scalar and not fw.any_active and not switched:
            return self._step_small(torques)
        wheels = np.asarray(torques, dtype=float)
        limit = cfg.wheel_torque_max
        if limit < np.inf:
            wheels = np.clip(wheels, -limit, limit)
        v = wheels @ _WHEELS_TO_V
        if fw.any_active:
            fw.apply(v, self.S[:, 2:])
            held = v @ _V_TO_WHEELS
            if limit < np.inf:
                held = np.clip(held, -limit, limit)
                v = held @ _WHEELS_TO_V
            wheels = np.where(fw.active[:, None], held, wheels)  # the brain's where it drives
        for i in switched:
            kind = "firmware_on" if fw.active[i] else "firmware_off"
            self.stats.events.append(Event(self.t, self.tick, kind, int(i), -1, "", 0.0))
        any_fallen = self.stats.falls > 0
        if any_fallen:
            v[self.fallen] = 0.0
            wheels = np.where(self.fallen[:, None], 0.0, wheels)
        self.applied = [(a, b) for a, b in wheels.tolist()]
        before = self.S[:, :2].copy()
        dt = cfg.physics_dt
        if self.scalar:
            self._step_scalar(v.tolist(), dt)
        else:
            for sub in range(cfg.substeps):
                applied = self._applied(v, self.tick * cfg.control_period + sub * dt)
                if any_fallen:
                    applied[self.fallen] = 0.0
                if cfg.model == "linear":
                    S1 = self.S @ self._PhiT + applied @ self._GammaT
                else:
                    S1 = self._rk4(applied, dt)
                self._move_planar(self.S, S1, dt)
                if any_fallen:
                    S1[self.fallen] = self.S[self.fallen]
                self.S = S1
        self.tick += 1
        self.t = self.tick * cfg.control_period
        self.surroundings.move_to(self.t)
        self._check_falls()
        self._update_contacts(before)
        return self.observe()

    def _step_small(self, torques: np.ndarray | Sequence[Sequence[float]]) -> Observation:
        """:meth:`step` of a small team (``self.scalar``) with no firmware in the loop, on
        Python floats from the torques to the clearances: the same arithmetic as the general
        path (clip, v = [C_L + C_R, C_L - C_R], the scalar ZOH), without a numpy call on a
        3-row array at every stage."""
        cfg = self.config
        limit = cfg.wheel_torque_max
        rows = torques.tolist() if isinstance(torques, np.ndarray) else torques
        # v = [C_L + C_R, C_L - C_R]: exact, the products by +-1 of _WHEELS_TO_V.
        if limit < math.inf:
            lo = -limit
            applied = []
            for a, b in rows:
                a = lo if a < lo else limit if a > limit else a  # min(max(a, lo), limit)
                b = lo if b < lo else limit if b > limit else b
                applied.append((a, b))
        else:
            applied = [(a, b) for a, b in rows]
        if self.stats.falls:  # a fallen robot's drivers apply nothing, as in the general path
            applied = [(0.0, 0.0) if down else pair
                       for pair, down in zip(applied, self.fallen.tolist())]  # fmt: skip
        self.applied = applied
        v = [(a + b, a - b) for a, b in applied]
        before = self.S  # _step_scalar makes a new array: this one keeps the positions
        S = self._step_scalar(v, cfg.physics_dt)
        self.tick += 1
        self.t = self.tick * cfg.control_period
        if self.surroundings.moving:
            self.surroundings.move_to(self.t)
        fall = cfg.fall_angle
        for s in S:
            if s[3] > fall or s[3] < -fall:
                self._check_falls()
                S = self._rows = self.S.tolist()
                self._rows_of = self.S
                break
        if self._update_contacts(before, S):
            S = self._rows = self.S.tolist()  # moved out of a contact
            self._rows_of = self.S
        # The observation's states are this step's new array (no step changes an array it
        # handed out: each makes a new one).
        return self.observe(S, self.S)

    def observe(
        self, rows: list[list[float]] | None = None, states: np.ndarray | None = None
    ) -> Observation:
        """What every robot senses now; ``rows``: the states as floats, if the caller has
        them (they become the observation's ``rows``: do not modify them afterwards);
        ``states``: the array to hand out as they are (default: a copy of the states)."""
        n = len(self.S)
        walls = [_NO_WALLS] * n
        if self.tick % self.config.detect_every == 0:
            if self.scalar:
                detections = [self._detect(i) for i in range(n)]
            else:
                detections = self._detect_all()
            if self.surroundings.m:
                walls = [self._visible_walls(i) for i in range(n)]
        else:
            detections = [_NO_DETECTIONS] * n
        S = self.S.copy() if states is None else states
        return Observation(self.tick, self.t, S, self.fallen.copy(), detections,
                           self.firmware.active.copy(), walls, rows)  # fmt: skip

    # -- physics ----------------------------------------------------------------
    def _applied(self, v: np.ndarray, t: float) -> np.ndarray:
        """v_applied = w v + theta(t)^T X + delta(t) (eq. 10, plant/uncertainty.py)."""
        applied = v * self._w if self._w_on else v.copy()
        S = self.S
        for col, ch, amp, omega, phase in self._theta:
            applied[:, ch] += (amp * math.sin(omega * t + phase)) * S[:, col]
        if self._noise_on:
            applied += self._noise(t)
        if self._bias_on:
            applied += self._bias
        return applied

    def _scalar_constants(self) -> None:
        """What :meth:`_step_scalar` multiplies by, unpacked once per reset (not per step):
        eq. 2's non-zero ZOH entries, eq. 10's w and bias, theta(t)'s terms per channel."""
        (p00, p01, p02, p03, _, _), (_, p11, p12, p13, _, _), (_, p21, p22, p23, _, _), (
            _, p31, p32, p33, _, _), (_, _, _, _, p44, p45), (_, _, _, _, _, p55) = self._Phi  # fmt: skip
        g0, g1, g2, g3 = (row[0] for row in self._Gamma[:4])
        g4, g5 = (row[1] for row in self._Gamma[4:])
        self._zoh = (p00, p01, p02, p03, p11, p12, p13, p21, p22, p23, p31, p32, p33, p44, p45,
                     p55, g0, g1, g2, g3, g4, g5)  # fmt: skip
        w0, w1 = (float(x) for x in self._w)
        b0, b1 = (float(x) for x in self._bias) if self._bias_on else (0.0, 0.0)
        self._wb = (w0, w1, b0, b1)
        # theta(t)^T X per channel, in the order of the terms (the sums' order is kept).
        self._theta_by_channel = tuple(
            tuple((col, amp, omega, phase) for col, c, amp, omega, phase in self._theta if c == ch)
            for ch in (0, 1)
        )

    def _step_scalar(self, v: Sequence[Sequence[float]], dt: float) -> list[list[float]]:
        """The linear step of every robot on Python floats: the same formulas as the
        vectorised path (eq. 10's uncertainty, eq. 2's ZOH, the trapezoidal planar rule),
        without the terms eq. 2's structure makes zero."""
        cfg = self.config
        # Typed, so that the compiled build does float arithmetic in C (an array's tolist()
        # is Any, and Any made every product below a Python object's): the same doubles.
        S: list[list[float]] = self._rows if self._rows_of is self.S else self.S.tolist()
        fallen = self.fallen.tolist() if self.stats.falls else None
        (p00, p01, p02, p03, p11, p12, p13, p21, p22, p23, p31, p32, p33, p44, p45, p55,
         g0, g1, g2, g3, g4, g5) = self._zoh  # fmt: skip
        w0, w1, b0, b1 = self._wb
        th0, th1 = self._theta_by_channel
        half = 0.5 * dt
        t0 = self.tick * cfg.control_period
        noise_on = self._noise_on
        for sub in range(cfg.substeps):
            t = t0 + sub * dt
            theta0 = [(col, amp * math.sin(omega * t + phase)) for col, amp, omega, phase in th0]
            theta1 = [(col, amp * math.sin(omega * t + phase)) for col, amp, omega, phase in th1]
            noise = self._noise.rows(t) if noise_on else None
            new = []  # new rows: a row handed out (Observation.rows) is never changed
            for i, s in enumerate(S):
                if fallen is not None and fallen[i]:
                    new.append(s)
                    continue
                vi = v[i]
                a0 = vi[0] * w0
                a1 = vi[1] * w1
                for col, gain in theta0:
                    a0 += gain * s[col]
                for col, gain in theta1:
                    a1 += gain * s[col]
                if noise is not None:
                    ni = noise[i]
                    a0 += ni[0]
                    a1 += ni[1]
                a0 += b0
                a1 += b1
                x, y, x0, x1, x2, x3, x4, x5 = s
                n2 = p21 * x1 + p22 * x2 + p23 * x3 + g2 * a0
                n4 = p44 * x4 + p45 * x5 + g4 * a1
                new.append([
                    x + half * (x2 * math.cos(x4) + n2 * math.cos(n4)),
                    y + half * (x2 * math.sin(x4) + n2 * math.sin(n4)),
                    p00 * x0 + p01 * x1 + p02 * x2 + p03 * x3 + g0 * a0,
                    p11 * x1 + p12 * x2 + p13 * x3 + g1 * a0,
                    n2,
                    p31 * x1 + p32 * x2 + p33 * x3 + g3 * a0,
                    n4,
                    p55 * x5 + g5 * a1,
                ])  # fmt: skip
            S = new
        self.S = np.array(S)
        self._rows, self._rows_of = S, self.S
        return S

    def _rk4(self, applied: np.ndarray, dt: float) -> np.ndarray:
        params = self.config.params

        def deriv(X: np.ndarray) -> np.ndarray:
            p_dd, th_dd, psi_dd = nonlinear_accelerations(params, X, applied)
            return np.stack([X[:, 2], X[:, 3], p_dd, th_dd, X[:, 5], psi_dd], axis=1)

        X0 = self.S[:, 2:]
        k1 = deriv(X0)
        k2 = deriv(X0 + dt / 2 * k1)
        k3 = deriv(X0 + dt / 2 * k2)
        k4 = deriv(X0 + dt * k3)
        S1 = self.S.copy()
        S1[:, 2:] = X0 + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return S1

    @staticmethod
    def _move_planar(S0: np.ndarray, S1: np.ndarray, dt: float) -> None:
        """x_dot = p_dot cos(psi), y_dot = p_dot sin(psi), trapezoidal rule (into S1)."""
        v0, v1 = S0[:, 4], S1[:, 4]
        psi0, psi1 = S0[:, 6], S1[:, 6]
        half = 0.5 * dt
        S1[:, 0] = S0[:, 0] + half * (v0 * np.cos(psi0) + v1 * np.cos(psi1))
        S1[:, 1] = S0[:, 1] + half * (v0 * np.sin(psi0) + v1 * np.sin(psi1))

    def _check_falls(self) -> None:
        theta = self.S[:, 3]
        if np.abs(theta).max() <= self.config.fall_angle:
            return  # the common case, in one reduction
        tilted = (np.abs(theta) > self.config.fall_angle) & ~self.fallen
        self._rows_of = None  # the array may change in place
        for i in np.flatnonzero(tilted):
            self.fallen[i] = True
            self.S[i, 4:6] = 0.0
            self.S[i, 7] = 0.0
            self.stats.falls += 1
            self.stats.events.append(Event(self.t, self.tick, "fall", int(i), -1, "", 0.0))

    # -- geometry and contacts -----------------------------------------------------------
    def clearances(self) -> tuple[np.ndarray, np.ndarray]:
        """Surface-to-surface clearance robot-object (n, q + m: the obstacles, then the
        walls) and robot-robot (n, n), computed now."""
        pos = self.S[:, :2]
        c_obs = self.surroundings.clearances(pos, self._r)
        # dx^2 + dy^2 as two planes: the sum over a last axis of 2 is the same addition,
        # slower (numpy's reduction over a short axis).
        x, y = pos[:, 0], pos[:, 1]
        dx = x[:, None] - x[None, :]
        dy = y[:, None] - y[None, :]
        c_rob = np.sqrt(dx * dx + dy * dy) - self._reach_rob
        np.fill_diagonal(c_rob, np.inf)
        return c_obs, c_rob

    def last_clearances(self) -> tuple[np.ndarray, np.ndarray]:
        """The clearances computed for the current state (no recomputation): robot-object
        (n, q + m: obstacles, then walls) and robot-robot (n, n)."""
        if self._c_arrays is None:
            self._whole()
            n, k = len(self.S), self.surroundings.q + self.surroundings.m
            self._c_arrays = (np.array(self._c_obs, dtype=float).reshape(n, k),
                              np.array(self._c_rob, dtype=float).reshape(n, n))  # fmt: skip
        return self._c_arrays

    def _whole(self) -> None:
        """The scalar step's whole tables of the current state, where it kept only their
        minima (the same floats as computed at that step)."""
        if self._c_stale:
            self._c_obs, self._c_rob = self._float.full(self.S[:, :2].tolist())
            self._c_stale = False

    def _measure(self, rows: list[list[float]] | None = None) -> tuple[float, float]:
        """Compute and cache the clearances; their minima (objects, robots). ``rows``: the
        states now as Python floats, when the caller has them (the scalar step): then,
        between range-sensor scans, only the minima are computed (:mod:`plant.clearances`)
        and the tables when asked for."""
        if self.scalar:
            if rows is not None and self.tick % self.config.detect_every:
                self._c_stale, self._c_arrays = True, None
                return self._float.minima(rows)
            pos = self.S[:, :2].tolist() if rows is None else [(s[0], s[1]) for s in rows]
            c_obs, c_rob = self._float.full(pos)
            self._c_obs, self._c_rob, self._c_arrays, self._c_stale = c_obs, c_rob, None, False
            # Every row has the q + m objects; the minimum of the row minima is exact.
            lo_obs = min(map(min, c_obs)) if c_obs and c_obs[0] else math.inf
            lo_rob = min(map(min, c_rob)) if len(c_rob) > 1 else math.inf
        else:
            a_obs, a_rob = self.clearances()
            self._c_obs, self._c_rob = a_obs, a_rob
            self._c_arrays = (a_obs, a_rob)
            lo_obs = float(a_obs.min()) if a_obs.size else math.inf
            lo_rob = float(a_rob.min()) if len(a_rob) > 1 else math.inf
        return lo_obs, lo_rob

    def _update_contacts(
        self, before: np.ndarray | None, rows: list[list[float]] | None = None
    ) -> bool:
        """Resolve the contacts of the step that started at ``before`` (positions first: its
        states or positions), count the new ones, and keep the clearances. The broad phase
        is the clearances themselves: nothing overlapping and nothing touching, the resolver
        is not called. ``rows``: the states now as Python floats, when the caller has them.
        True: the resolver ran (the state changed)."""
        st = self.stats
        lo_obs, lo_rob = self._measure(rows)
        resolved = False
        if before is None:
            self._initial_overlaps(lo_obs, lo_rob)
        elif lo_obs < 0 or lo_rob < 0 or self.contacts.touching:
            self._resolve(before[:, :2])
            lo_obs, lo_rob = self._measure()
            resolved = True
        self.last_minima = (lo_obs, lo_rob)  # of last_clearances(): robot-object, robot-robot
        if lo_obs < st.min_clearance_obstacle:
            st.min_clearance_obstacle = lo_obs
        if lo_rob < st.min_clearance_robot:
            st.min_clearance_robot = lo_rob
        st.min_clearance = min(st.min_clearance_obstacle, st.min_clearance_robot)
        return resolved

    def _resolve(self, before: np.ndarray) -> None:
        """plant.contacts on this step: positions out of every overlap, wheel speeds without
        the closing part, wheel travel with the displacement removed; new contacts counted."""
        S, sur = self.S, self.surroundings
        self._rows_of = None  # changed in place
        res = self.contacts.resolve(before, S[:, :2], S[:, 6], S[:, 4], sur.discs,
                                    sur.velocities, self.fallen)  # fmt: skip
        S[:, :2] = res.positions
        S[:, 4] = res.p_dot
        S[:, 2] += res.p_shift
        for e in res.events:
            if e.new:
                self.stats.collisions += 1
                self.stats.events.append(Event(self.t, self.tick, "collision", e.robot, e.other,
                                               e.other_kind, -e.penetration, e.approach_speed))  # fmt: skip

    def _initial_overlaps(self, lo_obs: float, lo_rob: float) -> None:
        """Robots that start overlapping something: one collision each (``formation check``
        warns); the contact is continuing from then on, so the first step's push is not a
        second one."""
        self.contacts.reset()
        if lo_obs >= 0 and lo_rob >= 0:
            return
        c_obs, c_rob = self.last_clearances()
        q = self.surroundings.q
        for i, k in zip(*np.nonzero(c_obs < 0)):
            kind, other = ("obstacle", int(k)) if k < q else ("wall", int(k) - q)
            self.contacts.touching.add((int(i), kind, other))
        for i, j in zip(*np.nonzero(c_rob < 0)):
            if i < j:
                self.contacts.touching.add((int(i), "robot", int(j)))
        for i, kind, k in sorted(self.contacts.touching):
            dist = c_rob[i, k] if kind == "robot" else c_obs[i, k + (q if kind == "wall" else 0)]
            self.stats.collisions += 1
            self.stats.events.append(Event(self.t, self.tick, "collision", i, k, kind, float(dist)))

    def _detect(self, i: int) -> np.ndarray:
        """Objects inside robot i's detection range (R + r_ob from their centre, eq. 7; a
        wall: its surface within R, reported at its closest point) and the other robots."""
        R = float(self.config.detection_radii[i])
        if self.scalar:
            self._whole()
            row, robots = self._c_obs[i], self._c_rob[i]
        else:
            c_obs, c_rob = self.last_clearances()
            row, robots = c_obs[i].tolist(), c_rob[i].tolist()
        r = self._r_list
        x, y = self.S[i, 0], self.S[i, 1]
        # Clearances cached by _update_contacts: centre distance = clearance + r_i + r_ob.
        rows = self.surroundings.detect(x, y, R, r[i], row)
        fallen, inert = self.fallen, self.firmware.active
        for j, c in enumerate(robots):
            if j != i and c + r[i] <= R:
                kind = FALLEN_ROBOT if fallen[j] else INERT_ROBOT if inert[j] else ROBOT
                rows.append((kind, j, self.S[j, 0], self.S[j, 1], r[j]))
        return np.array(rows, dtype=float).reshape(-1, 5) if rows else _NO_DETECTIONS

    def _detect_all(self) -> list[np.ndarray]:
        """:meth:`_detect` of every robot of a large team: who sees which robot in one array
        comparison (the same c + r_i <= R_i), the rows built from Python floats."""
        c_obs, c_rob = self.last_clearances()
        n = len(self.S)
        R = np.asarray(self.config.detection_radii, dtype=float)
        seen = (c_rob + self._r[:, None]) <= R[:, None]
        np.fill_diagonal(seen, False)
        sees: list[list[int]] = [[] for _ in range(n)]
        for i, j in zip(*(a.tolist() for a in np.nonzero(seen))):  # row-major: j ascending
            sees[i].append(j)
        S, r, R_list = self.S.tolist(), self._r_list, R.tolist()
        fallen, inert = self.fallen.tolist(), self.firmware.active.tolist()
        obj = c_obs.tolist()
        out = []
        for i in range(n):
            x, y = S[i][0], S[i][1]
            rows = self.surroundings.detect(x, y, R_list[i], r[i], obj[i])
            for j in sees[i]:
                kind = FALLEN_ROBOT if fallen[j] else INERT_ROBOT if inert[j] else ROBOT
                rows.append((kind, j, S[j][0], S[j][1], r[j]))
            out.append(np.array(rows, dtype=float).reshape(-1, 5) if rows else _NO_DETECTIONS)
        return out

    def _visible_walls(self, i: int) -> np.ndarray:
        R = float(self.config.detection_radii[i])
        c_obs = self.last_clearances()[0][i].tolist()
        rows = self.surroundings.visible_walls(self.S[i, 0], self.S[i, 1], R, c_obs,
                                               self._r_list[i])  # fmt: skip
        return np.array(rows, dtype=float).reshape(-1, 6) if rows else _NO_WALLS
