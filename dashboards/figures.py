"""The paper's figures (Fig. 2 and 3): trajectories with obstacles, and formation error.

Matplotlib with the Agg backend, so figures are written without a display.
Robot colours are :mod:`dashboards.palette`'s, the same as in the Rerun
recording. The trajectories keep an equal aspect (a formation's shape is
what the figure shows) and the figure takes the shape of the data's
bounding box, its width/height ratio held within ``ASPECT_LIMITS``; a path
longer and thinner than that gets an inset, at equal aspect, of where the
team meets the obstacles (or of its end, without obstacles). Missing data
(a partial recording: NaN where a robot has no row; an empty run) are left
out without numpy warnings and the axes say what is missing.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib
import matplotlib.artist

matplotlib.use("Agg")
# While its modules are imported, matplotlib writes the keyword documentation of every Artist
# subclass's set() (about 0.17 s of a 0.55 s import here, issue 10). The figures are written,
# never read with help(), so that text is skipped during the import and the function put back.
_kwdoc, matplotlib.artist.kwdoc = matplotlib.artist.kwdoc, lambda artist: ""
try:
    import matplotlib.pyplot as plt  # noqa: E402
    from matplotlib.patches import Circle, Polygon  # noqa: E402
finally:
    matplotlib.artist.kwdoc = _kwdoc
import numpy as np  # noqa: E402

from dashboards.palette import mpl, robot_colour  # noqa: E402
from dashboards.runinfo import RunInfo  # noqa: E402
from formation.history import team_error  # noqa: E402
from model.geometry import capsule_outline  # noqa: E402

ASPECT_LIMITS = (0.6, 2.5)  # width / height of the trajectories' axes
MAP_WIDTH_IN = 7.0
REFERENCE_COLOUR, AVOIDING_COLOUR = "tab:green", "tab:red"

Bounds = tuple[float, float, float, float]  # x_min, x_max, y_min, y_max
Tracks = dict[int, np.ndarray]  # moving obstacle -> (T, 2) where it is at each history sample


def colour(i: int) -> tuple[float, float, float]:
    """Robot ``i``'s colour, as in the recording."""
    return mpl(robot_colour(i))


def trajectory_bounds(
    h: dict,
    obstacles: np.ndarray,
    detection_radius: float,
    robot_radius: float,
    walls: np.ndarray | None = None,
    tracks: Tracks | None = None,
) -> Bounds:
    """The box around every path, the target's, the obstacles with their rings (the moving
    ones along their tracks) and the walls."""
    pts = [h["positions"].reshape(-1, 2), np.asarray(h["target"]).reshape(-1, 2)]
    obs = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    if len(obs):
        r = obs[:, 2:3] + detection_radius
        pts += [obs[:, :2] - r, obs[:, :2] + r]
    for k, track in (tracks or {}).items():
        pts += [track - obs[k, 2], track + obs[k, 2]]
    w = np.asarray(walls if walls is not None else [], dtype=float).reshape(-1, 5)
    if len(w):
        pts += [w[:, 0:2], w[:, 2:4]]
    allp = np.vstack(pts)
    allp = allp[np.all(np.isfinite(allp), axis=1)]
    if not len(allp):
        return -1.0, 1.0, -1.0, 1.0
    lo, hi = allp.min(axis=0) - 2 * robot_radius, allp.max(axis=0) + 2 * robot_radius
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def data_aspect(b: Bounds) -> float:
    """Width / height of a bounding box."""
    return max(b[1] - b[0], 1e-9) / max(b[3] - b[2], 1e-9)


def map_aspect(b: Bounds) -> float:
    """The axes' width / height for bounds ``b``: the data's, within :data:`ASPECT_LIMITS`."""
    return float(np.clip(data_aspect(b), *ASPECT_LIMITS))


def _draw_walls(ax, walls, detection_radius: float) -> None:
    for x1, y1, x2, y2, th in np.asarray(walls, dtype=float).reshape(-1, 5):
        if th > 0:
            ax.add_patch(Polygon(capsule_outline(x1, y1, x2, y2, th / 2), color="0.35", zorder=2))
        else:
            ax.plot([x1, x2], [y1, y2], color="0.35", lw=1.5, zorder=2)
        ring = capsule_outline(x1, y1, x2, y2, th / 2 + detection_radius)
        ax.add_patch(Polygon(ring, fill=False, ls=":", color="0.6", zorder=1))


