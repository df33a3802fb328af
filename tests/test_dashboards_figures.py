"""The robots' colours (one palette for Rerun and the figures) and the trajectories' shape."""

from __future__ import annotations

import subprocess
import sys

import matplotlib.colors as mcolors
import numpy as np
import pytest

from dashboards import figures, palette
from dashboards.figures import ASPECT_LIMITS, map_aspect, plot_error, plot_trajectories, plt


def test_every_robot_of_any_team_has_its_own_colour() -> None:
    colours = palette.robot_colours(300)
    assert colours[:10] == list(palette.TAB10)  # the qualitative palette first
    assert len(set(colours)) == 300  # never the same colour twice
    rgb = np.array(colours[:140], dtype=int)
    for k in range(1, len(rgb)):  # the first 140: distinct enough to tell apart
        assert np.max(np.abs(rgb[:k] - rgb[k]), axis=1).min() >= palette.MIN_DISTANCE, k
    luminance = [0.2126 * r + 0.7152 * g + 0.0722 * b for r, g, b in colours]
    assert max(luminance) < 235  # none vanishes on a white figure


def test_the_colours_do_not_depend_on_the_order_they_are_asked_for() -> None:
    code = "from dashboards.palette import robot_colour as c; print(c(57), c(12))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split("\n")[0] == f"{palette.robot_colour(57)} {palette.robot_colour(12)}"


def test_figures_and_recording_share_the_palette() -> None:
    for i in (0, 5, 6, 9, 10, 17, 49):
        want = tuple(v / 255 for v in palette.robot_colour(i))
        assert figures.colour(i) == pytest.approx(want)
        assert mcolors.to_rgb(figures.colour(i)) == pytest.approx(want)


def history(path: np.ndarray, n: int = 3) -> dict:
    """A team of ``n`` in a small triangle following ``path`` (k, 2)."""
    k = len(path)
    offsets = np.array([[0.0, 0.0], [-1.0, 1.0], [-1.0, -1.0], [-2.0, 0.0]])[:n]
    pos = path[:, None, :] + offsets[None]
    return {"t": np.linspace(0, 10, k), "positions": pos, "target": path,
            "errors": np.full((k, n), 0.1), "slots": pos}  # fmt: skip


@pytest.mark.parametrize(
    ("path", "inset"),
    [
        (np.stack([np.linspace(0, 40, 50), np.linspace(0, 40, 50)], axis=1), False),  # the paper's
        (np.stack([np.linspace(0, 200, 50), np.zeros(50)], axis=1), True),  # a corridor, 200 m x 2
        (np.stack([np.zeros(50), np.linspace(0, 200, 50)], axis=1), True),  # the same, upright
    ],
)
def test_the_trajectories_keep_equal_aspect_in_a_figure_shaped_like_the_data(path, inset) -> None:
    h = history(path)
    b = figures.trajectory_bounds(h, np.zeros((0, 3)), 0.0, 0.5)
    fig, ax = plt.subplots(figsize=figures.trajectories_figsize(b))
    plot_trajectories(ax, h, np.zeros((0, 3)), 0.0, 0.5)
    fig.canvas.draw()
    assert ax.get_aspect() == 1.0  # a formation's shape is what the figure shows
    w, h_in = fig.get_size_inches()
    assert ASPECT_LIMITS[0] <= w / (h_in - 0.9) <= ASPECT_LIMITS[1]
    assert map_aspect(b) == pytest.approx(np.clip(figures.data_aspect(b), *ASPECT_LIMITS))
    assert bool(ax.child_axes) == inset  # an inset at equal aspect when the path is too thin
    if inset:
        assert ax.child_axes[0].get_aspect() == 1.0
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    assert x0 <= b[0] and x1 >= b[1] and y0 <= b[2] and y1 >= b[3]  # everything shows
    plt.close(fig)


def test_switch_markers_take_the_scenarios_reference_formation() -> None:
    h = {"t": np.arange(5.0), "errors": np.zeros((5, 3))}
    switches = [
        {"t": 1.0, "from": "column", "to": "wedge"},
        {"t": 3.0, "from": "wedge", "to": "column"},
    ]
    fig, ax = plt.subplots()
    plot_error(ax, h, switches, reference="column")
    vlines = [ln for ln in ax.lines if len(set(ln.get_xdata())) == 1]
    colours = [mcolors.to_hex(ln.get_color()) for ln in vlines]
    away, back = (mcolors.to_hex(c) for c in (figures.AVOIDING_COLOUR, figures.REFERENCE_COLOUR))
    assert colours == [away, back]  # to "wedge" leaves the reference; to "column" returns
    plt.close(fig)


