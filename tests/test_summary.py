"""formation/summary.py: what a run's summary says about its safety filters."""

from __future__ import annotations

import numpy as np

from formation import summary as summary_mod


def test_episodes_are_runs_of_flagged_samples_per_robot_with_their_worst_flag() -> None:
    t = np.arange(8) * 0.05
    flags = np.array([[0, 0], [1, 0], [2, 0], [0, 1], [0, 1], [1, 0], [0, 0], [0, 1]])
    got = summary_mod.episodes(t, flags)
    assert got == [
        {"t": 0.05, "robot": 0, "duration_s": 0.1, "worst": 2},
        {"t": 0.15, "robot": 1, "duration_s": 0.1, "worst": 1},
        {"t": 0.25, "robot": 0, "duration_s": 0.05, "worst": 1},
        {"t": 0.35, "robot": 1, "duration_s": 0.0, "worst": 1},  # to the last sample
    ]
    assert summary_mod.episodes(t, np.zeros((8, 2), int)) == []


def test_the_summary_tells_relaxed_barriers_and_boxed_in_robots_in_one_line() -> None:
    t = np.arange(4) * 0.05
    h = {"t": t, "relaxed": np.array([[0, 1], [0, 2], [0, 0], [1, 0]]),
         "boxed": np.array([[False, True], [False, True], [False, False], [False, False]])}  # fmt: skip
    events = summary_mod.filter_events(h)
    assert events["relaxed"] == [
        {"t": 0.0, "robot": 1, "duration_s": 0.1, "obstacles": True},
        {"t": 0.15, "robot": 0, "duration_s": 0.0, "obstacles": False},
    ]
    assert events["boxed"] == [{"t": 0.0, "robot": 1, "duration_s": 0.1}]
    assert summary_mod._filter_line(events) == [
        "  safety filter: barriers relaxed 2 time(s), robots 0, 1 (1 of them on obstacles); "
        "boxed in 1 time(s), robots 1"
    ]
    quiet = {"relaxed": [], "boxed": []}
    assert summary_mod._filter_line(quiet) == [] and summary_mod._filter_line(None) == []
