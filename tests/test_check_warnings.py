"""`formation check`'s warnings (formation/scenario/warnings.py): formations too tight to hold,
starts past the fall angle, share delays below one formation period; and the circle layout's
overlap rule, on the real distance between starts."""

import pytest

from formation.cli import check_warnings, main
from formation.scenario import ScenarioError, load

PAPER = (load.__globals__["SCENARIO_DIR"] / "paper.toml").read_text()


def _with_team(tmp_path, count: int, spacing: float):
    """The paper's scenario with a circle ``[team]`` of ``count`` robots ``spacing`` apart."""
    head, rest = PAPER.split("[[robots]]", 1)
    team = f'[team]\ncount = {count}\nlayout = "circle"\nspacing_m = {spacing}\n\n'
    p = tmp_path / "circle.toml"
    p.write_text(head + team + "[target]" + rest.split("[target]", 1)[1])
    return p


def test_a_circle_team_is_refused_when_neighbours_overlap_in_a_straight_line(tmp_path):
    with pytest.raises(ScenarioError) as exc:
        load(_with_team(tmp_path, 2, 1.2))  # 1.2 m along the circle, 0.76 m straight
    msg = str(exc.value)
    assert "team.spacing_m: robots of radius 0.5 m would overlap" in msg and "0.76 m" in msg
    assert str(tmp_path) in msg and "\n" not in msg
    sc = load(_with_team(tmp_path, 12, 1.2))  # spacing along the circle: circumference 14.4 m
    pos = sc.world.initial_positions
    assert sum((pos[0] - pos[1]) ** 2) ** 0.5 == pytest.approx(1.186, abs=1e-3)
    assert check_warnings(sc) == []


def test_check_warns_about_a_formation_whose_slots_are_closer_than_robots_can_hold():
    grid = {"formations": {"g": {"shape": "grid", "spacing_m": 0.5}}}
    (w,) = check_warnings(load("paper", grid))
    assert w.startswith("formations.g (grid, spacing_m = 0.5): slots 0 and 1 are 0.50 m apart")
    # u3 between robots (eq. 7-8) reaches R + r = 2 m: closer slots are pushed apart
    assert "protocol.agent_avoid_radius_m 1.5 m plus a robot's radius 0.5 m): 2.00 m" in w
    assert check_warnings(load("paper", {"formations.line.spacing_m": 2.0})) == []
    (w,) = check_warnings(load("paper", {"formations.line.spacing_m": 1.9}))
    assert w.startswith("formations.line (line, spacing_m = 1.9)")
    # with a shorter u3 the filter's margin decides: two radii plus 0.2 m
    short = {"protocol.agent_avoid_radius_m": 0.6}
    assert check_warnings(load("paper", {**short, "formations.line.spacing_m": 1.2})) == []
    (w,) = check_warnings(load("paper", {**short, "formations.line.spacing_m": 1.15}))
    assert "protocol.cbf.robot_margin_m = 0.2 m): 1.20 m" in w
    # without the filter only the robots' width and u3's reach (1.1 m) count
    off = {**short, "formations.line.spacing_m": 1.15, "protocol.safety": "none",
           "protocol.navigation": "none"}  # fmt: skip
    assert not any("formations." in w for w in check_warnings(load("paper", off)))
    # a wedge's two legs close in for a narrow apex: robots 1 and 2, not neighbours on a leg
    (w,) = check_warnings(load("paper", {"formations.triangle.apex_angle_deg": 15.0}))
    assert "formations.triangle (wedge" in w and "slots 1 and 2 are 1.04 m apart" in w


