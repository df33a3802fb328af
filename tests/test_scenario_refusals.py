"""Keys that would do nothing are refused, and each refusal names the key that is wrong.

A user-testing pass found keys accepted without effect (loss on no channel, a graph range on
a fixed graph, a wedge's angle on a line, ...) and messages that blamed the wrong key (the
control period for a short duration, ``center: missing`` for a misspelt ``centre``).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from formation.scenario import ScenarioError, load

# A small team, 2 s: the defaults everywhere else.
BASE = "[scenario]\nduration_s = 2.0\n[team]\ncount = 3\n"


def bad(tmp_path: Path, text: str, overrides: dict | None = None) -> str:
    """The one-line error of ``BASE + text``, checked to name the file."""
    p = tmp_path / "bad.toml"
    p.write_text(BASE + text)
    with pytest.raises(ScenarioError) as exc:
        load(p, overrides)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: ") and "\n" not in msg
    return msg.removeprefix(f"{p}: ")


def good(tmp_path: Path, text: str, overrides: dict | None = None):
    p = tmp_path / "good.toml"
    p.write_text(BASE + text)
    return load(p, overrides)


# -- 1. faults that act on nothing -----------------------------------------------------------
@pytest.mark.parametrize("key", ["loss = 0.5", "delay_ms = 20", "jitter_ms = 5", "duplicate = 0.1"])
def test_a_fault_on_an_empty_channel_list_is_refused_naming_faults_channels(tmp_path, key):
    msg = bad(tmp_path, f"[faults]\nchannels = []\n{key}\n")
    name = key.split(" ")[0]
    assert msg.startswith(f"faults.channels: empty, so faults.{name} would act on no channel")


def test_the_channels_and_loss_flags_with_no_channel_are_refused(tmp_path, capsys):
    from formation.cli import main

    p = tmp_path / "two.toml"
    p.write_text(BASE)
    argv = ["run", str(p), "--channels", "", "--loss", "0.5", "--out", str(tmp_path / "r")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "faults.channels: empty, so faults.loss would act on no" in err[0]


def test_channels_without_a_fault_of_their_own_are_refused(tmp_path):
    # [faults.share] and [faults.sensor] are per-channel: channels would carry nothing.
    text = '[faults]\nchannels = ["sensor"]\n[faults.share]\nloss = 0.5\n'
    assert bad(tmp_path, text).startswith(
        "faults.channels: lists the channels [faults]'s own link keys act on, but [faults] "
        "sets none"
    )
    assert good(tmp_path, '[faults]\nchannels = ["sensor"]\nloss = 0.0\n')  # a zero is a value


@pytest.mark.parametrize(
    "text, message",
    [
        ('[faults]\njitter = "normal"\n', "faults.jitter: does nothing without jitter_ms on the "
         "channels it acts on (share)"),
        ('[faults]\nloss = 0.1\nreorder_ms = 80\n', "faults.reorder_ms: does nothing without "
         "reorder on the channels it acts on (share)"),
        ('[faults.sensor]\ndelay_ms = 5\njitter = "normal"\n', "faults.sensor.jitter: does "
         "nothing without jitter_ms on the sensor channel"),
        ('[[faults.links]]\nsrc = "plant"\ndst = 0\nreorder_ms = 80\n',
         "faults.links[0].reorder_ms: does nothing without reorder on link plant->0"),
    ],
)  # fmt: skip
def test_a_key_that_only_shapes_another_is_refused_where_that_one_is_zero(tmp_path, text,
                                                                          message):  # fmt: skip
    assert bad(tmp_path, text).startswith(message)


def test_a_shaping_key_that_acts_somewhere_is_accepted(tmp_path):
    # [faults]'s jitter kind shapes the sensor channel's jitter_ms (it inherits the kind)
    sc = good(tmp_path, '[faults]\nchannels = ["sensor"]\njitter = "normal"\n'
                        "[faults.sensor]\njitter_ms = 10\n")  # fmt: skip
    assert sc.fault_config.channels["sensor"].jitter == "normal"
    # and a channel's reorder_ms acts through a link of it that reorders
    sc = good(tmp_path, "[faults.share]\nreorder_ms = 80\n[[faults.links]]\nsrc = 0\n"
                        "dst = 1\nreorder = 0.5\n")  # fmt: skip
    assert sc.fault_config.links[("0", "1")].reorder_delay_s == 0.08


def test_a_default_overridden_on_every_channel_it_acts_on_is_refused(tmp_path):
    text = '[faults]\nchannels = ["share", "sensor"]\nloss = 0.1\n'
    over = "[faults.share]\nloss = 0.2\n[faults.sensor]\nloss = 0.3\n"
    assert bad(tmp_path, text + over).startswith(
        "faults.loss: overridden on every channel it acts on (faults.share.loss, "
        "faults.sensor.loss)"
    )
    sc = good(tmp_path, text + "[faults.share]\nloss = 0.2\n")  # still the sensor's
    assert sc.fault_config.channels["sensor"].loss == 0.1


def test_an_empty_channel_table_is_refused(tmp_path):
    assert bad(tmp_path, "[faults.share]\n") == (
        "faults.share: an empty table sets nothing (the share channel keeps [faults]'s faults)"
    )


def test_a_link_entry_that_sets_no_fault_is_refused(tmp_path):
    msg = bad(tmp_path, "[[faults.links]]\nsrc = 0\ndst = 1\n")
    assert msg.startswith("faults.links[0]: link 0->1 sets no link key (loss, delay_ms")
    assert msg.endswith("it keeps the share channel's faults")


def test_a_partition_of_every_link_of_no_channel_is_refused(tmp_path):
    text = '[[faults.partitions]]\nlinks = "all"\nchannels = []\nstart_s = 0\nend_s = 1\n'
    assert bad(tmp_path, text).startswith(
        'faults.partitions[0].channels: empty, so links = "all" would cut no link'
    )


# -- 1b. a fault scheduled after the run's end ----------------------------------------------
@pytest.mark.parametrize(
    ("entry", "key", "what"),
    [
        ("[[faults.pauses]]\nagent = 1\nat_s = 3\npause_s = 1", "pauses[0].at_s", "pause"),
        ("[[faults.pauses]]\nagent = 1\nat_s = 1.999\npause_s = 1", "pauses[0].at_s", "pause"),
        ("[[faults.crashes]]\nagent = 1\nat_s = 2", "crashes[0].at_s", "crash"),
        (
            '[[faults.partitions]]\nlinks = "all"\nstart_s = 2\nend_s = 3',
            "partitions[0].start_s",
            "partition",
        ),
    ],
)
def test_a_process_fault_or_partition_that_starts_after_the_last_tick_is_refused(
    tmp_path, entry, key, what
):
    msg = bad(tmp_path, entry + "\n")
    assert msg.startswith(f"faults.{key}: ") and "after the run's last tick at 1.995 s" in msg
    assert msg.endswith(f"(scenario.duration_s = 2 s): the {what} would never happen")


def test_a_pause_that_starts_in_the_run_may_last_past_its_end(tmp_path):
    sc = good(tmp_path, "[[faults.pauses]]\nagent = 1\nat_s = 1\npause_s = 100\n")
    assert sc.fault_config.pauses[0].pause_s == 100.0  # frozen to the end, not resumed


def test_the_pause_flag_after_the_end_is_refused(tmp_path, capsys):
    from formation.cli import main

    p = tmp_path / "two.toml"
    p.write_text(BASE)
    assert main(["run", str(p), "--pause", "1@5+1", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "faults.pauses[0].at_s: 5 s is after the run's last tick at 1.995 s" in err


# -- 2. the duration -------------------------------------------------------------------------
def test_a_duration_shorter_than_a_control_period_names_the_duration(tmp_path):
    expected = (
        "scenario.duration_s: 0.004 s is shorter than one control period "
        "(timing.control_period_s = 0.005 s)"
    )
    assert bad(tmp_path, "", {"scenario.duration_s": 0.004}) == expected  # --duration 0.004
    text = BASE.replace("2.0", "0.004") + "[timing]\ncontrol_period_s = 0.005\n"
    p = tmp_path / "short.toml"
    p.write_text(text)
    with pytest.raises(ScenarioError, match=r"short.toml: scenario.duration_s: 0.004 s is short"):
        load(p)


def test_a_duration_that_is_not_a_whole_number_of_ticks_is_refused(tmp_path):
    assert bad(tmp_path, "", {"scenario.duration_s": 2.0012}) == (
        "scenario.duration_s: 2.0012 s is not a whole number of control periods "
        "(timing.control_period_s = 0.005 s): give 2 or 2.005"
    )
    sc = good(tmp_path, "", {"scenario.duration_s": 0.3})  # 0.3 / 0.005 = 59.99999999999999
    assert sc.ticks == 60


# -- 3. a misspelt key is unknown, not the key it meant, missing -----------------------------
@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[[obstacles]]\ncentre = [10.0, 0.0]\nradius_m = 1.0", "obstacles[0].centre"),
        ("[[walls]]\nbegin = [0.0, 5.0]\nend = [5.0, 5.0]", "walls[0].begin"),
        ("[[faults.crashes]]\nagent = 1\nat = 1.0", "faults.crashes[0].at"),
        ("[[faults.pauses]]\nagent = 1\nat_s = 1.0\npause = 1", "faults.pauses[0].pause"),
        (
            '[[faults.partitions]]\nlinks = "all"\nstart = 0\nend_s = 1',
            "faults.partitions[0].start",
        ),
        ("[[faults.links]]\nsource = 0\ndst = 1\nloss = 0.1", "faults.links[0].source"),
        ("[faults.burst]\np_good_bad = 0.1\np_bad_to_good = 0.5", "faults.burst.p_good_bad"),
        (
            "[[uncertainty.theta]]\nstate = 'p'\nchannel = 0\namp = 1\nomega_rad_s = 1",
            "uncertainty.theta[0].amp",
        ),
        ("[formations.f]\nshap = 'line'\nspacing_m = 2", "formations.f.shap"),
        ("[target]\nwaypoints = [[10.0, 0.0]]\nspeed_ms = 1", "target.speed_ms"),
    ],
)
def test_a_misspelt_key_is_reported_as_unknown_before_a_missing_one(tmp_path, text, key):
    msg = bad(tmp_path, text + "\n")
    assert msg.startswith(f"{key}: unknown key (known: "), msg


def test_misspelt_keys_of_robots_and_team_are_unknown(tmp_path):
    p = tmp_path / "robots.toml"
    p.write_text("[[robots]]\ninitial_states = [0, 0, 0, 0, 0, 0]\n")
    with pytest.raises(ScenarioError, match=r"robots\[0\].initial_states: unknown key \(known: "
                       r"detection_radius_m, initial_state, position, radius_m\)"):  # fmt: skip
        load(p)
    p.write_text("[team]\ncont = 3\n")
    with pytest.raises(ScenarioError, match=r"team.cont: unknown key \(known: center, count"):
        load(p)


def test_an_informed_robot_outside_the_team_names_target_informed(tmp_path):
    assert bad(tmp_path, "[target]\ninformed = [5]\n") == (
        "target.informed: robot 5 is not in a team of 3"
    )


# -- 4. keys that would do nothing -----------------------------------------------------------
@pytest.mark.parametrize("kind", ["complete", "ring", "line"])
def test_a_range_on_a_fixed_graph_is_refused(tmp_path, kind):
    assert bad(tmp_path, f'[graph]\nkind = "{kind}"\nradius_m = 3\n') == (
        f'graph.radius_m: the communication range of a "distance" graph, but kind = "{kind}": '
        "a fixed graph's links do not depend on range"
    )
    sc = good(tmp_path, '[graph]\nkind = "distance"\nradius_m = 3\n')
    assert sc.agents[0].protocol.graph_radius == 3.0


@pytest.mark.parametrize("shape", ["line", "abreast", "circle", "grid"])
def test_a_wedges_apex_angle_on_another_shape_is_refused(tmp_path, shape):
    text = f'[formations.f]\nshape = "{shape}"\nspacing_m = 2\napex_angle_deg = 90\n'
    assert bad(tmp_path, text) == (
        f'formations.f.apex_angle_deg: only for a "wedge"; this formation is a "{shape}"'
    )
    sc = good(tmp_path, text.replace(shape, "wedge"))
    assert sc.agents[0].formations[0].apex_angle_deg == 90.0


@pytest.mark.parametrize("key", ["route_hold_s = 9", "route_window_m = 8", "route_cell_m = 0.2"])
def test_the_grid_routes_parameters_without_a_route_are_refused(tmp_path, key):
    msg = bad(tmp_path, f'[protocol.gap]\nroute = "none"\n{key}\n')
    assert msg.startswith(f'protocol.gap.{key.split(" ")[0]}: a parameter of the grid route, '
                          'but route = "none"')  # fmt: skip
    assert good(tmp_path, f'[protocol.gap]\nroute = "stalled"\n{key}\n')


def test_a_wall_of_zero_length_is_refused(tmp_path):
    assert bad(tmp_path, "[[walls]]\nstart = [5.0, 5.0]\nend = [5.0, 5.0]\n").startswith(
        "walls[0].end: the same point as start (5, 5): a wall of zero length"
    )


# -- 5. the name is part of a folder's name --------------------------------------------------
@pytest.mark.parametrize(
    ("name", "problem"),
    [
        ("a/b", "'/' cannot be part of a run folder's name"),
        ("a\\b", "'\\\\' cannot be part of a run folder's name"),
        ("x:y?", "':', '?' cannot be part of a run folder's name"),
        ("two words", "' ' cannot be part of a run folder's name"),
        ("", "must not be empty"),
        ("n" * 101, "at most 100 characters"),
    ],
)
def test_a_name_that_cannot_be_a_folder_name_is_refused(tmp_path, name, problem):
    msg = bad(tmp_path, "", {"scenario.name": name})
    assert msg.startswith(f"scenario.name: {problem}"), msg


def test_safe_names_are_accepted_and_a_files_stem_is_made_safe(tmp_path):
    assert good(tmp_path, "", {"scenario.name": "loss-0.2_run+2"}).name == "loss-0.2_run+2"
    p = tmp_path / "my scenario: v2.toml"  # no [scenario] name: the stem, made safe
    p.write_text(BASE)
    assert load(p).name == "my_scenario__v2"


def test_a_lag_margin_without_auto_is_refused_naming_it(tmp_path):
    """l1.lag_margin_s is read by applied = "auto" only."""
    msg = bad(tmp_path, '[l1]\napplied = "filter"\nlag_margin_s = 0.02\n')
    assert msg.startswith("l1.lag_margin_s: ") and '"filter"' in msg
    assert good(tmp_path, "[l1]\nlag_margin_s = 0.02\n").agents[0].motion.l1.lag_margin_s == 0.02


# -- the brain's sensor timeout ([controller] blind_hold_s) ------------------------------------
@pytest.mark.parametrize(
    "text, problem",
    [
        ("[controller]\nblind_hold_s = 0.001\n", "below one control period (0.005 s)"),
        ("[controller]\nblind_hold_s = -1\n", "must be > 0"),
        ('[controller]\nblind_hold_s = "never"\n', 'a number of seconds or "none"'),
        ('[controller]\nblind_hold_s = 0.3\n[firmware]\nmode = "none"\n', 'mode = "none"'),
    ],
)
def test_a_blind_hold_that_cannot_act_is_refused_naming_controller_blind_hold_s(
    tmp_path, text, problem
):
    msg = bad(tmp_path, text)
    assert msg.startswith("controller.blind_hold_s: ") and problem in msg


def test_blind_hold_s_is_ticks_of_the_control_period_and_none_without_an_onboard_loop(tmp_path):
    assert good(tmp_path, "[controller]\nblind_hold_s = 0.3\n").agents[0].blind_hold == 60
    assert good(tmp_path, '[controller]\nblind_hold_s = "none"\n').agents[0].blind_hold is None
    # The default with a robot that has no onboard loop: never hold (it would fall).
    assert good(tmp_path, '[firmware]\nmode = "none"\n').agents[0].blind_hold is None
