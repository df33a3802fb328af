"""Faults that bite, in process (the one tick loop both runners share): every channel,
seeds, firmware, crashes, communication range, informed robots."""

import numpy as np
import pytest

from formation import summary as summary_mod
from formation.inprocess import run_inprocess
from formation.scenario import load


def paper(seconds: float, **overrides):
    return load("paper", {"scenario.duration_s": seconds, **overrides})


def digest(result):
    return summary_mod.state_digest(result.final_states)


def dropped(result, channel):
    return result.extra["bus"]["channels"][channel]["dropped"]


@pytest.fixture(scope="module")
def quiet():
    return run_inprocess(paper(4.0), 0)


@pytest.mark.parametrize("channel", ["sensor", "command"])
def test_sensor_and_command_faults_change_the_run(quiet, channel):
    r = run_inprocess(paper(4.0, **{f"faults.{channel}.loss": 0.3}), 0)
    assert dropped(r, channel) > 0 and digest(r) != digest(quiet)
    assert r.world_stats.falls == 0


def test_channels_says_which_channels_the_defaults_apply_to(quiet):
    only_share = run_inprocess(paper(4.0, **{"faults.loss": 0.3}), 0)
    assert dropped(only_share, "sensor") == dropped(only_share, "command") == 0
    everywhere = run_inprocess(
        paper(4.0, **{"faults.loss": 0.3, "faults.channels": ["sensor", "command", "share"]}), 0
    )
    for c in ("sensor", "command", "share"):
        assert dropped(everywhere, c) > 0
    assert digest(everywhere) != digest(only_share)


def test_the_fault_pattern_follows_the_run_seed_unless_pinned():
    free = paper(3.0, **{"faults.share.loss": 0.3})

    def pattern(sc, seed):
        r = run_inprocess(sc, seed)
        return r.extra["bus"]["links"], r.extra["bus"]["fault_seed"]

    (a, seed_a), (b, seed_b) = pattern(free, 0), pattern(free, 1)
    assert seed_a != seed_b and a != b
    pinned = free.with_overrides({"faults.seed": 7})
    (c, seed_c), (d, seed_d) = pattern(pinned, 0), pattern(pinned, 1)
    assert seed_c == seed_d == 7 and c == d


def test_a_delayed_command_is_applied_at_the_tick_its_delay_says():
    sc = paper(1.0, **{"faults.command.delay_ms": 10.0})
    r = run_inprocess(sc, 0)
    ch = r.extra["bus"]["channels"]["command"]
    assert ch["median_s"] == pytest.approx(0.010) and ch["max_s"] == pytest.approx(0.010)
    assert r.world_stats.falls == 0


def test_the_brains_are_told_of_commands_applied_otherwise(quiet):
    """A lost command (the plant holds the older one) or a late one: the reading's applied
    torques differ from what was sent, and each agent counts and learns them; a perfect
    link reports every command as sent."""
    lives = quiet.extra["agent_lives"]
    assert [life["overridden_commands"] for life in lives] == [0, 0, 0]
    for faults in ({"faults.command.loss": 0.3}, {"faults.command.delay_ms": 10.0}):
        r = run_inprocess(paper(4.0, **faults), 0)
        told = [life["overridden_commands"] for life in r.extra["agent_lives"]]
        assert min(told) > 0, faults
        text = summary_mod.text(summary_mod.build(paper(4.0, **faults), r, "inprocess", 0))
        assert f"{sum(told)} command(s) not applied as sent" in text


def test_the_firmware_holds_a_robot_whose_brain_crashed_and_none_lets_it_fall():
    crash = {"faults.crashes": [{"agent": 2, "at_s": 1.0}]}  # never restarted
    held = run_inprocess(paper(6.0, **crash), 0)
    assert held.world_stats.falls == 0
    kinds = [e.kind for e in held.world_stats.events if e.robot == 2]
    assert kinds[0] == "firmware_on"
    tilt = held.history.arrays()["tilt"][:, 2]
    assert np.abs(tilt).max() < 0.3
    fell = run_inprocess(paper(6.0, **crash, **{"firmware.mode": "none"}), 0)
    assert fell.world_stats.falls == 1


def test_a_restarted_agent_rejoins_and_the_team_reforms():
    sc = paper(12.0, **{"faults.crashes": [{"agent": 0, "at_s": 3.0, "down_s": 3.0}]})
    r = run_inprocess(sc, 0)
    h = r.history.arrays()
    t, team, err = h["t"], h["team_size"], h["errors"]
    down = (t > 3.5) & (t < 6.0)
    assert (team[down][:, 0] == 0).all() and (team[down][:, 1:] == 2).all()
    assert (team[t > 7.0] == 3).all()
    assert np.isnan(err[down][:, 0]).all() and np.isfinite(err[t > 7.0]).all()
    lives = [(a["agent"], a["incarnation"], a["joined_tick"]) for a in r.extra["agent_lives"]]
    assert (0, 1, 1200) in lives