def test_check_warns_about_a_robot_that_starts_past_the_fall_angle(capsys):
    tilted = {"robots": [{"initial_state": [0, 50, 0, 0, 0, 0]},
                         {"initial_state": [0, -35, 0, 0, 0, 0], "position": [3, 3]},
                         {"initial_state": [0, 34, 0, 0, 0, 0], "position": [-3, 3]}]}  # fmt: skip
    warnings = check_warnings(load("paper", tilted))
    assert [w.split(" starts")[0] for w in warnings] == ["robot 0", "robot 1"]
    assert (
        "starts tilted 50 deg (initial_state theta), at or past the fall angle 35 deg"
        in (warnings[0])
    )
    assert main(["check", "paper", "--set", "robot.fall_angle_deg=60", "--set",
                 "robots=[{initial_state=[0, 50, 0, 0, 0, 0]}]"]) == 0  # fmt: skip
    assert "warning" not in capsys.readouterr().out


@pytest.mark.parametrize("delay", [5.0, 20.0, 45.0])
def test_check_warns_that_a_share_delay_below_one_formation_period_changes_nothing(delay, capsys):
    assert main(["check", "paper", "--share-delay-ms", str(delay)]) == 0
    out = capsys.readouterr().out
    assert f"warning: share delay {delay:g} ms" in out
    assert "below one formation period (timing.formation_period_s = 50 ms)" in out


@pytest.mark.parametrize(
    "overrides",
    [
        {"faults.share.delay_ms": 60.0},  # longer than a period: it acts
        {"faults.share.delay_ms": 20.0, "faults.share.jitter_ms": 40.0},  # up to 60 ms
        {"faults.share.delay_ms": 20.0, "faults.share.loss": 0.1},  # another fault acts
        {
            "faults.share.delay_ms": 20.0,
            "faults.share.jitter_ms": 5.0,
            "faults.share.jitter": "normal",
        },  # unbounded  # fmt: skip
        {"faults.share.delay_ms": 20.0, "timing.formation_period_s": 0.01},
        {"faults.share.delay_ms": 0.0, "faults.sensor.delay_ms": 20.0},  # not a share
    ],
)
def test_no_share_delay_warning_where_the_delay_can_act(overrides):
    assert len(check_warnings(load("paper", {"faults.share.delay_ms": 20.0}))) == 1
    assert check_warnings(load("paper", {"faults.share.delay_ms": 20.0, **overrides})) == []


def test_a_share_delay_and_jitter_below_a_period_on_a_link_or_the_defaults_is_warned_about():
    (w,) = check_warnings(load("paper", {"faults.delay_ms": 20.0, "faults.jitter_ms": 10.0}))
    assert w.startswith("share delay 30 ms (delay_ms + jitter_ms, at most)")
    link = {"faults.links": [{"src": 0, "dst": 1, "delay_ms": 10.0}]}
    assert len(check_warnings(load("paper", link))) == 1
    cut = {**link, "faults.partitions": [{"links": "all", "start_s": 1.0, "end_s": 2.0}]}
    assert check_warnings(load("paper", cut)) == []


def test_a_sensor_or_command_delay_between_two_control_ticks_is_said_to_act_as_the_next():
    """A 1-5 ms command delay gave five copies of one run (delivered at the first control
    tick at or after the delay) with the requested value in the summary and no word."""
    (w,) = check_warnings(load("paper", {"faults.command.delay_ms": 1.0}))
    assert w.startswith("command delay 1 ms is delivered at the first control tick at or after")
    assert "acts as 5 ms" in w and "every delay in (0, 5] ms gives the same run" in w
    (w,) = check_warnings(load("paper", {"faults.sensor.delay_ms": 7.5}))
    assert w.startswith("sensor delay 7.5 ms") and "acts as 10 ms" in w and "(5, 10]" in w
    link = {"faults.links": [{"src": "plant", "dst": 1, "delay_ms": 2.0}]}
    assert [w.split(" delay")[0] for w in check_warnings(load("paper", link))] == ["plant->1"]
    for whole in ({"faults.command.delay_ms": 10.0},  # whole periods: as asked
                  {"faults.sensor.delay_ms": 2.0, "faults.sensor.jitter_ms": 4.0}):  # fmt: skip
        assert check_warnings(load("paper", whole)) == []


