"""What a run leaves behind, whatever ran it: samples per protocol tick and the end state.

The plant and every agent record typed samples at every protocol tick
(:class:`PlantSample`, :class:`AgentSample`), in either runner; :func:`build`
joins them by tick into one :class:`RunHistory` that the summary, the figures
and the tests read.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from agents.pace import path_time


class PlantSample(NamedTuple):
    """What the plant knows at a protocol tick: every robot's pose and tilt."""

    tick: int
    t: float
    positions: np.ndarray  # (n, 2)
    headings: np.ndarray  # (n,)
    tilt: np.ndarray  # (n,)


class AgentSample(NamedTuple):
    """What one agent decided at a protocol tick: its formation point, its formation."""

    tick: int
    t: float
    offset: tuple[float, float]  # d_i: its assigned point relative to the target (world frame)
    formation: int
    team: int  # robots in the formation it computes (itself and the members it knows)
    fallen: bool
    # Its safety filter at that tick (agents.safety): 0 every barrier kept, 1 robot barriers
    # relaxed, 2 obstacle barriers too (the least-violating command: a contact may follow).
    relaxed: int = 0
    boxed: bool = False  # it said it is boxed in between robots (NeighbourShare.boxed)
    giving_way: bool = (
        False  # it was giving way to a robot it met face to face (agents/standoff.py)
    )
    behind: float = 0.0  # D: its delay on the target path's schedule, s (agents/pace.py)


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
    team: list[np.ndarray] = field(default_factory=list)  # (n,) team size each agent sees, 0: down
    relaxed: list[np.ndarray] = field(default_factory=list)  # (n,) AgentSample.relaxed
    boxed: list[np.ndarray] = field(default_factory=list)  # (n,) AgentSample.boxed
    giving_way: list[np.ndarray] = field(default_factory=list)  # (n,) AgentSample.giving_way
    behind: list[float] = field(default_factory=list)  # the team's schedule delay D, s

    def add(self, t, positions, headings, slots, errors, formations, target, tilt,
            team=None, relaxed=None, boxed=None, giving_way=None, behind=0.0) -> None:  # fmt: skip
        self.t.append(float(t))
        self.positions.append(np.array(positions, dtype=float))
        self.headings.append(np.array(headings, dtype=float))
        self.slots.append(np.array(slots, dtype=float))
        self.errors.append(np.array(errors, dtype=float))
        self.formations.append(np.array(formations, dtype=int))
        self.target.append(np.array(target, dtype=float))
        self.tilt.append(np.array(tilt, dtype=float))
        n = self.n_agents
        self.team.append(np.zeros(n, dtype=int) if team is None else np.array(team, dtype=int))
        self.relaxed.append(
            np.zeros(n, dtype=int) if relaxed is None else np.array(relaxed, dtype=int)
        )
        self.boxed.append(np.zeros(n, dtype=bool) if boxed is None else np.array(boxed, dtype=bool))
        self.giving_way.append(
            np.zeros(n, dtype=bool) if giving_way is None else np.array(giving_way, dtype=bool)
        )
        self.behind.append(float(behind))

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
            "team_size": np.array(self.team, dtype=int).reshape(-1, self.n_agents),
            "relaxed": np.array(self.relaxed, dtype=int).reshape(-1, self.n_agents),
            "boxed": np.array(self.boxed, dtype=bool).reshape(-1, self.n_agents),
            "giving_way": np.array(self.giving_way, dtype=bool).reshape(-1, self.n_agents),
            "behind": np.array(self.behind, dtype=float),
        }

    def save(self, path: str | os.PathLike[str]) -> None:
        # allow_pickle named so that **arrays cannot fill it; every array is numeric.
        np.savez_compressed(path, allow_pickle=False, **self.arrays())


def build(
    plant: Iterable[PlantSample],
    agents: Iterable[Iterable[AgentSample]],
    target: Callable[[float], tuple[float, ...]],
) -> RunHistory:
    """Join the plant's samples and each agent's (all its lives) by tick.

    Robot i's slot is the true target c(t - D) plus the point d_i its agent chose (D the
    team's delay on the path's schedule, the largest an agent holds: agents/pace.py), and
    its error |P_i - (c(t - D) + d_i)| with P_i the plant's (true) position: an agent
    that only estimates the target is measured against the real one. An
    agent without a sample at a tick (down, paused, not started) gets NaN for
    its error and slot and formation -1; a fallen robot NaN for its error.
    """
    plant = list(plant)
    per_agent = [{s.tick: s for s in samples} for samples in agents]
    n = len(per_agent)
    h = RunHistory(n)
    nan = (math.nan, math.nan)
    for ps in plant:
        got = [a.get(ps.tick) for a in per_agent]
        # The team's place on the path's schedule: the largest delay D an agent holds
        # (agents/pace.py; 0 when the target keeps its schedule).
        behind = max((s.behind for s in got if s), default=0.0)
        c = target(path_time(ps.t, behind))
        slots = np.array([(c[0] + s.offset[0], c[1] + s.offset[1]) if s else nan for s in got])
        errors = np.hypot(*(ps.positions - slots).T)
        errors[[bool(s and s.fallen) for s in got]] = math.nan
        h.add(
            ps.t,
            ps.positions,
            ps.headings,
            slots,
            errors,
            [s.formation if s else -1 for s in got],
            c[:2],
            ps.tilt,
            [s.team if s else 0 for s in got],
            [s.relaxed if s else 0 for s in got],
            [s.boxed if s else False for s in got],
            [s.giving_way if s else False for s in got],
            behind,
        )
    return h


def team_error(errors: np.ndarray) -> np.ndarray:
    """Formation error e(t) = sqrt(mean_i |P_i - (c(t - D) + d(P_i))|^2) over standing robots.

    c(t - D) is the virtual target on the team's schedule (agents/pace.py; D = 0 when the
    target keeps its time), d(P_i) the world-frame point robot i is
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