def test_a_distance_graph_does_not_deliver_beyond_its_range():
    near = run_inprocess(paper(3.0, **{"graph.kind": "distance", "graph.radius_m": 50.0}), 0)
    assert near.extra["bus"]["channels"]["share"]["out_of_range"] == 0
    far = run_inprocess(paper(3.0, **{"graph.kind": "distance", "graph.radius_m": 3.0}), 0)
    share = far.extra["bus"]["channels"]["share"]
    # robots 0 and 1 start 1 m apart, robot 2 about 5 m from both
    assert share["out_of_range"] > 0.3 * share["sent"]
    assert share["delivered"] + share["out_of_range"] + share["dropped"] >= share["sent"] - 12


def test_uninformed_robots_with_a_partition_degrade_and_recover():
    """Only robot 0 knows the target; robots 1 and 2 learn it through shares. Cut robot 0
    off from them for the first 4 s: they form around where they stand while the target
    leaves, and the error grows; once the partition heals they learn the target and catch
    up (at the protocol's pace, k_u = 0.25 m/s per unit of u2)."""
    informed = {"target.informed": [0]}
    cut = {"faults.partitions": [{"links": [[0, 1], [0, 2]], "start_s": 0.0, "end_s": 4.0}]}
    ok = run_inprocess(paper(30.0, **informed), 0)
    bad = run_inprocess(paper(30.0, **informed, **cut), 0)

    def team_error(r):
        from formation.history import team_error as te

        h = r.history.arrays()
        return h["t"], te(h["errors"])

    t, e_ok = team_error(ok)
    _, e_bad = team_error(bad)
    during = (t > 3.0) & (t < 6.0)
    after = t > 26.0
    assert np.nanmean(e_bad[during]) > 2 * np.nanmean(e_ok[during]) + 0.5
    assert np.nanmean(e_bad[after]) < 0.5
    assert np.nanmean(e_bad[after]) < 0.2 * np.nanmean(e_bad[during])


def test_a_robot_that_never_hears_of_a_detection_keeps_its_formation():
    """Robot 2 is cut off from everyone for the whole run: when the others see obstacles
    and switch to the line, it keeps the triangle until it detects them itself."""
    # Two obstacles met at ~5 s (the paper's at ~34 s): the same switch, a third of the run.
    near = [{"center": [7.0, 8.5], "radius_m": 1.0}, {"center": [9.5, 6.5], "radius_m": 1.0}]
    sc = load(
        "paper",
        {
            "scenario.duration_s": 12.0,
            "obstacles": near,
            "faults.partitions": [{"links": [[0, 2], [1, 2]], "start_s": 0.0, "end_s": 12.0}],
        },
    )
    r = run_inprocess(sc, 0)
    first = {i: next((s.t for s in sw if s.to_formation == 1), None)
             for i, sw in enumerate(r.switches)}  # fmt: skip
    assert first[0] is not None and first[1] is not None
    assert first[2] is None or first[2] > min(first[0], first[1]) + 0.5


def test_a_blind_brain_hands_its_robot_to_the_firmware_instead_of_felling_it():
    """A 1 s sensor outage on every robot of a team of 4 at 1.5 m/s, heading 120 deg: run on
    predictions every robot fell; with the default blind_hold_s (0.2 s) the firmware holds
    each one from 0.2 s into the outage, and the team re-forms after it."""
    sc = load("paper", {
        "scenario.duration_s": 30.0, "robots": [], "team.count": 4, "obstacles": [],
        "target.heading": 120.0, "target.speed_m_s": 1.5,
        "faults.partitions": [{"links": "all", "channels": ["sensor"], "start_s": 5.0,
                               "end_s": 6.0}],
    })  # fmt: skip
    held = summary_mod.build(sc, run_inprocess(sc, 0), "inprocess", 0)
    assert held["fallen"] == 0 and held["firmware_takeovers"] == 4
    Ts = sc.agents[0].control_period
    assert [life["blind_ticks"] for life in held["agent_lives"]] == [round(0.8 / Ts)] * 4
    assert held["formation_error_m"]["final"] < 0.5
    never = sc.with_overrides({"controller.blind_hold_s": "none"})
    fell = summary_mod.build(never, run_inprocess(never, 0), "inprocess", 0)
    assert fell["fallen"] == 4 and fell["firmware_takeovers"] == 0
