"""One colour per robot, the same in the Rerun recording and in the matplotlib figures.

Robots 0-9 get Tableau's tab10, matplotlib's default qualitative cycle (its
colours are told apart easily, also by most colour-blind readers). From
robot 10 on, hues follow the golden-ratio sequence ``h_k = h_0 + k / phi
(mod 1)``: every new hue falls in the widest gap left by the previous ones,
so neighbours in number are far apart on the colour wheel. Saturation and
value take four levels in turn so that two close hues still differ. The
sequence is deterministic and never light enough to vanish on white. A
candidate too close to a colour already given (every RGB channel within
``MIN_DISTANCE``) is skipped, for up to ``MAX_SKIPS`` candidates in a row:
the first 140 robots are told apart at that distance; past that the space
of such colours is used up, and later robots get the next candidate that
no robot has exactly: no two robots of any team share a colour.

Colours are 8-bit RGB tuples (what Rerun takes); :func:`mpl` turns one into
matplotlib's 0-1 floats.
"""

from __future__ import annotations

import colorsys
import math

import numpy as np

RGB = tuple[int, int, int]

TAB10: tuple[RGB, ...] = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)  # fmt: skip
GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0  # 1 / phi
HUE_0 = 0.07
LEVELS = ((0.85, 0.80), (0.60, 0.60), (0.95, 0.55), (0.55, 0.90))  # (saturation, value)
MIN_DISTANCE = 12  # per RGB channel: closer than this counts as the same colour
MAX_SKIPS = 64

# What is not a robot. The figures draw the team and the target black on white; Rerun's
# viewer is dark, so there they are FOREGROUND (near white).
GREY: RGB = (120, 120, 120)
LIGHT: RGB = (170, 170, 170)
FOREGROUND: RGB = (235, 235, 235)
RED: RGB = (230, 30, 30)
AMBER: RGB = (255, 170, 0)

_given: list[RGB] = list(TAB10)
_next_k = 0


def _far(c: RGB, given: np.ndarray) -> bool:
    """No colour in ``given`` (m, 3) within ``MIN_DISTANCE`` of ``c`` on every channel."""
    return bool(np.all(np.max(np.abs(given - np.asarray(c)), axis=1) >= MIN_DISTANCE))


def _candidate(k: int) -> RGB:
    s, v = LEVELS[k % len(LEVELS)]
    r, g, b = colorsys.hsv_to_rgb((HUE_0 + k * GOLDEN) % 1.0, s, v)
    return round(r * 255), round(g * 255), round(b * 255)


def robot_colour(i: int) -> RGB:
    """Robot ``i``'s colour (``i >= 0``); distinct from every other robot's."""
    global _next_k
    if i < 0:
        raise ValueError(f"robot index must be >= 0, got {i}")
    while len(_given) <= i:
        taken = set(_given)
        given = np.array(_given)
        pick = None
        for skip in range(MAX_SKIPS):
            c = _candidate(_next_k + skip)
            if _far(c, given):
                pick, used = c, skip + 1
                break
        if pick is None:  # nothing far enough left: the first candidate nobody has
            used = next(s + 1 for s in range(1 << 20) if _candidate(_next_k + s) not in taken)
            pick = _candidate(_next_k + used - 1)
        _next_k += used
        _given.append(pick)
    return _given[i]


def robot_colours(n: int) -> list[RGB]:
    """The colours of robots 0..n-1."""
    return [robot_colour(i) for i in range(n)]


def shade(c: RGB, f: float) -> RGB:
    """``c`` mixed with white by fraction ``0.7 f`` (0: ``c`` itself): a robot's second series."""
    r, g, b = (int(v + (255 - v) * 0.7 * f) for v in c)
    return r, g, b


def mpl(c: RGB) -> tuple[float, float, float]:
    """``c`` as matplotlib's 0-1 floats."""
    r, g, b = (v / 255.0 for v in c)
    return r, g, b