def _draw_moving(ax, h: dict, obstacles, tracks: Tracks, frames: np.ndarray) -> None:
    """A moving obstacle's track, and the obstacle where it is at each snapshot."""
    obs = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    for k, track in tracks.items():
        ax.plot(track[:, 0], track[:, 1], color="0.45", lw=0.8, ls="-.", zorder=1)
        for f in frames:
            ax.add_patch(Circle(track[f], obs[k, 2], color="0.35", alpha=0.35, zorder=2))


def _draw_map(ax, h: dict, obstacles, detection_radius: float, robot_radius: float,
              snapshots: int, labels: bool, walls=None, tracks: Tracks | None = None) -> None:  # fmt: skip
    pos = h["positions"]
    n = pos.shape[1]
    tracks = tracks or {}
    for k, (x, y, r) in enumerate(np.asarray(obstacles, dtype=float).reshape(-1, 3)):
        if k in tracks:
            continue
        ax.add_patch(Circle((x, y), r, color="0.35", zorder=2))
        ax.add_patch(
            Circle((x, y), r + detection_radius, fill=False, ls=":", color="0.6", zorder=1)
        )
    if walls is not None:
        _draw_walls(ax, walls, detection_radius)
    ax.plot(h["target"][:, 0], h["target"][:, 1], "k--", lw=0.8,
            label="target" if labels else None)  # fmt: skip
    for i in range(n):
        ax.plot(pos[:, i, 0], pos[:, i, 1], color=colour(i), lw=1.2,
                label=f"robot {i}" if labels else None)  # fmt: skip
    frames = snapshot_frames(pos, snapshots)
    if not len(frames):
        return
    if tracks:
        _draw_moving(ax, h, obstacles, tracks, frames)
    for k in frames:
        p = pos[k]
        seen = np.all(np.isfinite(p), axis=1)  # robots with a position at this sample
        loop = np.vstack([p, p[:1]])  # the team's outline, robots in index order
        ax.plot(loop[:, 0], loop[:, 1], color="0.2", lw=0.6, alpha=0.7)
        for j in np.flatnonzero(seen).tolist():
            ax.add_patch(Circle(p[j], robot_radius, fill=False, color=colour(j), lw=0.8))
        if labels:
            ax.annotate(f"{h['t'][k]:.0f}s", p[seen].mean(axis=0), fontsize=7, color="0.3",
                        xytext=(6, -10), textcoords="offset points")  # fmt: skip


def snapshot_frames(pos: np.ndarray, snapshots: int) -> np.ndarray:
    """Up to ``snapshots`` samples, evenly spread over those where at least one robot has a
    position (``pos`` (T, n, 2); NaN where a recording has no row)."""
    if not pos.size:
        return np.zeros(0, dtype=int)
    have = np.flatnonzero(np.any(np.all(np.isfinite(pos), axis=2), axis=1))
    if not len(have):
        return np.zeros(0, dtype=int)
    return np.unique(have[np.linspace(0, len(have) - 1, snapshots).astype(int)])


def has_positions(h: dict) -> bool:
    pos = np.asarray(h["positions"])
    return bool(pos.size and np.isfinite(pos).all(axis=-1).any())


def has_error(h: dict) -> bool:
    e = np.asarray(h["errors"])
    return bool(e.size and np.isfinite(e).any())


def footnote(fig, notes: list[str]) -> float:
    """``notes`` written under the figure; returns the fraction of its height they take (the
    bottom of ``tight_layout``'s rect)."""
    if not notes:
        return 0.0
    fig.text(0.01, 0.005, "\n".join(f"Note: {n}" for n in notes), ha="left", va="bottom",
             fontsize=8, color="tab:red")  # fmt: skip
    return min(0.3, (0.17 * len(notes) + 0.08) / fig.get_size_inches()[1])


