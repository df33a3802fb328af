"""The static part of a recording: the world, the formations, the run's facts, and the styles.

Static rows are logged once (``static=True``): obstacles with their
detection rings, walls (thick lines, their detection band), the target marker,
each formation's basic points, the scenario file and
:class:`dashboards.runinfo.RunInfo` as JSON, and per robot the colour and size
of everything drawn for it (so temporal rows carry positions and values only).
Moving obstacles are known from the scene (their motion is part of it), so they
are logged here too: their tracks statically, and where they are at every
protocol tick as a time series (``send``: the recorder's temporal rows).
Colours are :mod:`dashboards.palette`'s, the same as the figures'.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import rerun as rr

from dashboards.columns import D_POSITIONS, ArrowBatch, circle, indexes, offsets, vec2_array
from dashboards.palette import AMBER, FOREGROUND, GREY, LIGHT, RED, TAB10, robot_colour, shade
from dashboards.paths import PROTOCOL_VECTORS, Paths
from dashboards.runinfo import RunInfo
from model.geometry import capsule_outline

Static = Callable[[str, Any], None]  # (entity path, archetype) -> logged static
Send = Callable[[str, list, list], None]  # (entity path, index columns, components) -> logged

WALLS = f"{Paths.WORLD}/walls"
WALL_BANDS = f"{Paths.WORLD}/walls/detection_bands"
MOVING = f"{Paths.OBSTACLES}/moving"
MOVING_TRACKS = f"{Paths.OBSTACLES}/moving/tracks"
MIN_WALL_RADIUS = 0.05  # m: a wall of thickness 0 is still drawn

SLOT_RADIUS = 0.18
TARGET_RADIUS = 0.25
MARKER_RADIUS = 0.35
ROBOT_SCALARS = ("tilt", "tilt_rate", "speed", "C_L", "C_R", "formation", "detecting")


# Rerun's 2D views draw y downwards (rerun-io/rerun#1387); robots live in x-right, y-up
# (REP 103), so world/ is mirrored once for display. The data stay as measured.
Y_UP = rr.Transform3D(scale=[1.0, -1.0, 1.0])


def log_world(
    static: Static, info: RunInfo | None, scenario_text: str = "", send: Send | None = None
) -> None:
    """Everything that does not change during the run (and the moving obstacles' time
    series, if ``send`` is given)."""
    static(Paths.WORLD, Y_UP)
    static(Paths.TEAM_ERROR, rr.SeriesLines(names=["team"], colors=[FOREGROUND], widths=[2.5]))
    static(Paths.COLLISIONS, rr.Points2D.from_fields(radii=[MARKER_RADIUS], colors=[RED]))
    static(Paths.FALLS, rr.Points2D.from_fields(radii=[MARKER_RADIUS], colors=[AMBER]))
    static(
        Paths.MIN_CLEARANCE,
        rr.SeriesLines(names=["obstacle", "robot", "so far"], colors=[GREY, TAB10[4], RED]),
    )
    static(
        Paths.TARGET,
        rr.Points2D.from_fields(
            radii=[TARGET_RADIUS], colors=[FOREGROUND], labels=["target"], show_labels=False
        ),
    )
    if info is None:
        return
    obs = np.asarray(info.obstacles, dtype=float).reshape(-1, 3)
    moving = info.moving_obstacles()
    still = [k for k in range(len(obs)) if k not in moving]
    det = info.detection_radius
    if still:
        static(
            Paths.OBSTACLES,
            rr.Points2D(
                obs[still, :2],
                radii=obs[still, 2],
                colors=[GREY],
                labels=[f"obstacle {k}" for k in still],
                show_labels=False,
            ),
        )
        static(
            Paths.DETECTION_RINGS,
            rr.LineStrips2D(
                [circle(x, y, r + det) for x, y, r in obs[still]], colors=[LIGHT], radii=[0.03]
            ),
        )
    log_walls(static, info)
    if moving:
        log_moving(static, send, info)
    for i in range(info.n_robots):
        style_robot(static, i, info.robot_radius(i))
    if scenario_text:
        static(Paths.SCENARIO, rr.TextDocument(scenario_text, media_type="text/plain"))
    static(Paths.SCENARIO_INFO, rr.TextDocument(info.to_json(), media_type="text/plain"))
    for name, points in info.formation_points.items():
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        n = len(pts)
        static(
            Paths.formation(name),
            rr.Points2D(
                pts,
                radii=[0.3],
                colors=[robot_colour(i) for i in range(n)],
                labels=[str(i) for i in range(n)],
            ),
        )
        static(
            Paths.formation(name) + "/outline",
            rr.LineStrips2D([np.vstack([pts, pts[:1]])], colors=[GREY], radii=[0.04]),
        )


def log_walls(static: Static, info: RunInfo) -> None:
    """Walls as thick line strips (radius = half the thickness), their detection bands."""
    walls = np.asarray(info.walls, dtype=float).reshape(-1, 5)
    if not len(walls):
        return
    static(
        WALLS,
        rr.LineStrips2D(
            [[(x1, y1), (x2, y2)] for x1, y1, x2, y2, _ in walls],
            radii=np.maximum(walls[:, 4] / 2, MIN_WALL_RADIUS),
            colors=[GREY],
            labels=[f"wall {k}" for k in range(len(walls))],
            show_labels=False,
        ),
    )
    det = info.detection_radius
    bands = [np.vstack([c, c[:1]]) for c in
             (capsule_outline(x1, y1, x2, y2, th / 2 + det) for x1, y1, x2, y2, th in walls)]  # fmt: skip
    static(WALL_BANDS, rr.LineStrips2D(bands, colors=[LIGHT], radii=[0.03]))


def log_moving(static: Static, send: Send | None, info: RunInfo) -> None:
    """Moving obstacles: their tracks (static), and where they are at every protocol tick
    (one row of points per tick on both timelines), if ``send`` is given."""
    obs = np.asarray(info.obstacles, dtype=float).reshape(-1, 3)
    dt = info.formation_period_s or 0.05
    times = np.arange(0.0, info.duration_s + 0.5 * dt, dt)
    tracks = info.obstacle_tracks(times)
    ks = sorted(tracks)
    static(
        MOVING_TRACKS,
        rr.LineStrips2D([tracks[k] for k in ks], colors=[LIGHT], radii=[0.03]),
    )
    static(
        MOVING,
        rr.Points2D.from_fields(
            radii=obs[ks, 2], colors=[GREY], labels=[f"obstacle {k}" for k in ks],
            show_labels=False,
        ),
    )  # fmt: skip
    if send is None:
        return
    xy = np.stack([tracks[k] for k in ks], axis=1).reshape(-1, 2)  # (T * m, 2), tick-major
    ticks = np.round(times / (info.control_period_s or 0.005)).astype(np.int64)
    column = rr.ComponentColumn(D_POSITIONS, ArrowBatch(vec2_array(xy)),
                                offsets=offsets(len(times), len(ks)))  # fmt: skip
    send(MOVING, indexes(ticks, times), [column])


def style_robot(static: Static, i: int, radius: float) -> None:
    """Robot ``i``'s colour on the map and on every per-robot series."""
    c = robot_colour(i)
    static(
        Paths.robot(i),
        rr.Points2D.from_fields(
            radii=[radius], colors=[c], labels=[f"robot {i}"], show_labels=True
        ),
    )
    static(Paths.heading(i), rr.Arrows2D.from_fields(colors=[c], radii=[0.05]))
    static(Paths.trail(i), rr.LineStrips2D.from_fields(colors=[c], radii=[0.04]))
    static(Paths.slot(i), rr.Points2D.from_fields(radii=[SLOT_RADIUS], colors=[c]))
    static(Paths.robot_error(i), rr.SeriesLines(names=[f"robot {i}"], colors=[c]))
    for q in ROBOT_SCALARS:
        static(Paths.robot_plot(i, q), rr.SeriesLines(names=[f"{q} {i}"], colors=[c]))
    light = shade(c, 0.6)
    for q in PROTOCOL_VECTORS:
        static(
            Paths.robot_plot(i, q),
            rr.SeriesLines(names=[f"{q}_x {i}", f"{q}_y {i}"], colors=[c, light]),
        )


def series_style(names: list[str], robot: int | None = None) -> rr.SeriesLines:
    """Named series; a robot's in shades of its colour (first: the colour itself)."""
    if robot is None:
        return rr.SeriesLines(names=names)
    c = robot_colour(robot)
    return rr.SeriesLines(
        names=names, colors=[shade(c, k / max(1, len(names))) for k in range(len(names))]
    )
