"""Formations as sets of basic points (section 3.1, the paper's F(t) = {f_1, f_2, ...}).

Points are in the formation's own frame (x forward along the direction of
travel, y to the left) and centred on their centroid, so the formation
centre is the virtual target. ``world_points`` rotates them to the target's
heading. The paper's triangle is ``wedge(3, ...)``, its line ``line(3, ...)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _centred(points: np.ndarray) -> np.ndarray:
    return points - points.mean(axis=0)


def line(n: int, spacing: float) -> np.ndarray:
    """A single file along the direction of travel (least area, narrowest)."""
    return _centred(np.stack([-spacing * np.arange(n), np.zeros(n)], axis=1))


def abreast(n: int, spacing: float) -> np.ndarray:
    """A line across the direction of travel."""
    return _centred(np.stack([np.zeros(n), -spacing * np.arange(n)], axis=1))


def wedge(n: int, spacing: float, apex_angle_deg: float = 120.0) -> np.ndarray:
    """A V with its apex ahead: robots alternate on the two legs, ``spacing`` apart.

    For n = 3 it is the isosceles triangle with the given apex angle (the
    paper's "vertex angle of 120 degrees"); 60 degrees gives an equilateral one.
    """
    half = np.deg2rad(apex_angle_deg) / 2
    pts = [(0.0, 0.0)]
    for k in range(1, n):
        rank = (k + 1) // 2
        side = 1.0 if k % 2 else -1.0
        pts.append((-rank * spacing * np.cos(half), side * rank * spacing * np.sin(half)))
    return _centred(np.array(pts))


def circle(n: int, spacing: float) -> np.ndarray:
    """n points on a circle, neighbours ``spacing`` apart."""
    if n == 1:
        return np.zeros((1, 2))
    radius = spacing / (2 * np.sin(np.pi / n))
    a = 2 * np.pi * np.arange(n) / n
    return np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)


def grid(n: int, spacing: float) -> np.ndarray:
    """Rows of ceil(sqrt(n)) robots, ``spacing`` apart."""
    cols = int(np.ceil(np.sqrt(n)))
    k = np.arange(n)
    return _centred(np.stack([-spacing * (k // cols), -spacing * (k % cols)], axis=1).astype(float))


SHAPES = {"line": line, "abreast": abreast, "wedge": wedge, "circle": circle, "grid": grid}


def hull_area(points: np.ndarray) -> float:
    """Area of the convex hull (0 for collinear points): the formation's basic area."""
    pts = sorted(map(tuple, np.round(points, 12)))
    if len(pts) < 3:
        return 0.0

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list = []
    upper: list = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    hull = np.array(lower[:-1] + upper[:-1])
    if len(hull) < 3:
        return 0.0
    x, y = hull[:, 0], hull[:, 1]
    return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


@dataclass(frozen=True)
class Formation:
    """A named formation: its shape and size, for any team size."""

    name: str
    shape: str
    spacing: float
    apex_angle_deg: float = 120.0

    def points(self, n: int) -> np.ndarray:
        """The n basic points in the formation frame, centred."""
        if self.shape == "wedge":
            return wedge(n, self.spacing, self.apex_angle_deg)
        return SHAPES[self.shape](n, self.spacing)

    def area(self, n: int) -> float:
        return hull_area(self.points(n))


def rotation(heading: float) -> np.ndarray:
    c, s = np.cos(heading), np.sin(heading)
    return np.array([[c, -s], [s, c]])


def world_points(points: np.ndarray, heading: float) -> np.ndarray:
    """Formation-frame points rotated to the direction of travel ``heading``."""
    return points @ rotation(heading).T


PAPER_TEAM = 3  # the team the paper switches to a line (section 4); "auto" follows it up to here
AVOID_RULES = ("smallest", "auto")  # [switching] avoid besides a formation's name


def avoid_formation(formations: list[Formation], reference: int, avoid: int | str, n: int) -> int:
    """The formation a team of ``n`` holds while obstacles are detected (``[switching]
    avoid``): a formation's index; ``"smallest"``, the least basic area, the paper's rule
    ("the reference formation will switch to the minimum basic area formation when
    encountering obstacles", section 3, before eq. 7); or ``"auto"`` (the default), that
    rule for teams of up to :data:`PAPER_TEAM` robots and the reference formation for
    larger ones.

    Why "auto": the paper switches because "the reasonable contraction transformation
    formation is beneficial to the obstacle avoidance of the whole MAS", for its three
    robots. For five and eight it is not: a line reorders the team along its heading by up
    to half its length (10.5 m for eight robots 3 m apart), which takes 10-18 s at the
    speed left above the target's, so the team meets the obstacle mid-reshuffle and
    re-forms late. Measured on 24 random scenes of 5 and 8 robots
    (``experiments/probe_safety.py --random 30``, docs/safety.md "Round 7"): 9 pass with the
    switch, 17 without, and the contacts drop from 8 to 1."""
    if isinstance(avoid, int):
        return avoid
    if avoid not in AVOID_RULES:
        raise ValueError(f"switching.avoid: a formation's index or one of {AVOID_RULES}, "
                         f"got {avoid!r}")  # fmt: skip
    if avoid == "auto" and n > PAPER_TEAM:
        return reference
    return smallest_area(formations, n)


def smallest_area(formations: list[Formation], n: int) -> int:
    """Index of the formation with the least basic area (ties: the narrowest)."""

    def key(i: int) -> tuple[float, float]:
        pts = formations[i].points(n)
        return (round(formations[i].area(n), 9), float(np.ptp(pts[:, 1])))

    return min(range(len(formations)), key=key)