def test_a_sensor_delay_beyond_the_brains_sensor_timeout_is_said_to_hold_the_robots():
    (w,) = check_warnings(load("paper", {"faults.sensor.delay_ms": 250.0}))
    assert w.startswith("sensor delay 250 ms: every reading arrives older than "
                        "controller.blind_hold_s = 200 ms") and "for the whole run" in w  # fmt: skip
    (w,) = check_warnings(load("paper", {"faults.sensor.delay_ms": 150.0,
                                         "faults.sensor.jitter_ms": 100.0}))  # fmt: skip
    assert w.startswith("sensor delay 150 ms with jitter 100 ms (uniform): a reading older")
    link = {"faults.links": [{"src": "plant", "dst": 2, "delay_ms": 300.0}]}
    assert [w.split(" delay")[0] for w in check_warnings(load("paper", link))] == ["plant->2"]
    for fine in ({"faults.sensor.delay_ms": 200.0},  # as old as allowed: run on
                 {"faults.sensor.delay_ms": 250.0, "controller.blind_hold_s": "none"},
                 {"faults.sensor.delay_ms": 250.0, "controller.blind_hold_s": 0.3}):  # fmt: skip
        assert check_warnings(load("paper", fine)) == []


def test_a_key_the_set_up_does_not_read_is_said_not_to_be_used():
    """Not refused: the same file is right under the other clock (--clock), or in a sweep
    over l1.adapt_w; said, so that nobody reads a run as paced or bounded that was not."""
    said = check_warnings(load("paper", {"runtime.realtime_speed": 2.0}))
    assert said == ['runtime.realtime_speed: not used, only clock = "realtime" is paced '
                    '(the clock is "lockstep")']  # fmt: skip
    said = check_warnings(load("paper", {"runtime.clock": "realtime", "runtime.deadline_s": 0.5}))
    assert said[0].startswith('runtime.deadline_s: not used, only clock = "lockstep" waits')
    assert check_warnings(load("paper", {"runtime.clock": "realtime",
                                         "runtime.realtime_speed": 2.0})) == []  # fmt: skip
    said = check_warnings(load("paper", {"l1.w_bounds": [0.3, 2.0]}))
    assert said == ["l1.w_bounds: not used, w is adapted only with l1.adapt_w = true "
                    "(w_hat stays 1)"]  # fmt: skip
    assert check_warnings(load("paper", {"l1.w_bounds": [0.3, 2.0], "l1.adapt_w": True})) == []


def test_a_pid_whose_reference_model_cannot_run_is_said_to_run_one_degree_of_freedom():
    """The sampled LQR loop is unstable from about 19 ms with the paper's K: the PID's
    reference model would diverge (3 robots fell in 5 s at 20 ms)."""
    slow = {"controller.motion": "pid", "timing.control_period_s": 0.02,
            "timing.formation_period_s": 0.1}  # fmt: skip
    (w,) = check_warnings(load("paper", slow))
    assert w.startswith("the PID's reference model (the LQR loop sampled at "
                        "timing.control_period_s = 20 ms) is unstable")  # fmt: skip
    assert check_warnings(load("paper", {"controller.motion": "pid"})) == []


def test_check_warns_about_a_run_that_ends_before_the_team_can_re_form_after_the_obstacles():
    from formation.scenario.warnings import last_in_reach

    sc = load("head_on")  # a disc of 2.5 m at x = 25 on the path, the target at 1 m/s along x
    last = last_in_reach(sc)
    # past the disc by its radius, the detection radius 3.5 m and the formations' spread:
    # the paper's triangle (1.33, 0), (-0.67, +-3.46) has a slot 3.53 m from its centre
    assert last == pytest.approx(25.0 + 2.5 + 3.5 + 3.53, abs=0.1)
    assert check_warnings(sc) == []  # 70 s
    (w,) = check_warnings(load("head_on", {"scenario.duration_s": 40.0}))
    assert w.startswith("scenario.duration_s = 40: the target's path has obstacles")
    assert f"until t = {last:.1f} s" in w and "ends 5.5 s after it" in w
    assert last_in_reach(load("swarm50")) is None  # open ground
