"""Which files of a run folder belong together, for :mod:`dashboards.report`.

A folder can hold a summary.json and a recording.rrd of two different runs
(a run written over an earlier one's folder, files copied around). The
report draws its figures from the recording and its table from the summary,
so a pair of two runs would be a figure of one run captioned with the
numbers of another: :func:`paired_summary` refuses it. The summary names its
recording (``recording.run_id``, ``recording.path``; no ``recording``: the
run was not recorded) and the recording names its run (``scenario/info``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dashboards.runinfo import RunInfo


class ReportError(ValueError):
    """A path that holds no run, or files of two runs given as one."""


def _mismatch(summary: dict, rec_run_id: str, rrd: Path) -> str | None:
    """Why ``summary`` is not of the run recorded in ``rrd`` (None: it is, or cannot be told)."""
    section = summary.get("recording")
    if not isinstance(section, dict):
        # A run the launcher attached to was recorded (if at all) by a recorder started
        # with it by hand (docker-compose.yml): the same run id is the same run.
        attached = (summary.get("processes") or {}).get("run_id")
        if attached and attached == rec_run_id:
            return None
        return "says its run was not recorded" + (f" (run {attached})" if attached else "")
    ours = section.get("run_id")
    if ours and rec_run_id and ours != rec_run_id:
        return f"is of run {ours}, the recording of run {rec_run_id}"
    if not ours and section.get("path") and Path(section["path"]).resolve() != rrd.resolve():
        return f"names another recording ({section['path']})"  # an interrupted run's summary
    return None


def paired_summary(summary: dict | None, summary_path: Path, rec_run_id: str | None,
                   rrd: Path, rrd_given: bool) -> dict | None:  # fmt: skip
    """``summary`` if it is of the run recorded in ``rrd`` (``rec_run_id`` None: no recording
    there). Otherwise, with the .rrd given, None (the recording alone, as any .rrd is read);
    with the folder given, a :class:`ReportError` naming both files."""
    if rrd_given and rrd.name != "recording.rrd":
        return None  # a recording among others: its folder's summary may be another run's
    if summary is None or rec_run_id is None:
        return summary
    why = _mismatch(summary, rec_run_id, rrd)
    if why is None:
        return summary
    if rrd_given:
        return None
    raise ReportError(f"{summary_path} and {rrd}: not of one run (the summary {why}); "
                      "give the .rrd alone, or rerun into a new --out")  # fmt: skip


def map_extras(info: RunInfo, t: np.ndarray) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """The walls (rows x1, y1, x2, y2, thickness) and the moving obstacles' tracks at ``t``
    of the run ``info`` describes: what the run's own trajectories.png draws besides the
    discs (dashboards.figures.write_figures), so the report's map is the same map."""
    return np.asarray(info.walls, dtype=float).reshape(-1, 5), info.obstacle_tracks(t)


def summary_scenario(summary: dict | None) -> Any:
    """The scenario a summary names, with the run's overrides (flags and --set), if it
    still loads (None otherwise): a run's facts when no recording has them."""
    from formation.scenario import ScenarioError, load

    if not summary or not summary.get("scenario_file"):
        return None
    try:
        sc = load(summary["scenario_file"], summary.get("scenario_overrides") or {})
        return sc.with_controller(summary["controller"]) if summary.get("controller") else sc
    except (ScenarioError, OSError, ValueError):
        return None
