"""Contacts: robots that cannot pass through obstacles, walls or each other.

The contact model (docs/safety.md, "Contacts"): kinematic and inelastic.

* **Positions.** After a physics step every overlap is removed by moving the robot
  back along the contact normal, and only along it: the normal part of the step's
  displacement is taken out, the tangential part is kept, so a robot driven at a wall
  slides along it. Obstacles and walls (and robots flagged ``immovable``, e.g. fallen
  ones) do not move; two robots share the correction half and half (equal masses,
  symmetric). Overlaps are resolved by a few projection sweeps (the deepest static
  overlap of each robot first, then the robot pairs), so corners and robots pressed
  together settle too; statics go last so that they always win.
* **Wheel speed.** The planar velocity u = p_dot (cos psi, sin psi) loses the normal
  component that would close a contact (relative to the object's velocity for a moving
  obstacle, half and half for two robots): u' = u - min(0, (u - u_o) . n) n. The
  robot's wheels keep rolling (no longitudinal slip) at the part of u' along the
  heading, p_dot' = u' . (cos psi, sin psi); the part of u' across the heading is
  lateral skid. The wheel travel p moves with the corrected displacement
  (``p_shift``). For eq. 1-2 this is an impulse through the robot's combined centre of
  mass: p_dot jumps, theta_dot does not (:func:`pitch_rate_jump` gives the pitch rate
  jump of a contact at another height).
* **Events.** A pair whose step would overlap is in contact; it is a *new* contact
  (a collision) if it was not in contact at the previous call, else continuing. A pair
  stays in contact while its clearance is below ``release`` m, so a robot sliding
  along a wall makes one event, and a robot that only touches and moves away makes none.

Vectorised over robots with numpy; no scipy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from model.geometry import as_discs, as_walls, disc_distances, wall_distances
from model.robot import RobotParams

OBSTACLE, WALL, ROBOT = "obstacle", "wall", "robot"
_NOMINAL = RobotParams()


@dataclass(frozen=True)
class ContactEvent:
    """One robot touching one object during a step (the caller adds the time)."""

    robot: int
    other: int  # index of the obstacle, wall or robot
    other_kind: str  # "obstacle", "wall" or "robot"
    approach_speed: float  # m/s along the normal before the step was corrected (> 0: closing)
    new: bool  # a new contact (a collision), else a continuing one
    penetration: float  # m, how deep the uncorrected step went (>= 0)


@dataclass
class ContactResult:
    """Corrected robot states after one step, and what touched what."""

    positions: np.ndarray  # (n, 2)
    p_dot: np.ndarray  # (n,) corrected wheel speed (eq. 2's p_dot)
    p_shift: (
        np.ndarray
    )  # (n,) add to the wheel travel p: the displacement removed, along the heading
    events: list[ContactEvent] = field(default_factory=list)
    clearance_obstacles: np.ndarray | None = None  # (n, k) surface-to-surface, at the result
    clearance_walls: np.ndarray | None = None  # (n, m)
    clearance_robots: np.ndarray | None = None  # (n, n), inf on the diagonal

    @property
    def new_contacts(self) -> int:
        return sum(e.new for e in self.events)


def pitch_rate_jump(
    delta_p_dot: np.ndarray,
    contact_height: float | None = None,
    params: RobotParams = _NOMINAL,
) -> np.ndarray:
    """The pitch rate jump that goes with a wheel speed jump ``delta_p_dot`` (eq. 1).

    A horizontal impulse J at height z above the axle changes the generalised momenta of
    eq. 1 (upright): a dp + mL dth = J and mL dp + J_t dth = z J, so
    dth = (z a - mL) / (J_t - z mL) dp. At z = mL / a (about 0.42 m: the robot's combined
    centre of mass, where the contact model applies it) the jump is zero; a bumper at the
    wheel axle (z = 0) tips the body forward when the wheels are stopped. ``None`` is the
    model's height.
    """
    p = params
    mL, Jt = p.m * p.L, p.pendulum_inertia
    z = mL / p.a if contact_height is None else float(contact_height)
    return np.asarray(delta_p_dot, dtype=float) * (z * p.a - mL) / (Jt - z * mL)


class ContactResolver:
    """Resolves contacts step after step and remembers which pairs are touching.

    ``radii (n,)`` are the robots' radii; ``walls (m, 4)`` [x1, y1, x2, y2] with their
    ``thickness`` (one value or one per wall) do not move, so they are given once.
    ``release`` is the clearance (m) above which a touching pair counts as separated;
    ``iterations`` bounds the projection sweeps.
    """

    def __init__(
        self,
        radii: np.ndarray,
        walls=(),
        thickness=0.0,
        release: float = 1e-3,
        iterations: int = 8,
        tolerance: float = 1e-9,
        max_substep: float | None = None,
    ):
        self.radii = np.asarray(radii, dtype=float).copy()
        if self.radii.ndim != 1 or (self.radii <= 0).any():
            raise ValueError(f"contacts: robot radii must be > 0, got {self.radii.tolist()}")
        self.release = float(release)
        self.iterations = int(iterations)
        self.tolerance = float(tolerance)
        # A step longer than this is resolved in pieces, so a robot cannot tunnel.
        self.max_substep = 0.25 * self.radii.min() if max_substep is None else float(max_substep)
        self.walls, self.thickness = as_walls(walls, thickness)
        self._wall_a = self.walls[:, :2].copy()
        self._wall_ab = self.walls[:, 2:] - self.walls[:, :2]
        self._wall_len2 = np.maximum((self._wall_ab**2).sum(axis=1), 1e-300)
        self.touching: set[tuple[int, str, int]] = set()

    def reset(self) -> None:
        self.touching = set()

    # -- the step ----------------------------------------------------------------------
    def resolve(
        self,
        before: np.ndarray,
        after: np.ndarray,
        headings: np.ndarray,
        p_dot: np.ndarray,
        obstacles=(),
        obstacle_velocities: np.ndarray | None = None,
        immovable: np.ndarray | None = None,
    ) -> ContactResult:
        """Corrected positions, wheel speeds and contact events for one physics step.

        ``before``/``after`` ``(n, 2)``: positions at the start and end of the step as the
        dynamics moved them; ``headings`` psi and ``p_dot`` ``(n,)`` at the end;
        ``obstacles (k, 3)`` [x, y, r] where they are at the end of the step, with
        ``obstacle_velocities (k, 2)`` for moving ones; ``immovable (n,)`` robots that are
        not pushed (fallen ones).
        """
        n = len(self.radii)
        before = np.asarray(before, dtype=float).reshape(n, 2)
        X = np.asarray(after, dtype=float).reshape(n, 2).copy()
        psi = np.asarray(headings, dtype=float).reshape(n)
        speed = np.asarray(p_dot, dtype=float).reshape(n)
        discs = obstacles if _is_discs(obstacles) else as_discs(obstacles)
        segs, th = self.walls, self.thickness
        v_obs = (
            np.zeros((len(discs), 2))
            if obstacle_velocities is None
            else np.asarray(obstacle_velocities, dtype=float).reshape(len(discs), 2)
        )
        fixed = np.zeros(n, bool) if immovable is None else np.asarray(immovable, bool).reshape(n)
        heading = np.stack([np.cos(psi), np.sin(psi)], axis=1)
        u = speed[:, None] * heading  # planar velocity, eq. 2 kinematics

        c_disc, c_wall, c_rob = self._clearances(X, discs, segs, th)
        step = X - before
        short = float((step * step).sum(axis=1).max(initial=0.0)) <= self.max_substep**2
        if short and not self.touching and _all_clear(c_disc, c_wall, c_rob):
            return ContactResult(X, speed.copy(), np.zeros(n), [], c_disc, c_wall, c_rob)

        pushed: dict[tuple[int, str, int], float] = {}
        approach = self._approach_speeds(X, u, discs, v_obs, segs, th)
        X = self._project(before, X, discs, segs, th, fixed, pushed)
        c_disc, c_wall, c_rob = self._clearances(X, discs, segs, th)

        # Pairs in contact now: pushed this step, or still within ``release`` of touching.
        kept = {
            key for key in self.touching if _clearance(key, c_disc, c_wall, c_rob) <= self.release
        }
        contacts = set(pushed) | kept
        u_new = self._project_velocities(X, u, contacts, discs, v_obs, segs, th, fixed)
        events = [
            ContactEvent(i, k, kind, approach(i, kind, k), (i, kind, k) not in self.touching, depth)
            for (i, kind, k), depth in sorted(pushed.items())
        ]
        self.touching = contacts
        p_new = (u_new * heading).sum(axis=1)
        p_shift = ((X - np.asarray(after, dtype=float).reshape(n, 2)) * heading).sum(axis=1)
        return ContactResult(X, p_new, p_shift, events, c_disc, c_wall, c_rob)

    # -- pieces ----------------------------------------------------------------------------
    def _clearances(self, X, discs, segs, th):
        """Surface-to-surface clearances robot-disc (n, k), robot-wall (n, m), robot-robot
        (n, n) (inf on the diagonal): the hot path, in few numpy operations."""
        r = self.radii
        dx = X[:, None, 0] - discs[None, :, 0]
        dy = X[:, None, 1] - discs[None, :, 1]
        c_disc = np.sqrt(dx * dx + dy * dy) - (r[:, None] + discs[None, :, 2])
        if len(segs):
            apx = X[:, None, 0] - self._wall_a[None, :, 0]
            apy = X[:, None, 1] - self._wall_a[None, :, 1]
            ab = self._wall_ab
            t = np.clip((apx * ab[:, 0] + apy * ab[:, 1]) / self._wall_len2, 0.0, 1.0)
            qx, qy = apx - t * ab[:, 0], apy - t * ab[:, 1]
            c_wall = np.sqrt(qx * qx + qy * qy) - (r[:, None] + 0.5 * th[None, :])
        else:
            c_wall = np.zeros((len(X), 0))
        dx = X[:, None, 0] - X[None, :, 0]
        dy = X[:, None, 1] - X[None, :, 1]
        c_rob = np.sqrt(dx * dx + dy * dy) - (r[:, None] + r[None, :])
        np.fill_diagonal(c_rob, np.inf)
        return c_disc, c_wall, c_rob

    def _project(self, before, X, discs, segs, th, fixed, pushed):
        """Move robots out of every overlap along its normal; records the pairs pushed."""
        step = X - before
        longest = float(np.hypot(step[:, 0], step[:, 1]).max()) if len(X) else 0.0
        pieces = max(1, int(np.ceil(longest / self.max_substep)))
        if pieces == 1:
            return self._separate(X, discs, segs, th, fixed, pushed)
        Y = before.copy()
        for _ in range(pieces):
            Y = self._separate(Y + step / pieces, discs, segs, th, fixed, pushed)
        return Y

    def _separate(self, X, discs, segs, th, fixed, pushed):
        r = self.radii
        n = len(X)
        movable = ~fixed
        rows = np.arange(n)
        for sweep in range(self.iterations):
            worst = 0.0
            # Robot pairs: half each (all of it to a movable robot against a fixed one).
            if n > 1:
                diff = X[:, None, :] - X[None, :, :]
                d = np.hypot(diff[..., 0], diff[..., 1])
                overlap = r[:, None] + r[None, :] - d
                np.fill_diagonal(overlap, -np.inf)
                hit = overlap > self.tolerance
                if hit.any():
                    worst = max(worst, float(overlap[hit].max()))
                    normal = _pair_normals(diff, d)
                    share = (
                        np.where(fixed[None, :], 1.0, np.where(fixed[:, None], 0.0, 0.5))
                        * movable[:, None]
                    )
                    push = np.where(hit, overlap, 0.0) * share
                    count = np.maximum((push > 0).sum(axis=1), 1)
                    X = X + (push[..., None] * normal).sum(axis=1) / count[:, None]
                    for i, j in zip(*np.nonzero(np.triu(hit))):
                        _record(pushed, (int(i), ROBOT, int(j)), float(overlap[i, j]))
            # Statics last, the deepest per robot per sweep, so they always win.
            for kind, objs in ((OBSTACLE, discs), (WALL, segs)):
                if not len(objs):
                    continue
                if kind == OBSTACLE:
                    dist, normal = disc_distances(X, objs)
                else:
                    dist, normal, _ = wall_distances(X, objs, th)
                overlap = r[:, None] - dist
                overlap[fixed] = -np.inf
                k = overlap.argmax(axis=1)
                depth = overlap[rows, k]
                hit = depth > self.tolerance
                if hit.any():
                    worst = max(worst, float(depth[hit].max()))
                    X = X.copy()
                    X[hit] += depth[hit, None] * normal[rows[hit], k[hit]]
                    for i, kk in zip(*np.nonzero(overlap > self.tolerance)):
                        _record(pushed, (int(i), kind, int(kk)), float(overlap[i, kk]))
            if worst <= self.tolerance or sweep == self.iterations - 1:
                break
        return X

    def _approach_speeds(self, X, u, discs, v_obs, segs, th):
        """A function (i, kind, k) -> closing speed along the normal at the uncorrected state."""
        n_disc = disc_distances(X, discs)[1] if len(discs) else None
        n_wall = wall_distances(X, segs, th)[1] if len(segs) else None

        def speed(i: int, kind: str, k: int) -> float:
            if kind == OBSTACLE:
                return -float((u[i] - v_obs[k]) @ n_disc[i, k])
            if kind == WALL:
                return -float(u[i] @ n_wall[i, k])
            d = X[i] - X[k]
            nrm = d / max(float(np.hypot(*d)), 1e-12)
            return -float((u[i] - u[k]) @ nrm)

        return speed

    def _project_velocities(self, X, u, contacts, discs, v_obs, segs, th, fixed):
        """Remove the closing normal velocity of every contact (a few sequential sweeps)."""
        u = u.copy()
        u[fixed] = 0.0
        if not contacts:
            return u
        n_disc = disc_distances(X, discs)[1] if len(discs) else None
        n_wall = wall_distances(X, segs, th)[1] if len(segs) else None
        items = sorted(contacts)
        for _ in range(4):
            for i, kind, k in items:
                if kind == ROBOT:
                    d = X[i] - X[k]
                    nrm = d / max(float(np.hypot(*d)), 1e-12)
                    w = float((u[i] - u[k]) @ nrm)
                    if w < 0:
                        si, sk = _shares(fixed[i], fixed[k])
                        u[i] -= si * w * nrm
                        u[k] += sk * w * nrm
                    continue
                if fixed[i]:
                    continue
                nrm = n_disc[i, k] if kind == OBSTACLE else n_wall[i, k]
                v_o = v_obs[k] if kind == OBSTACLE else 0.0
                w = float((u[i] - v_o) @ nrm)
                if w < 0:
                    u[i] -= w * nrm
        return u


def _shares(fixed_i: bool, fixed_k: bool) -> tuple[float, float]:
    if fixed_i and fixed_k:
        return 0.0, 0.0
    if fixed_k:
        return 1.0, 0.0
    if fixed_i:
        return 0.0, 1.0
    return 0.5, 0.5


def _pair_normals(diff: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Unit vectors from robot j to robot i; coincident robots separate along +-x by index."""
    safe = np.where(d > 1e-12, d, 1.0)
    normal = diff / safe[..., None]
    same = d <= 1e-12
    if same.any():
        i, j = np.nonzero(same)
        normal[i, j] = np.where((i > j)[:, None], (1.0, 0.0), (-1.0, 0.0))
    return normal


def _record(pushed: dict, key: tuple[int, str, int], depth: float) -> None:
    pushed[key] = max(pushed.get(key, 0.0), depth)


def _clearance(key, c_disc, c_wall, c_rob) -> float:
    i, kind, k = key
    table = {OBSTACLE: c_disc, WALL: c_wall, ROBOT: c_rob}[kind]
    return float(table[i, k])


def _is_discs(a) -> bool:
    return isinstance(a, np.ndarray) and a.dtype == float and a.ndim == 2 and a.shape[1] == 3


def _all_clear(*tables: np.ndarray) -> bool:
    return all(t.size == 0 or float(t.min()) >= 0.0 for t in tables)
