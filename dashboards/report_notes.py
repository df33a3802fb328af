"""The notes of :mod:`dashboards.report`: what a reader must know before comparing runs.

A run is partial when its data end before the run did (the summary's ``sim_time_s``, else
the recording's scenario duration): the robots' positions stop early (the history's last
sample: a robot has a position, fallen or not, at every sample), or the formation error
does while a robot that has not fallen is still there. A fallen robot has no formation error from its fall on (NaN), so
a team that all fell is not a partial run: it is said apart ("all robots fallen from ...").
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any, Protocol

from dashboards.paths import Paths


class Run(Protocol):
    """What the notes read of a :class:`dashboards.report.Run` (which imports this module)."""

    label: str
    summary: dict | None
    recording: Any  # dashboards.report.Recording | None
    scenario: str
    n_robots: int
    duration_s: float
    planned_s: float | None
    complete: bool
    period_s: float

    def data_end(self) -> dict[str, float | None]: ...


def _secs(t: float) -> str:
    return f"{t:.3g} s"


def fall_times(run: Run) -> dict[int, float]:
    """robot -> the time it fell: the summary's fall events, else the recording's."""
    out: dict[int, float] = {}
    if run.summary is not None:
        for ev in run.summary.get("events") or []:
            if isinstance(ev, dict) and ev.get("kind") == "fall" and "robot" in ev:
                out.setdefault(int(ev["robot"]), float(ev.get("t", 0.0)))
    elif run.recording is not None:
        falls = run.recording.entity(Paths.event("fall"))
        for t, text in zip(falls.times, falls.texts()):
            m = re.search(r"robot (\d+)", text)
            if m:
                out.setdefault(int(m.group(1)), float(t))
    return out


def _all_fallen(run: Run) -> float | None:
    """When the last robot of the team fell (None: one never did)."""
    falls = fall_times(run)
    return max(falls.values()) if run.n_robots and len(falls) >= run.n_robots else None


def run_notes(run: Run) -> list[str]:
    """Whether ``run`` is empty or partial (its data end before the run did)."""
    ends = run.data_end()
    if all(v is None for v in ends.values()):
        return [f"{run.label}: empty, no positions and no formation error recorded"]
    fallen = _all_fallen(run)
    error = ends["formation error"]
    if fallen is not None and (error is None or fallen <= error + 1.5 * run.period_s):
        del ends["formation error"]  # none after every robot fell: the falls say why
    of = run.planned_s if run.planned_s is not None else run.duration_s
    short = [f"no {what}" if end is None else f"{what} up to t = {end:.2f} s"
             for what, end in ends.items() if end is None or end < of - 2.5 * run.period_s]  # fmt: skip
    if not run.complete:
        return [", ".join([f"{run.label}: partial, the run stopped at {_secs(run.duration_s)}",
                           *short])]  # fmt: skip
    return [f"{run.label}: partial, {' and '.join(short)} of a {_secs(of)} run"] if short else []


def fall_notes(run: Run) -> list[str]:
    """That every robot fell, and when: no formation error from then on."""
    fallen = _all_fallen(run)
    return [] if fallen is None else [
        f"{run.label}: all robots fallen from t = {fallen:.2f} s (no formation error after)"
    ]  # fmt: skip


def compare_notes(runs: Sequence[Run]) -> list[str]:
    """One note per way the compared runs differ: duration, team size, scenario."""
    ways = (
        ("duration", lambda r: round(r.duration_s, 6), lambda r: _secs(r.duration_s)),
        ("team size", lambda r: r.n_robots, lambda r: f"{r.n_robots} robot" + "s" * (r.n_robots != 1)),
        ("scenario", lambda r: r.scenario, lambda r: r.scenario or "?"),
    )  # fmt: skip
    return [f"the runs differ in {what}: " + ", ".join(f"{r.label} {shown(r)}" for r in runs)
            for what, value, shown in ways if len({value(r) for r in runs}) > 1]  # fmt: skip


def notes_of(runs: Sequence[Run]) -> list[str]:
    return compare_notes(runs) + [n for r in runs for n in run_notes(r) + fall_notes(r)]
