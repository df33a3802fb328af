"""The world: robots, obstacles, uncertainties and collisions, behind reset/step.

Gymnasium-like and bus-agnostic: ``reset(seed)`` returns the first
observation, ``step(torques)`` holds each robot's wheel torques for one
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
is, is counted, and from then on is an obstacle for the others.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm

from bus.messages import Detected
from model.robot import RobotParams, linear_model, v_from_torques
from model.robot import torques_from_v as torques_of
from plant.firmware import Firmware, FirmwareConfig
from plant.robot import nonlinear_accelerations
from plant.uncertainty import BandLimitedNoise, Uncertainty, theta_matrix

OBSTACLE, ROBOT, FALLEN_ROBOT, INERT_ROBOT = (
    Detected.OBSTACLE, Detected.ROBOT, Detected.FALLEN_ROBOT, Detected.INERT_ROBOT,
)  # fmt: skip
_NO_DETECTIONS = np.zeros((0, 5))
_NO_DETECTIONS.flags.writeable = False


@dataclass(frozen=True)
class WorldConfig:
    """What the plant needs to know about the world."""

    initial_states: np.ndarray  # (n, 6) eq. 2 states
    initial_positions: np.ndarray  # (n, 2) planar x, y
    robot_radii: np.ndarray  # (n,)
    detection_radii: np.ndarray  # (n,)
    obstacles: np.ndarray  # (q, 3): x, y, radius
    params: RobotParams = RobotParams()
    uncertainty: Uncertainty = Uncertainty()
    model: str = "linear"
    control_period: float = 0.005
    physics_dt: float = 0.001
    fall_angle: float = 0.6  # rad
    detect_every: int = 1  # ticks between range-sensor scans (the agents' protocol period)
    firmware: FirmwareConfig = FirmwareConfig()
    wheel_torque_max: float = np.inf  # N m per wheel: the motors cannot give more

    @property
    def n_robots(self) -> int:
        return len(self.initial_states)

    @property
    def substeps(self) -> int:
        return int(round(self.control_period / self.physics_dt))


@dataclass(frozen=True)
class Event:
    """Something that happened in the world at time t."""

    t: float
    tick: int
    kind: str  # "collision", "fall", "firmware_on", "firmware_off"
    robot: int
    other: int  # obstacle index, robot index, or -1
    other_kind: str  # "obstacle", "robot", ""
    distance: float  # surface-to-surface clearance (negative: overlap)


@dataclass
class Observation:
    """What every robot senses after a step."""

    tick: int
    t: float
    states: np.ndarray  # (n, 8): x, y, p, theta, p_dot, theta_dot, psi, psi_dot
    fallen: np.ndarray  # (n,) bool
    detections: list[np.ndarray]  # per robot (k, 5): kind, id, x, y, radius; empty between scans
    firmware: np.ndarray  # (n,) bool: the onboard loop holds the robot (no brain's command)


@dataclass
class WorldStats:
    collisions: int = 0
    falls: int = 0
    min_clearance: float = np.inf
    min_clearance_obstacle: float = np.inf
    min_clearance_robot: float = np.inf
    events: list[Event] = field(default_factory=list)


class World:
    """The robots and obstacles of one scenario."""

    def __init__(self, config: WorldConfig):
        if abs(config.substeps * config.physics_dt - config.control_period) > 1e-12:
            raise ValueError("control_period must be a whole multiple of physics_dt")
        self.config = config
        A, B = linear_model(config.params)
        self._A, self._B = A, B
        dt = config.physics_dt
        aug = np.zeros((8, 8))
        aug[:6, :6], aug[:6, 6:] = A, B
        phi = expm(aug * dt)
        self._PhiT = phi[:6, :6].T.copy()
        self._GammaT = phi[:6, 6:].T.copy()
        self.reset(0)

    # -- the Gymnasium-like API -------------------------------------------------
    def reset(self, seed: int) -> Observation:
        cfg = self.config
        self.tick = 0
        self.t = 0.0
        self.X = np.array(cfg.initial_states, dtype=float).copy()
        self.pos = np.array(cfg.initial_positions, dtype=float).copy()
        self.fallen = np.zeros(cfg.n_robots, dtype=bool)
        self.stats = WorldStats()
        unc = cfg.uncertainty
        self._noise = BandLimitedNoise(
            np.array(unc.noise_power),
            unc.noise_sample_time,
            np.random.default_rng([seed, 0xD17A]),
            cfg.n_robots,
        )
        self._w = np.array(unc.w, dtype=float)
        self._noise_on = any(unc.noise_power)
        self._bias = np.array(unc.delta_bias, dtype=float)
        self._bias_on = bool(np.any(self._bias))
        self._touching: set[tuple[int, str, int]] = set()
        self.firmware = Firmware(cfg.firmware, cfg.n_robots)
        self._update_contacts()
        return self.observe()

    def step(self, torques: np.ndarray, fresh: np.ndarray | None = None) -> Observation:
        """Hold wheel torques ``(n, 2)`` = [C_L, C_R] for one control period.

        ``fresh`` marks the robots whose command arrived for this step (default:
        all); a robot without one for ``firmware.timeout_s`` is held by its
        firmware (:mod:`plant.firmware`). Wheel torques are clipped at the motors'
        limit.
        """
        cfg = self.config
        fw = self.firmware
        was = fw.active.copy()
        fw.commanded(np.ones(cfg.n_robots, dtype=bool) if fresh is None else fresh, self.t)
        limit = cfg.wheel_torque_max
        wheels = np.asarray(torques, dtype=float)
        if limit < np.inf:
            wheels = np.clip(wheels, -limit, limit)
        v = v_from_torques(wheels)
        fw.apply(v, self.X, self.t)
        if limit < np.inf and fw.active.any():
            v = v_from_torques(np.clip(torques_of(v), -limit, limit))
        if (fw.active != was).any():
            for i in np.flatnonzero(fw.active != was):
                kind = "firmware_on" if fw.active[i] else "firmware_off"
                self.stats.events.append(Event(self.t, self.tick, kind, int(i), -1, "", 0.0))
        v[self.fallen] = 0.0
        for _ in range(cfg.substeps):
            applied = self._applied(v, self.t)
            if cfg.model == "linear":
                self._step_linear(applied, cfg.physics_dt)
            else:
                self._step_nonlinear(applied, cfg.physics_dt)
            self.t = (self.tick * cfg.substeps + _ + 1) * cfg.physics_dt
        self.tick += 1
        self.t = self.tick * cfg.control_period
        self._check_falls()
        self._update_contacts()
        return self.observe()

    def observe(self) -> Observation:
        states = np.concatenate([self.pos, self.X], axis=1)
        n = len(self.X)
        if self.tick % self.config.detect_every == 0:
            detections = [self._detect(i) for i in range(n)]
        else:
            detections = [_NO_DETECTIONS] * n
        return Observation(self.tick, self.t, states, self.fallen.copy(), detections,
                           self.firmware.active.copy())  # fmt: skip

    # -- physics ----------------------------------------------------------------
    def _applied(self, v: np.ndarray, t: float) -> np.ndarray:
        unc = self.config.uncertainty
        applied = v * self._w
        if unc.theta:
            applied = applied + self.X @ theta_matrix(unc.theta, t)
        if self._noise_on:
            applied = applied + self._noise(t)
        if self._bias_on:
            applied = applied + self._bias
        applied[self.fallen] = 0.0
        return applied

    def _step_linear(self, applied: np.ndarray, dt: float) -> None:
        X0 = self.X
        X1 = X0 @ self._PhiT + applied @ self._GammaT
        X1[self.fallen] = X0[self.fallen]
        self._move_planar(X0, X1, dt)
        self.X = X1

    def _step_nonlinear(self, applied: np.ndarray, dt: float) -> None:
        params = self.config.params

        def deriv(X: np.ndarray) -> np.ndarray:
            p_dd, th_dd, psi_dd = nonlinear_accelerations(params, X, applied)
            return np.stack([X[:, 2], X[:, 3], p_dd, th_dd, X[:, 5], psi_dd], axis=1)

        X0 = self.X
        k1 = deriv(X0)
        k2 = deriv(X0 + dt / 2 * k1)
        k3 = deriv(X0 + dt / 2 * k2)
        k4 = deriv(X0 + dt * k3)
        X1 = X0 + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        X1[self.fallen] = X0[self.fallen]
        self._move_planar(X0, X1, dt)
        self.X = X1

    def _move_planar(self, X0: np.ndarray, X1: np.ndarray, dt: float) -> None:
        """x_dot = p_dot cos(psi), y_dot = p_dot sin(psi), trapezoidal rule."""
        v0, v1 = X0[:, 2], X1[:, 2]
        psi0, psi1 = X0[:, 4], X1[:, 4]
        self.pos[:, 0] += 0.5 * dt * (v0 * np.cos(psi0) + v1 * np.cos(psi1))
        self.pos[:, 1] += 0.5 * dt * (v0 * np.sin(psi0) + v1 * np.sin(psi1))

    def _check_falls(self) -> None:
        if np.abs(self.X[:, 1]).max() <= self.config.fall_angle:
            return  # the common case, in one reduction
        tilted = (np.abs(self.X[:, 1]) > self.config.fall_angle) & ~self.fallen
        for i in np.flatnonzero(tilted):
            self.fallen[i] = True
            self.X[i, 2:4] = 0.0
            self.X[i, 5] = 0.0
            self.stats.falls += 1
            self.stats.events.append(Event(self.t, self.tick, "fall", int(i), -1, "", 0.0))

    # -- geometry ---------------------------------------------------------------
    def last_clearances(self) -> tuple[np.ndarray, np.ndarray]:
        """The clearances computed for the current state (no recomputation)."""
        return self._c_obs, self._c_rob

    def clearances(self) -> tuple[np.ndarray, np.ndarray]:
        """Surface-to-surface clearance robot-obstacle (n, q) and robot-robot (n, n)."""
        cfg = self.config
        r = cfg.robot_radii
        obs = cfg.obstacles
        d_obs = np.hypot(
            self.pos[:, None, 0] - obs[None, :, 0], self.pos[:, None, 1] - obs[None, :, 1]
        )
        c_obs = d_obs - r[:, None] - obs[None, :, 2]
        diff = self.pos[:, None, :] - self.pos[None, :, :]
        c_rob = np.hypot(diff[..., 0], diff[..., 1]) - r[:, None] - r[None, :]
        np.fill_diagonal(c_rob, np.inf)
        return c_obs, c_rob

    def _update_contacts(self) -> None:
        c_obs, c_rob = self.clearances()
        self._c_obs, self._c_rob = c_obs, c_rob
        st = self.stats
        lo_obs = float(c_obs.min()) if c_obs.size else np.inf
        lo_rob = float(c_rob.min()) if len(self.X) > 1 else np.inf
        st.min_clearance_obstacle = min(st.min_clearance_obstacle, lo_obs)
        st.min_clearance_robot = min(st.min_clearance_robot, lo_rob)
        st.min_clearance = min(st.min_clearance_obstacle, st.min_clearance_robot)
        if lo_obs >= 0 and lo_rob >= 0 and not self._touching:
            return  # nothing overlaps, nothing did: the common case
        touching: set[tuple[int, str, int]] = set()
        for i, k in zip(*np.nonzero(c_obs < 0)):
            touching.add((int(i), "obstacle", int(k)))
        for i, j in zip(*np.nonzero(c_rob < 0)):
            if i < j:
                touching.add((int(i), "robot", int(j)))
        # A collision is counted once, when a pair starts to overlap.
        for i, kind, k in sorted(touching - self._touching):
            dist = c_obs[i, k] if kind == "obstacle" else c_rob[i, k]
            st.collisions += 1
            st.events.append(Event(self.t, self.tick, "collision", i, k, kind, float(dist)))
        self._touching = touching

    def _detect(self, i: int) -> np.ndarray:
        """Objects inside robot i's detection range (R + r_ob from their centre, eq. 7)."""
        cfg = self.config
        R = cfg.detection_radii[i]
        obs = cfg.obstacles
        r = cfg.robot_radii
        # Clearances cached by _update_contacts: centre distance = clearance + r_i + r_ob.
        d_obs = self._c_obs[i] + r[i] + obs[:, 2]
        seen_obs = np.flatnonzero(d_obs <= R + obs[:, 2])
        d_rob = self._c_rob[i] + r[i] + r
        seen_rob = np.flatnonzero(d_rob <= R + r)
        out = np.empty((len(seen_obs) + len(seen_rob), 5))
        k = len(seen_obs)
        out[:k, 0] = OBSTACLE
        out[:k, 1] = seen_obs
        out[:k, 2:] = obs[seen_obs]
        out[k:, 0] = np.where(
            self.fallen[seen_rob],
            FALLEN_ROBOT,
            np.where(self.firmware.active[seen_rob], INERT_ROBOT, ROBOT),
        )
        out[k:, 1] = seen_rob
        out[k:, 2:4] = self.pos[seen_rob]
        out[k:, 4] = r[seen_rob]
        return out
