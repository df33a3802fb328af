"""What a run leaves behind, whatever ran it: samples per protocol tick and the end state.

Both the in-process runner and the distributed runtime fill a
:class:`RunHistory`; the summary, the figures and the tests read it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class RunHistory:
    """Samples taken at every protocol tick (formation period)."""

    n_agents: int
    t: list[float] = field(default_factory=list)
    positions: list[np.ndarray] = field(default_factory=list)  # (n, 2) per sample
    headings: list[np.ndarray] = field(default_factory=list)  # (n,)
    slots: list[np.ndarray] = field(default_factory=list)  # (n, 2): assigned point in world
    errors: list[np.ndarray] = field(default_factory=list)  # (n,), NaN when fallen
    formations: list[np.ndarray] = field(default_factory=list)  # (n,) formation index
    target: list[np.ndarray] = field(default_factory=list)  # (2,)
    tilt: list[np.ndarray] = field(default_factory=list)  # (n,)

    def add(self, t, positions, headings, slots, errors, formations, target, tilt) -> None:
        self.t.append(float(t))
        self.positions.append(np.array(positions, dtype=float))
        self.headings.append(np.array(headings, dtype=float))
        self.slots.append(np.array(slots, dtype=float))
        self.errors.append(np.array(errors, dtype=float))
        self.formations.append(np.array(formations, dtype=int))
        self.target.append(np.array(target, dtype=float))
        self.tilt.append(np.array(tilt, dtype=float))

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "t": np.array(self.t),
            "positions": np.array(self.positions).reshape(-1, self.n_agents, 2),
            "headings": np.array(self.headings).reshape(-1, self.n_agents),
            "slots": np.array(self.slots).reshape(-1, self.n_agents, 2),
            "errors": np.array(self.errors).reshape(-1, self.n_agents),
            "formations": np.array(self.formations).reshape(-1, self.n_agents),
            "target": np.array(self.target).reshape(-1, 2),
            "tilt": np.array(self.tilt).reshape(-1, self.n_agents),
        }

    def save(self, path) -> None:
        np.savez_compressed(path, **self.arrays())


def team_error(errors: np.ndarray) -> np.ndarray:
    """Formation error e(t) = sqrt(mean_i |P_i - (c(t) + d(P_i))|^2) over standing robots.

    c(t) is the virtual target, d(P_i) the world-frame point robot i is
    mapped to (Theorem 3.1) in the formation it holds. See docs/model.md.
    """
    with np.errstate(invalid="ignore"):
        sq = np.where(np.isfinite(errors), errors**2, np.nan)
        count = np.isfinite(errors).sum(axis=1)
        mean = np.nansum(np.nan_to_num(sq), axis=1) / np.maximum(count, 1)
    out = np.sqrt(mean)
    out[count == 0] = np.nan
    return out


def error_stats(t: np.ndarray, e: np.ndarray, steady_window: float) -> dict[str, float]:
    """final, rms, max and rms_steady (over the last ``steady_window`` seconds)."""
    ok = np.isfinite(e)
    if not ok.any():
        nan = float("nan")
        return {"final": nan, "rms": nan, "max": nan, "rms_steady": nan}
    t, e = t[ok], e[ok]
    steady = t >= t[-1] - steady_window
    return {
        "final": float(e[-1]),
        "rms": float(np.sqrt(np.mean(e**2))),
        "max": float(np.max(e)),
        "rms_steady": float(np.sqrt(np.mean(e[steady] ** 2))),
    }