def test_walls_and_moving_obstacles_are_drawn_and_bound_the_map() -> None:
    from matplotlib.patches import Circle, Polygon

    path = np.stack([np.linspace(0, 40, 50), np.zeros(50)], axis=1)
    h = history(path)
    obstacles = np.array([[20.0, 3.0, 1.0], [30.0, -12.0, 0.8]])
    tracks = {1: np.stack([np.full(50, 30.0), np.linspace(-12, 12, 50)], axis=1)}
    walls = np.array([[10.0, 2.0, 25.0, 2.0, 0.3], [10.0, -2.0, 25.0, -2.0, 0.0]])
    b = figures.trajectory_bounds(h, obstacles, 3.5, 0.5, walls, tracks)
    assert b[3] >= 12.0 + 0.8  # the moving obstacle's whole track is on the map
    fig, ax = plt.subplots(figsize=figures.trajectories_figsize(b))
    plot_trajectories(ax, h, obstacles, 3.5, 0.5, walls=walls, tracks=tracks)
    polys = [p for p in ax.patches if isinstance(p, Polygon)]
    assert len(polys) == 1 + 2  # the thick wall's body, and both walls' detection bands
    discs = [p for p in ax.patches if isinstance(p, Circle) and p.get_alpha() == 0.35]
    assert len(discs) == 7  # the moving obstacle at each of the 7 snapshots
    assert any(tuple(ln.get_xdata()[:2]) == (10.0, 25.0) for ln in ax.lines)  # the thin wall
    plt.close(fig)


def test_run_figures_draw_a_scene_with_walls_and_moving_obstacles(tmp_path) -> None:
    from formation import summary as summary_mod
    from formation.inprocess import run_inprocess
    from formation.scenario import load

    sc = load("crossing", {"scenario.duration_s": 2.0, "controller.motion": "lqr"})
    result = run_inprocess(sc, 0)
    s = summary_mod.build(sc, result, "inprocess", 0)
    paths = figures.run_figures(result.history.arrays(), s, sc, tmp_path)
    assert all(p.stat().st_size > 10000 for p in paths)


def texts(ax) -> list[str]:
    return [t.get_text() for t in ax.texts]


def test_a_partial_history_is_drawn_without_numpy_warnings(recwarn) -> None:
    """A cut recording leaves NaN where a robot has no row (dashboards/figures.py's
    snapshot labels took np.nanmean of all-NaN rows: RuntimeWarning, and the Circles at NaN
    broke tight_layout)."""
    path = np.stack([np.linspace(0, 40, 50), np.linspace(0, 40, 50)], axis=1)
    h = history(path)
    h["positions"][25:] = np.nan  # nothing after the cut
    h["positions"][10, 1] = np.nan  # one robot missing at one sample
    h["errors"][25:] = np.nan
    fig, (a, b) = plt.subplots(2)
    plot_trajectories(a, h, np.zeros((0, 3)), 0.0, 0.5)
    plot_error(b, h, [])
    fig.tight_layout()
    fig.canvas.draw()
    plt.close(fig)
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]
    frames = figures.snapshot_frames(h["positions"], 7)
    assert frames[0] == 0 and frames[-1] == 24  # spread over the samples with data
    assert "no positions in this run (empty)" not in texts(a)


def test_an_empty_history_says_so_in_its_axes(recwarn) -> None:
    h = {"t": np.zeros(0), "positions": np.zeros((0, 3, 2)), "target": np.zeros((0, 2)),
         "errors": np.zeros((0, 3))}  # fmt: skip
    fig, (a, b) = plt.subplots(2)
    plot_trajectories(a, h, np.array([[5.0, 5.0, 1.0]]), 3.5, 0.5)
    plot_error(b, h, [])
    fig.tight_layout()
    fig.canvas.draw()
    plt.close(fig)
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]
    assert "no positions in this run (empty)" in texts(a)
    assert "no formation error in this run (empty)" in texts(b)
    assert len(figures.snapshot_frames(h["positions"], 7)) == 0
