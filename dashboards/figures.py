"""The paper's figures (Fig. 2 and 3): trajectories with obstacles, and formation error.

Matplotlib with the Agg backend, so figures are written without a display.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from formation.history import team_error  # noqa: E402

COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")


def _colour(i: int) -> str:
    return COLOURS[i % len(COLOURS)]


def plot_trajectories(
    ax,
    h: dict,
    obstacles: np.ndarray,
    detection_radius: float,
    robot_radius: float,
    snapshots: int = 7,
    title: str = "",
) -> None:
    """Paths, obstacles with detection rings, and formation snapshots (Fig. 2a/3a)."""
    pos = h["positions"]
    n = pos.shape[1]
    for x, y, r in obstacles:
        ax.add_patch(Circle((x, y), r, color="0.35", zorder=2))
        ax.add_patch(
            Circle((x, y), r + detection_radius, fill=False, ls=":", color="0.6", zorder=1)
        )
    ax.plot(h["target"][:, 0], h["target"][:, 1], "k--", lw=0.8, label="target")
    for i in range(n):
        ax.plot(pos[:, i, 0], pos[:, i, 1], color=_colour(i), lw=1.2, label=f"robot {i}")
    idx = np.linspace(0, len(pos) - 1, snapshots).astype(int)
    for k in idx:
        p = pos[k]
        order = np.argsort(h["slots"][k][:, 0] * 0 + np.arange(n))
        loop = np.vstack([p[order], p[order][:1]])
        ax.plot(loop[:, 0], loop[:, 1], color="0.2", lw=0.6, alpha=0.7)
        for i in range(n):
            ax.add_patch(Circle(p[i], robot_radius, fill=False, color=_colour(i), lw=0.8))
        ax.annotate(
            f"{h['t'][k]:.0f}s",
            p.mean(axis=0),
            fontsize=7,
            color="0.3",
            xytext=(6, -10),
            textcoords="offset points",
        )
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or "Trajectories")
    ax.legend(loc="upper left", fontsize=7)
    ax.grid(alpha=0.3)


def plot_error(
    ax,
    h: dict,
    switches: list[dict],
    title: str = "",
    label: str | None = None,
    colour: str = "tab:blue",
) -> None:
    """Formation error over time with the formation switches marked (Fig. 2b/3b)."""
    t = h["t"]
    ax.plot(t, team_error(h["errors"]), color=colour, lw=1.2, label=label or "team")
    for s in switches:
        ax.axvline(
            s["t"], color="tab:red" if s["to"] != "triangle" else "tab:green", ls="--", lw=0.8
        )
        ax.annotate(
            f"-> {s['to']}",
            (s["t"], 0),
            xytext=(3, 3),
            textcoords="offset points",
            fontsize=7,
            rotation=90,
            va="bottom",
        )
    ax.set_xlabel("t (s)")
    ax.set_ylabel("formation error (m)")
    ax.set_title(title or "Formation error")
    ax.grid(alpha=0.3)


def run_figures(h: dict, summary: dict, scenario, out_dir: str | Path) -> list[Path]:
    """trajectories.png and formation_error.png for one run."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    w = scenario.world
    label = f"{summary['controller'].upper()} (seed {summary['seed']})"
    fig, ax = plt.subplots(figsize=(7, 7))
    plot_trajectories(
        ax,
        h,
        w.obstacles,
        float(w.detection_radii[0]),
        float(w.robot_radii[0]),
        title=f"Distributed formation, {label}",
    )
    traj = out / "trajectories.png"
    fig.savefig(traj, dpi=120, bbox_inches="tight")
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(8, 3.5))
    plot_error(ax, h, summary["formation_switches"], title=f"Formation error, {label}")
    err = out / "formation_error.png"
    fig.savefig(err, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return [traj, err]
