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


def test_the_summary_tells_relaxed_barriers_boxed_in_robots_and_give_ways_in_one_line() -> None:
    t = np.arange(4) * 0.05
    h = {"t": t, "relaxed": np.array([[0, 1], [0, 2], [0, 0], [1, 0]]),
         "boxed": np.array([[False, True], [False, True], [False, False], [False, False]]),
         "giving_way": np.array([[False, False], [True, False], [True, False], [False, False]])}  # fmt: skip
    events = summary_mod.filter_events(h)
    assert events["relaxed"] == [
        {"t": 0.0, "robot": 1, "duration_s": 0.1, "obstacles": True},
        {"t": 0.15, "robot": 0, "duration_s": 0.0, "obstacles": False},
    ]
    assert events["boxed"] == [{"t": 0.0, "robot": 1, "duration_s": 0.1}]
    assert events["gave_way"] == [{"t": 0.05, "robot": 0, "duration_s": 0.1}]
    assert summary_mod._filter_line(events) == [
        "  safety filter: barriers relaxed 2 time(s), robots 0, 1 (1 of them on obstacles); "
        "boxed in 1 time(s), robots 1; gave way 1 time(s), robots 0"
    ]
    quiet = {"relaxed": [], "boxed": [], "gave_way": []}
    assert summary_mod._filter_line(quiet) == [] and summary_mod._filter_line(None) == []


def account(**changes) -> dict:
    """A hand-built summary of a 90 s run of three robots, with ``changes``."""
    s = {"scenario": "paper", "agents": 3, "controller": "l1", "mode": "inprocess", "seed": 0,
         "sim_time_s": 90.0, "ticks": 18000, "wall_time_s": 12.5, "real_time_factor": 7.2,
         "formation_error_m": {"final": 0.01, "rms": 0.5, "max": 2.3, "rms_steady": 0.02},
         "collisions": 0, "fallen": 0, "min_clearance_m": 1.0, "formation_switches": [],
         "final_state_digest": "0" * 64, "steady_window_s": 10.0}  # fmt: skip
    return {**s, **changes}


def test_the_text_names_the_window_the_steady_rms_was_taken_over() -> None:
    assert "rms over last 10 s 0.0200 m" in summary_mod.text(account())
    short = summary_mod.text(account(sim_time_s=3.0, ticks=600))
    assert "rms over the whole run (3.00 s) 0.0200 m" in short  # not "last 10 s"
    assert "last 10 s" not in short
    assert "rms over last 2.5 s" in summary_mod.text(account(sim_time_s=3.0, steady_window_s=2.5))
    assert "rms over last 5 s" in summary_mod.text(account(steady_window_s=5.0))


def test_the_text_counts_in_the_singular_and_gives_short_runs_their_digits() -> None:
    one = summary_mod.text(account(agents=1, sim_time_s=0.005, ticks=1, wall_time_s=0.0018,
                                   real_time_factor=2.8))  # fmt: skip
    head, times, error, *_ = one.splitlines()
    assert head.startswith("paper: 1 robot, l1, inprocess")
    assert times == "  simulated 0.005 s in 1 tick, wall 0.0018 s (2.8x real time)"
    assert "rms over the whole run (0.005 s)" in error
    many = summary_mod.text(account()).splitlines()
    assert many[0].startswith("paper: 3 robots,")
    assert many[1] == "  simulated 90.00 s in 18000 ticks, wall 12.50 s (7.2x real time)"


def test_the_text_of_a_run_without_samples_or_wall_time_says_so() -> None:
    nan = float("nan")
    empty = account(sim_time_s=0.0, ticks=0, wall_time_s=0.0, real_time_factor=None,
                    formation_error_m={"final": nan, "rms": nan, "max": nan, "rms_steady": nan})  # fmt: skip
    lines = summary_mod.text(empty).splitlines()
    assert lines[1] == "  simulated 0.00 s in 0 ticks, wall 0.00 s (real time factor unknown)"
    assert lines[2] == "  formation error: none (no standing robot was sampled)"


def _run_text(**overrides) -> str:
    from formation.inprocess import run_inprocess
    from formation.scenario import load

    sc = load("paper", {"scenario.duration_s": 2.0, **overrides})
    return summary_mod.text(summary_mod.build(sc, run_inprocess(sc, 0), "inprocess", 0))


def test_the_text_says_what_was_injected_and_what_the_bus_did_with_it() -> None:
    text = _run_text(**{
        "faults.seed": 4,
        "faults.share": {"loss": 0.2, "duplicate": 0.1},
        "faults.command": {"delay_ms": 5.0},
        "faults.partitions": [{"links": [["plant", 0], [0, "plant"]], "start_s": 0.5,
                               "end_s": 1.5}],
    })  # fmt: skip
    assert ("  faults (seed 4): command delay 5 ms; share loss 0.2, duplicate 0.1; "
            "partition 0->plant, plant->0 0.5-1.50 s") in text.splitlines()  # fmt: skip
    bus = next(line for line in text.splitlines() if line.startswith("  bus: "))
    assert " by partitions)" in bus and " duplicated, " in bus
    # robot 0 heard nothing for 1 s: its firmware held it, said without a membership event
    assert "  firmware took over 1 time(s) (no fresh command)" in text.splitlines()
    # and its brain, without readings for more than blind_hold_s (0.2 s), held it 0.8 s
    assert ("  brains without a recent reading held their robots (ticks: robot 0 160; "
            "controller.blind_hold_s)") in text.splitlines()  # fmt: skip


def test_without_firmware_the_text_says_the_watchdog_cut_the_torques_not_that_it_held() -> None:
    cut = {"faults.partitions": [{"links": [[0, "plant"]], "start_s": 0.5, "end_s": 0.8}]}
    held = _run_text(**cut).splitlines()
    assert "  firmware took over 1 time(s) (no fresh command)" in held
    none = _run_text(**cut, **{"firmware.mode": "none"}).splitlines()
    assert "  the watchdog cut the torques 1 time(s) (firmware none) (no fresh command)" in none
    assert not any("firmware took over" in line for line in none)


def test_the_text_of_a_run_without_faults_says_none_and_counts_shares_out_of_range() -> None:
    quiet = _run_text()
    assert "faults" not in quiet and "firmware" not in quiet and "partitions" not in quiet
    far = _run_text(**{"graph.kind": "distance", "graph.radius_m": 1.5})
    bus = next(line for line in far.splitlines() if line.startswith("  bus: "))
    assert "from beyond the range, discarded)" in bus


def test_the_text_says_when_a_realtime_run_fell_behind_its_pace() -> None:
    """A realtime run asked for 20x that reached 8.1x said nothing of it."""
    behind = summary_mod.text(account(clock="realtime", realtime_speed=20.0, real_time_factor=8.1))
    assert "(8.1x real time, BEHIND the 20x its realtime clock asked)" in behind
    kept = summary_mod.text(account(clock="realtime", realtime_speed=1.0, real_time_factor=0.99))
    assert "BEHIND" not in kept
    assert "BEHIND" not in summary_mod.text(account())  # lock-step: no pace asked