def no_data(ax, text: str) -> None:
    """Say in the axes' middle what is missing."""
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", fontsize=10,
            color="tab:red", bbox={"facecolor": "white", "edgecolor": "tab:red", "alpha": 0.9})  # fmt: skip


def _inset_slot(aspect: float, min_free: float = 0.3) -> list[float] | None:
    """Where an inset fits (axes fraction [x, y, w, h]) beside the paths of a box of
    ``aspect``, drawn at equal aspect in axes of :func:`map_aspect`; None: no room, or the
    paths fill the axes well enough without one."""
    lo, hi = ASPECT_LIMITS
    if aspect > hi:  # wide: the paths are a horizontal band; room below it
        free = (1 - hi / aspect) / 2
        return [0.56, 0.06, 0.42, free - 0.1] if free >= min_free else None
    if aspect < lo:  # tall: a vertical band; room right of it
        free = (1 - aspect / lo) / 2
        return [1 - free + 0.1, 0.3, free - 0.12, 0.45] if free >= min_free else None  # ticks
    return None


def _inset_box(h: dict, obstacles, detection_radius: float, b: Bounds) -> Bounds:
    """Where the inset looks: the obstacle field, else the end of the run; square-ish."""
    obs = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    if len(obs):
        r = obs[:, 2:3] + detection_radius
        lo, hi = (obs[:, :2] - r).min(axis=0), (obs[:, :2] + r).max(axis=0)
    else:  # the last sample with every robot seen, else the map's middle
        frames = snapshot_frames(h["positions"], len(h["positions"]))
        last = h["positions"][frames[-1]] if len(frames) else np.zeros((1, 2))
        last = last[np.all(np.isfinite(last), axis=1)]
        if not len(last):
            last = np.array([[(b[0] + b[1]) / 2, (b[2] + b[3]) / 2]])
        lo, hi = last.min(axis=0) - 2.0, last.max(axis=0) + 2.0
    centre, half = (lo + hi) / 2, max(hi[0] - lo[0], hi[1] - lo[1]) / 2 + 1.0
    return centre[0] - half, centre[0] + half, centre[1] - half, centre[1] + half


