"""The facts of a run that a recording carries: what the viewer, the report and the recorder need.

:class:`RunInfo` is taken from a :class:`formation.scenario.Scenario` once
(:meth:`RunInfo.from_scenario`, the only code here that reads the scenario's
structure) and is plain JSON from then on: the recorder logs it at
``scenario/info`` and builds the static scene and the blueprint from it, a
recorder process receives it through a pipe, and the report redraws a run
from a recording alone with it. Older recordings lack some keys:
:meth:`RunInfo.from_dict` fills defaults.
"""

from __future__ import annotations

import contextlib
import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from bus.faults import describe
from model.trajectory import Motion


@dataclass(frozen=True)
class RunInfo:
    """Who ran what: the scenario's world, team and faults, as JSON-ready values."""

    run_id: str = ""
    scenario: str = ""
    scenario_file: str = ""
    controller: str = ""
    seed: int | None = None
    n_robots: int = 0
    duration_s: float = 0.0
    control_period_s: float = 0.0
    formation_period_s: float = 0.0
    formation_every: int = 1
    robot_radii: list[float] = field(default_factory=list)
    detection_radii: list[float] = field(default_factory=list)
    obstacles: list[list[float]] = field(default_factory=list)  # rows x, y, radius (at t = 0)
    # Per obstacle, how it moves (model.trajectory.Motion.to_dict), None: it stands still.
    obstacle_motions: list[dict | None] = field(default_factory=list)
    walls: list[list[float]] = field(default_factory=list)  # rows x1, y1, x2, y2, thickness
    formations: list[str] = field(default_factory=list)
    formation_points: dict[str, list[list[float]]] = field(default_factory=dict)
    reference_formation: int = 0
    adjacency: list[list[float]] = field(default_factory=list)  # row i: whom robot i hears
    initial_positions: list[list[float]] = field(default_factory=list)
    target_start: list[float] = field(default_factory=lambda: [0.0, 0.0])
    target_velocity: list[float] = field(default_factory=lambda: [0.0, 0.0])  # at the start
    target_motion: dict | None = None  # along waypoints (Motion.to_dict); None: constant
    faults: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_scenario(cls, sc: Any, run_id: str = "") -> RunInfo:
        """The facts of ``sc`` (a :class:`formation.scenario.Scenario`)."""
        w = sc.world
        cfg = sc.agents[0]
        n = sc.n_agents
        motions = list(getattr(w, "obstacle_motions", ())) or [None] * len(w.obstacles)
        walls = np.column_stack([np.asarray(w.walls, dtype=float).reshape(-1, 4),
                                 np.asarray(w.wall_thickness, dtype=float).reshape(-1)])  # fmt: skip
        path = cfg.target.motion
        return cls(
            run_id=run_id,
            scenario=sc.name,
            scenario_file=str(sc.source),
            controller=sc.controller,
            seed=sc.seed,
            n_robots=n,
            duration_s=float(sc.duration),
            control_period_s=float(sc.control_period),
            formation_period_s=float(sc.formation_period),
            formation_every=int(cfg.formation_every),
            robot_radii=[float(r) for r in w.robot_radii],
            detection_radii=[float(r) for r in w.detection_radii],
            obstacles=np.asarray(w.obstacles, dtype=float).reshape(-1, 3).tolist(),
            obstacle_motions=[
                m.to_dict() if m is not None and m.moving else None for m in motions
            ],  # fmt: skip
            walls=walls.tolist(),
            formations=[f.name for f in cfg.formations],
            formation_points={f.name: f.points(n).tolist() for f in cfg.formations},
            reference_formation=int(cfg.reference_formation),
            adjacency=[np.asarray(a.adjacency_row, dtype=float).tolist() for a in sc.agents],
            initial_positions=np.asarray(w.initial_positions, dtype=float).tolist(),
            target_start=np.asarray(cfg.target_start, dtype=float).tolist(),
            target_velocity=np.asarray(cfg.target_velocity, dtype=float).tolist(),
            target_motion=path.to_dict() if path is not None else None,
            faults=describe(sc.fault_config),
        )

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RunInfo:
        """From :meth:`to_dict`'s shape; unknown keys are ignored, missing ones default."""
        if not isinstance(d, dict):
            raise ValueError(f"run info must be a JSON object, got {type(d).__name__}")
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    @classmethod
    def from_json(cls, text: str) -> RunInfo:
        return cls.from_dict(json.loads(text))

    @property
    def reference_name(self) -> str | None:
        """The name of the formation the team holds when nothing is in the way."""
        ok = 0 <= self.reference_formation < len(self.formations)
        return self.formations[self.reference_formation] if ok else None

    @property
    def detection_radius(self) -> float:
        return max(self.detection_radii, default=0.0)

    def robot_radius(self, i: int) -> float:
        return self.robot_radii[i] if 0 <= i < len(self.robot_radii) else 0.5

    def links(self) -> list[tuple[int, int]]:
        """Directed links (src, dst): robot dst hears robot src."""
        a = self.adjacency
        return [(j, i) for i in range(len(a)) for j in range(len(a[i])) if i != j and a[i][j]]

    def motions(self) -> list[Motion | None]:
        """Each obstacle's motion (None: it stands still)."""
        out = [Motion.from_dict(m) if m else None for m in self.obstacle_motions]
        return out + [None] * (len(self.obstacles) - len(out))

    def moving_obstacles(self) -> list[int]:
        return [k for k, m in enumerate(self.motions()) if m is not None]

    def obstacle_tracks(self, times) -> dict[int, np.ndarray]:
        """Where each moving obstacle is at ``times``: {index: (len(times), 2)}."""
        times = np.asarray(times, dtype=float).reshape(-1)
        return {k: np.array([m.at(float(t))[:2] for t in times]).reshape(-1, 2)
                for k, m in enumerate(self.motions()) if m is not None}  # fmt: skip

    def target_path(self, dt: float = 0.5) -> np.ndarray:
        """The target's path (k, 2) over the run."""
        if self.target_motion:
            return Motion.from_dict(self.target_motion).sample(self.duration_s, dt)
        start = np.asarray(self.target_start, dtype=float)
        return np.array([start, start + np.asarray(self.target_velocity) * self.duration_s])

    def bounds(self, margin: float = 3.0) -> tuple[tuple[float, float], tuple[float, float]]:
        """The map's extent: starts, the target's path, the obstacles' detection rings (where
        the moving ones go too) and the walls."""
        pts = [self.target_path()]
        if self.initial_positions:
            pts.append(np.asarray(self.initial_positions, dtype=float).reshape(-1, 2))
        obs = np.asarray(self.obstacles, dtype=float).reshape(-1, 3)
        if len(obs):
            r = obs[:, 2:3] + self.detection_radius
            pts += [obs[:, :2] - r, obs[:, :2] + r]
            times = np.linspace(0.0, self.duration_s, 200)
            for k, track in self.obstacle_tracks(times).items():
                pts += [track - obs[k, 2], track + obs[k, 2]]
        walls = np.asarray(self.walls, dtype=float).reshape(-1, 5)
        if len(walls):
            pts += [walls[:, 0:2], walls[:, 2:4]]
        allp = np.vstack(pts)
        lo, hi = allp.min(axis=0) - margin, allp.max(axis=0) + margin
        return (float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1]))


def scenario_text(sc: Any) -> str:
    """The scenario file as written (for the recording's Scenario view)."""
    with contextlib.suppress(OSError, TypeError, ValueError):
        return Path(sc.source).read_text()
    return f"scenario {sc.name} (source {sc.source!r} not readable)"