def plot_trajectories(
    ax,
    h: dict,
    obstacles: np.ndarray,
    detection_radius: float,
    robot_radius: float,
    snapshots: int = 7,
    title: str = "",
    walls: np.ndarray | None = None,
    tracks: Tracks | None = None,
) -> None:
    """Paths, obstacles and walls with detection rings, moving obstacles along their tracks
    (where they are at each snapshot), and formation snapshots (Fig. 2a/3a).

    Equal aspect; when the paths' box is thinner than :data:`ASPECT_LIMITS`
    allow, an inset (equal aspect too) shows where the team meets the obstacles.
    ``walls`` rows [x1, y1, x2, y2, thickness]; ``tracks`` {obstacle: (T, 2)} positions of
    the moving obstacles at the history's samples.
    """
    b = trajectory_bounds(h, obstacles, detection_radius, robot_radius, walls, tracks)
    _draw_map(ax, h, obstacles, detection_radius, robot_radius, snapshots, labels=True,
              walls=walls, tracks=tracks)  # fmt: skip
    ax.set_aspect("equal", adjustable="datalim")  # limits grow to fill the axes: no clipping
    ax.update_datalim(np.array([[b[0], b[2]], [b[1], b[3]]]))
    ax.autoscale_view()
    slot = _inset_slot(data_aspect(b))
    if slot is not None:
        box = _inset_box(h, obstacles, detection_radius, b)
        inset = ax.inset_axes(slot)
        _draw_map(inset, h, obstacles, detection_radius, robot_radius, snapshots, labels=False,
                  walls=walls, tracks=tracks)  # fmt: skip
        inset.set_xlim(box[0], box[1])
        inset.set_ylim(box[2], box[3])
        inset.set_aspect("equal", adjustable="box")
        inset.tick_params(labelsize=6)
        inset.set_facecolor("white")
        ax.indicate_inset_zoom(inset, edgecolor="0.4")
    if not has_positions(h):
        no_data(ax, "no positions in this run (empty)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or "Trajectories")
    ax.legend(loc="upper left", fontsize=7, ncol=1 + h["positions"].shape[1] // 8)
    ax.grid(alpha=0.3)


def plot_error(
    ax,
    h: dict,
    switches: list[dict],
    title: str = "",
    label: str | None = None,
    colour: Any = "tab:blue",
    reference: str | None = None,
) -> None:
    """Formation error over time with the formation switches marked (Fig. 2b/3b).

    A switch back to the ``reference`` formation (the one held when nothing
    is in the way; default: the one the first switch leaves) is green, a
    switch away from it red.
    """
    t = h["t"]
    few = "o" if len(t) < 3 else None  # a sample or two: a line would not show
    ax.plot(t, team_error(h["errors"]), color=colour, lw=1.2, marker=few, label=label or "team")
    if reference is None and switches:
        reference = switches[0].get("from")
    for s in switches:
        back = s["to"] == reference
        ax.axvline(s["t"], color=REFERENCE_COLOUR if back else AVOIDING_COLOUR, ls="--", lw=0.8)
        ax.annotate(f"-> {s['to']}", (s["t"], 0), xytext=(3, 3), textcoords="offset points",
                    fontsize=7, rotation=90, va="bottom")  # fmt: skip
    if not has_error(h):
        no_data(ax, "no formation error in this run (empty)")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("formation error (m)")
    ax.set_title(title or "Formation error")
    ax.grid(alpha=0.3)


def trajectories_figsize(b: Bounds, width: float = MAP_WIDTH_IN) -> tuple[float, float]:
    """A figure whose axes follow the data's shape (within limits); room for the labels."""
    return width, width / map_aspect(b) + 0.9


def run_figures(h: dict, summary: dict, scenario: Any, out_dir: str | Path) -> list[Path]:
    """trajectories.png and formation_error.png for one run."""
    return write_figures(h, summary, RunInfo.from_scenario(scenario), out_dir)


def write_figures(h: dict, summary: dict, info: RunInfo, out_dir: str | Path) -> list[Path]:
    """trajectories.png and formation_error.png of the run ``info`` describes (what
    :mod:`dashboards.figure_worker` draws; no scenario object needed)."""
    return [write_trajectories(h, summary, info, out_dir), write_error(h, summary, info, out_dir)]


def _label(summary: dict) -> str:
    return f"{summary['controller'].upper()} (seed {summary['seed']})"


def write_trajectories(h: dict, summary: dict, info: RunInfo, out_dir: str | Path) -> Path:
    """trajectories.png (Fig. 2) in ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    label = _label(summary)
    obstacles = np.asarray(info.obstacles, dtype=float).reshape(-1, 3)
    radius = info.robot_radius(0)
    walls, tracks = np.asarray(info.walls, dtype=float).reshape(-1, 5), info.obstacle_tracks(h["t"])
    b = trajectory_bounds(h, obstacles, info.detection_radius, radius, walls, tracks)
    fig, ax = plt.subplots(figsize=trajectories_figsize(b))
    plot_trajectories(ax, h, obstacles, info.detection_radius, radius,
                      title=f"Distributed formation, {label}", walls=walls, tracks=tracks)  # fmt: skip
    traj = out / "trajectories.png"
    fig.savefig(traj, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return traj


def write_error(h: dict, summary: dict, info: RunInfo, out_dir: str | Path) -> Path:
    """formation_error.png (Fig. 3) in ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(8, 3.5))
    plot_error(ax, h, summary["formation_switches"], title=f"Formation error, {_label(summary)}",
               reference=info.reference_name)  # fmt: skip
    err = out / "formation_error.png"
    fig.savefig(err, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return err


def warm_up() -> None:
    """Draw a small figure to nowhere: the first figure of a process pays for loading the
    fonts and filling the text-layout caches (0.1-0.2 s here), which a worker waiting for
    its job can do while the run goes on."""
    import io

    fig, ax = plt.subplots(figsize=(2.0, 2.0))
    ax.plot([0.0, 1.0], [0.0, 1.0], label="robot 0")
    ax.set_title("Formation error")
    ax.set_xlabel("t (s)")
    ax.legend()
    fig.savefig(io.BytesIO(), format="png", dpi=40, bbox_inches="tight")
    plt.close(fig)
