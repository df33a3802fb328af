"""Scenario files: the paper's loads; bad ones fail naming the file, the key and the problem."""

from pathlib import Path

import numpy as np
import pytest

from formation.scenario import ScenarioError, load

PAPER = (load.__globals__["SCENARIO_DIR"] / "paper.toml").read_text()


def bad(tmp_path, text):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ScenarioError) as exc:
        load(p)
    assert str(p) in str(exc.value)
    return str(exc.value)


def test_paper_scenario_is_the_papers_example():
    sc = load("paper")
    w = sc.world
    assert sc.n_agents == 3
    np.testing.assert_allclose(w.initial_states[:, 0], [2, 1, -3])
    np.testing.assert_allclose(np.degrees(w.initial_states[:, 4]), [20, 10, -20])
    np.testing.assert_allclose(
        w.obstacles[:, :2], [[24, 30], [30, 33], [34, 36], [33.5, 27], [36, 28], [31, 22.5]]
    )
    np.testing.assert_allclose(w.obstacles[:, 2], [1, 1.2, 1, 1, 1, 1.5])
    np.testing.assert_allclose(w.detection_radii, 3.5)
    np.testing.assert_allclose(sc.agents[0].target.velocity, [np.sqrt(0.5)] * 2)
    assert [f.name for f in sc.agents[0].formations] == ["triangle", "line"]
    assert sc.agents[0].avoid_formation == 1 and sc.agents[0].switch_hold == 3.0
    assert sc.agents[0].motion.l1.gamma == (3912.0, 1317.0)  # tuned for delay (paper.toml)
    assert sc.agents[0].motion.l1.k == (90.0, 100.0)
    assert sc.agents[0].motion.l1.applied == "auto"


def test_unknown_key(tmp_path):
    msg = bad(tmp_path, PAPER.replace("[timing]", "[timing]\ncontrol_period = 0.01"))
    assert "timing.control_period: unknown key" in msg


def test_wrong_type(tmp_path):
    msg = bad(tmp_path, PAPER.replace("duration_s = 90.0", 'duration_s = "long"'))
    assert "scenario.duration_s: expected a number" in msg


def test_impossible_values(tmp_path):
    assert "must be > 0" in bad(
        tmp_path, PAPER.replace("control_period_s = 0.005", "control_period_s = -1")
    )
    assert "physics_dt_s: must divide" in bad(
        tmp_path, PAPER.replace("physics_dt_s = 0.005", "physics_dt_s = 0.003")
    )
    assert "robots[1].initial_state: expected 6 numbers" in bad(
        tmp_path, PAPER.replace("initial_state = [1, 0, 0, 0, 10, 0]", "initial_state = [1, 0]")
    )
    assert "switching.reference: must be one of" in bad(
        tmp_path, PAPER.replace('reference = "triangle"', 'reference = "square"')
    )
    assert "controller.motion" in bad(tmp_path, PAPER.replace('motion = "l1"', 'motion = "mpc"'))


def test_not_toml_and_missing(tmp_path):
    assert "not valid TOML" in bad(tmp_path, "[scenario\n")
    with pytest.raises(ScenarioError, match="no such scenario"):
        load(tmp_path / "nope.toml")


def test_cli_reports_a_bad_file_in_one_line(tmp_path, capsys):
    from formation.cli import main

    p = tmp_path / "bad.toml"
    p.write_text(PAPER.replace("speed_m_s = 1.0", "speed_m_s = -1.0"))
    assert main(["run", str(p), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "target.speed_m_s: must be >= 0" in err[0]


FAULTS = """
[faults]
seed = 42
loss = 0.05
delay_ms = 20
jitter_ms = 5
jitter = "normal"
duplicate = 0.01
reorder = 0.02
reorder_ms = 40
channels = ["share", "sensor"]

[faults.burst]
p_good_to_bad = 0.01
p_bad_to_good = 0.3
loss_in_bad = 0.8

[faults.command]
delay_ms = 5

[[faults.links]]
src = 0
dst = 1
loss = 0.5

[[faults.links]]
src = "plant"
dst = 2
delay_ms = 100

[[faults.partitions]]
links = [[0, 1], [1, 0]]
start_s = 5.0
end_s = 8.0

[[faults.partitions]]
links = "all"
channels = ["share", "command"]
start_s = 10
end_s = 10.5

[[faults.crashes]]
agent = 1
at_s = 20
down_s = 5

[[faults.pauses]]
agent = 2
at_s = 30
pause_s = 3
"""


def test_the_faults_section_per_channel_per_link_and_processes(tmp_path):
    from bus.faults import Burst, Crash, Pause

    p = tmp_path / "f.toml"
    p.write_text(PAPER + FAULTS)
    fc = load(p).fault_config
    assert fc.seed == 42
    share, sensor, command = (fc.channels[c] for c in ("share", "sensor", "command"))
    assert share == sensor  # [faults] applies to the channels it lists
    assert (share.loss, share.delay_s, share.jitter_s, share.jitter) == (
        0.05,
        0.02,
        0.005,
        "normal",
    )
    assert (share.duplicate, share.reorder, share.reorder_delay_s) == (0.01, 0.02, 0.04)
    assert share.burst == Burst(0.01, 0.3, 0.0, 0.8)
    assert command.delay_s == 0.005 and command.loss == 0.0  # not listed: starts perfect
    over = fc.for_link(0, 1)
    assert over.loss == 0.5 and over.delay_s == 0.02 and over.burst == share.burst  # inherits
    assert fc.for_link("plant", 2).delay_s == pytest.approx(0.1)
    assert fc.for_link(1, 0) is share
    p0, p1 = fc.partitions
    assert p0.links == {("0", "1"), ("1", "0")} and (p0.start_s, p0.end_s) == (5.0, 8.0)
    assert p1.links is None and p1.channels == {"share", "command"}
    assert fc.crashes == (Crash(1, 20.0, 5.0),) and fc.pauses == (Pause(2, 30.0, 3.0),)
    assert load("paper").fault_config.is_noop()


@pytest.mark.parametrize(
    ("section", "message"),
    [
        ("loss = 1.5", "faults.loss: must be in [0, 1], got 1.5"),
        ('loss = "high"', "faults.loss: expected a number, got str 'high'"),
        ("duplicate = true", "faults.duplicate: expected a number, got a boolean"),
        ("delay_ms = -1", "faults.delay_ms: must be in [0, 60000], got -1.0"),
        ("jitter_ms = nan", "faults.jitter_ms: must be finite"),
        ("delay_ms = inf", "faults.delay_ms: must be finite"),
        ('jitter = "pareto"', "faults.jitter: must be one of"),
        ("seed = 1.5", "faults.seed: expected an integer"),
        ("lossy = 0.1", "faults.lossy: unknown key"),
        ('channels = ["share", "radio"]', "faults.channels: must be distinct names"),
        ("[faults.burst]\np_good_to_bad = 0.1", "faults.burst.p_bad_to_good: missing"),
        ("[faults.sensor]\nlosss = 0.1", "faults.sensor.losss: unknown key"),
        ("[[faults.links]]\nsrc = 0", "faults.links[0].dst: missing"),
        ("[[faults.links]]\nsrc = 0\ndst = 7", "faults.links[0].dst: agent id must be in 0..2"),
        ("[[faults.links]]\nsrc = 1\ndst = 1", "faults.links[0].dst: a link from 1 to itself"),
        (
            "[[faults.partitions]]\nlinks = [[0, 1], [0, 0]]\nstart_s = 1\nend_s = 2",
            "faults.partitions[0].links: a link from 0 to itself",
        ),
        (
            '[[faults.partitions]]\nlinks = [["plant", "plant"]]\nstart_s = 1\nend_s = 2',
            "faults.partitions[0].links: a link from plant to itself",
        ),
        (
            "[[faults.links]]\nsrc = 0\ndst = 1\nloss = 0.1\n[[faults.links]]\nsrc = 0\ndst = 1",
            "faults.links[1].src: link 0->1 given twice",
        ),
        (
            '[[faults.partitions]]\nlinks = "all"\nstart_s = 3\nend_s = 2',
            "faults.partitions[0].end_s: must be > start_s (3.0), got 2.0",
        ),
        (
            '[[faults.partitions]]\nlinks = "some"\nstart_s = 0\nend_s = 1',
            'faults.partitions[0].links: must be "all" or a list',
        ),
        (
            '[[faults.partitions]]\nlinks = [[0, 1]]\nchannels = ["sensor"]\nstart_s = 0\nend_s = 1',
            'faults.partitions[0].channels: only with links = "all"',
        ),
        (
            "[[faults.partitions]]\nlinks = [[0, 9]]\nstart_s = 0\nend_s = 1",
            'faults.partitions[0].links: 9 is not "plant" or an agent id in 0..2',
        ),
        ("[[faults.crashes]]\nagent = 5\nat_s = 1", "faults.crashes[0].agent: must be in [0, 2]"),
        (
            "[[faults.crashes]]\nagent = 1\nat_s = 200",
            "faults.crashes[0].at_s: 200 s is after the run's last tick at 89.995 s",
        ),
        ("[[faults.pauses]]\nagent = 1\nat_s = 2", "faults.pauses[0].pause_s: missing"),
        (
            "[[faults.crashes]]\nagent = 1\nat_s = 2\ndown_s = 5\n[[faults.pauses]]\nagent = 1\n"
            "at_s = 4\npause_s = 1",
            "agent 1: a pause at 4 s overlaps a crash from 2 s",
        ),
    ],
)
def test_fault_errors_name_the_key(tmp_path, section, message):
    head = "" if section.startswith("[") else "[faults]\n"
    assert message in bad(tmp_path, PAPER + "\n" + head + section + "\n")


def test_overrides_are_validated_like_the_file():
    sc = load("paper", {"faults.sensor.loss": 0.1, "controller.motion": "pid"})
    assert sc.fault_config.channels["sensor"].loss == 0.1 and sc.controller == "pid"
    assert sc.overrides == {"faults.sensor.loss": 0.1, "controller.motion": "pid"}
    with pytest.raises(ScenarioError, match="faults.sensor.loss: must be in"):
        load("paper", {"faults.sensor.loss": 3})
    with pytest.raises(ScenarioError, match="controller.motoin: unknown key"):
        load("paper", {"controller.motoin": "pid"})
    again = sc.with_overrides({"scenario.duration_s": 5.0})
    assert again.duration == 5.0 and again.controller == "pid"


def test_a_team_is_generated_from_a_count(tmp_path):
    text = PAPER.split("[[robots]]")[0] + '\n[team]\ncount = 7\nlayout = "grid"\nspacing_m = 3.0\n'
    p = tmp_path / "team.toml"
    p.write_text(text + PAPER.split("[target]", 1)[1].join(["[target]", ""]))
    sc = load(p)
    assert sc.n_agents == 7
    pos = sc.world.initial_positions
    gaps = [np.hypot(*(pos[i] - pos[j])) for i in range(7) for j in range(i)]
    assert min(gaps) == pytest.approx(3.0)
    assert np.allclose(sc.world.initial_states[:, 4], np.radians(45.0))  # facing the target
    assert "give either [team] or [[robots]]" in bad(tmp_path, PAPER + "\n[team]\ncount = 3\n")


def test_non_finite_and_absurd_numbers_are_refused(tmp_path):
    assert "scenario.duration_s: must be finite" in bad(
        tmp_path, PAPER.replace("duration_s = 90.0", "duration_s = inf")
    )
    assert "scenario.duration_s: must be <= 1e+06" in bad(
        tmp_path, PAPER.replace("duration_s = 90.0", "duration_s = 1e18")
    )
    assert "robots[0].initial_state: must be finite" in bad(
        tmp_path,
        PAPER.replace(
            "initial_state = [2, 0, 0, 0, 20, 0]", "initial_state = [nan, 0, 0, 0, 20, 0]"
        ),
    )


def test_the_bus_table_is_checked(tmp_path):
    assert "bus.mode: must be one of" in bad(tmp_path, PAPER + '\n[bus]\nmode = "hyper"\n')
    assert "bus.speed: unknown key" in bad(tmp_path, PAPER + "\n[bus]\nspeed = 3\n")
    sc_text = PAPER + '\n[bus]\nmode = "client"\nconnect = ["tcp/127.0.0.1:7447"]\n'
    p = tmp_path / "bus.toml"
    p.write_text(sc_text)
    assert load(p).bus.mode == "client"


def test_files_that_are_not_scenarios(tmp_path):
    with pytest.raises(ScenarioError, match="is a folder"):
        load(tmp_path)
    binary = tmp_path / "b.toml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ScenarioError, match="not a text file"):
        load(binary)
    with pytest.raises(ScenarioError, match=r"x\.toml: no such scenario file$"):
        load("x.toml")


# -- scenes and the safety layer (issue 9) -------------------------------------------------------
SCENE = """
[[walls]]
start = [10.0, -1.0]
end = [10.0, 1.0]
thickness_m = 0.4
[[obstacles]]
center = [0.0, 20.0]
radius_m = 1.0
velocity = [0.5, 0.0]
[[obstacles]]
center = [5.0, 20.0]
radius_m = 1.0
waypoints = [[5.0, 25.0], [0.0, 25.0]]
speeds_m_s = [0.5, 1.0]
then = "loop"
"""


def test_walls_moving_obstacles_and_a_waypoint_target_are_read(tmp_path):
    text = PAPER.replace("speed_m_s = 1.0\nheading = 45.0", "waypoints = [[20.0, 0.0], [20.0, 20.0]]\n"
                         "speeds_m_s = [1.0, 0.5]\ncorner_radius_m = 3.0\nthen = \"continue\"")  # fmt: skip
    p = tmp_path / "scene.toml"
    p.write_text(text + SCENE)
    sc = load(p)
    w = sc.world
    np.testing.assert_allclose(w.walls, [[10.0, -1.0, 10.0, 1.0]])
    np.testing.assert_allclose(w.wall_thickness, [0.4])
    m = w.obstacle_motions
    assert m[:6] == (None,) * 6  # the paper's six stand still
    assert m[6].at(2.0)[:2] == pytest.approx((1.0, 20.0))
    assert m[7].at(12.0)[:2] == pytest.approx((3.0, 25.0))  # 10 s up, 2 s along at 1 m/s
    path = sc.agents[0].target
    assert path.turns and path.at(5.0) == pytest.approx((5.0, 0.0, 1.0, 0.0))
    assert path.at(200.0)[3] == pytest.approx(0.5)  # then "continue": on up the last leg
    assert sc.target.heading_rad == 0.0  # the first leg's


def test_the_safety_layer_is_on_by_default_and_its_keys_are_read(tmp_path):
    p = sc_default = load("paper").agents[0].protocol
    assert (p.safety, p.navigation) == ("cbf", "gap")
    text = PAPER + (
        '\n[protocol]\nsafety = "cbf"\nnavigation = "gap"\nsafety_range_m = 8.0\n'
        "[protocol.cbf]\nmargin_m = 0.2\nlag_s = 0.7\n"
        '[protocol.gap]\nreach_m = 2.5\npass_side = "left"\nstall_window_s = 5.0\n'
        "flip_speed_m_s = 0.0\n"
    )
    f = tmp_path / "p.toml"
    f.write_text(text)
    p = load(f).agents[0].protocol
    assert p.safety_range == 8.0 and p.safety_params.margin == 0.2 and p.safety_params.lag == 0.7
    assert p.safety_params.period == pytest.approx(0.05)  # the protocol period, for dv/dt
    assert p.navigation_params.reach == 2.5 and p.navigation_params.pass_side == 1
    assert p.navigation_params.stall_window_s == 5.0
    # flip_speed 0 turns the short look off (tests/test_navigation.py shows what it changes)
    assert p.navigation_params.flip_speed == 0.0 and sc_default.navigation_params.flip_speed == 0.5
    assert sc_default.safety_params.margin == 0.1
    assert sc_default.standoff == "give_way" and sc_default.standoff_params.hold_s == 1.0
    given = load(
        "paper", {"protocol.give_way.hold_s": 2.5, "protocol.give_way.give_way_speed_m_s": 0.3}
    )
    sp = given.agents[0].protocol.standoff_params
    assert (sp.hold_s, sp.give_way_speed, sp.give_way_s) == (2.5, 0.3, 2.0)
    off = load("paper", {"protocol.safety": "none", "protocol.navigation": "none"})
    assert off.agents[0].protocol.safety == "none"


@pytest.mark.parametrize(
    "extra, message",
    [
        ("[[walls]]\nstart = [0, 0]\n", "walls[0].end: missing"),
        (
            "[[walls]]\nstart = [0, 0]\nend = [1, 0]\nthickness_m = -1\n",
            "walls[0].thickness_m: must be >= 0",
        ),
        (
            "[[obstacles]]\ncenter = [0, 0]\nradius_m = 1\nvelocity = [1, 0]\nwaypoints = [[1, 1]]\n"
            "speeds_m_s = 1\n",
            "obstacles[6].velocity: give either velocity or waypoints",
        ),
        (
            "[[obstacles]]\ncenter = [0, 0]\nradius_m = 1\nwaypoints = [[1, 1]]\n",
            "obstacles[6].speeds_m_s: missing",
        ),
        (
            "[[obstacles]]\ncenter = [0, 0]\nradius_m = 1\nspeeds_m_s = 1\n",
            "obstacles[6].speeds_m_s: only with waypoints",
        ),
        (
            "[[obstacles]]\ncenter = [0, 0]\nradius_m = 1\nwaypoints = [[1, 1], [2]]\nspeeds_m_s = 1\n",
            "obstacles[6].waypoints: must be a non-empty list of [x, y] points",
        ),
        (
            "[[obstacles]]\ncenter = [0, 0]\nradius_m = 1\nwaypoints = [[1, 1], [2, 2]]\n"
            "speeds_m_s = [1, 2, 3]\n",
            "obstacles[6].speeds_m_s: need one speed per leg (2)",
        ),
        ('[protocol]\nsafety = "qp"\n', "protocol.safety: must be one of cbf, none"),
        ('[protocol]\nnavigation = "astar"\n', "protocol.navigation: must be one of gap, none"),
        (
            '[protocol]\nsafety = "none"\n[protocol.cbf]\nmargin_m = 0.2\n',
            'protocol.cbf: the filter\'s parameters, but safety = "none"',
        ),
        ("[protocol.cbf]\nmargins = 0.2\n", "protocol.cbf.margins: unknown key"),
        ('[protocol]\nstandoff = "wait"\n', "protocol.standoff: must be one of give_way, none"),
        (
            '[protocol]\nstandoff = "none"\n[protocol.give_way]\nhold_s = 2.0\n',
            'protocol.give_way: the give-way rule\'s parameters, but standoff = "none"',
        ),
        ("[protocol.give_way]\nhold_s = 0\n", "protocol.give_way.hold_s: must be > 0"),
        ("[protocol.give_way]\nrange = 0.5\n", "protocol.give_way.range: unknown key"),
        (
            '[protocol.gap]\npass_side = "middle"\n',
            "protocol.gap.pass_side: must be one of right, left",
        ),
    ],
)
def test_scene_and_safety_errors_name_the_key(tmp_path, extra, message):
    assert message in bad(tmp_path, PAPER + "\n" + extra)


def test_an_informed_robot_listed_twice_is_refused_naming_it(tmp_path):
    text = PAPER.replace("heading = 45.0", "heading = 45.0\ninformed = [0, 2, 0]", 1)
    assert "target.informed: robot 0 is listed twice" in bad(tmp_path, text)
    assert load("paper", {"target.informed": [2, 0]}).agents[1].informed is False


def test_a_target_gain_is_refused_when_every_robot_is_informed():
    with pytest.raises(ScenarioError, match="protocol.target_gain: .* every robot is informed"):
        load("paper", {"protocol.target_gain": 0.3})
    with pytest.raises(ScenarioError, match="every robot is informed"):
        load("paper", {"protocol.target_gain": 0.3, "target.informed": [2, 0, 1]})
    sc = load("paper", {"protocol.target_gain": 0.3, "target.informed": [0]})
    assert sc.agents[1].protocol.target_gain == 0.3 and not sc.agents[1].informed


def test_target_waypoints_errors_name_the_key(tmp_path):
    both = PAPER.replace(
        "heading = 45.0", "heading = 45.0\nwaypoints = [[1.0, 1.0]]\nspeeds_m_s = 1"
    )
    assert "target.speed_m_s: give either speed_m_s and heading, or waypoints" in bad(
        tmp_path, both
    )
    tight = PAPER.replace("speed_m_s = 1.0\nheading = 45.0", "waypoints = [[4.0, 0.0], [4.0, 4.0]]\n"
                          "speeds_m_s = 1.0\ncorner_radius_m = 9.0")  # fmt: skip
    msg = bad(tmp_path, tight)
    assert "target.waypoints: corner radius 9 m does not fit leg 0" in msg and "\n" not in msg


def _team(tmp_path, count: int, switching: str = "") -> Path:
    """The paper's scenario with a generated team of ``count`` and ``switching`` lines."""
    text = PAPER.split("[[robots]]")[0] + f'\n[team]\ncount = {count}\nlayout = "grid"\n'
    rest = PAPER.split("[target]", 1)[1].join(["[target]", ""])
    if switching:
        rest = rest.replace('avoid = "smallest"', switching)
    else:
        rest = "\n".join(line for line in rest.splitlines() if not line.startswith("avoid ="))
    p = tmp_path / f"team{count}.toml"
    p.write_text(text + "spacing_m = 3.0\n" + rest)
    return p


def test_switching_avoid_defaults_to_auto_the_papers_line_for_three_robots_only(tmp_path, capsys):
    from formation.cli import main

    names = ["triangle", "line"]
    for count, want in ((3, "line"), (5, "triangle"), (8, "triangle")):
        cfg = load(_team(tmp_path, count)).agents[0]
        assert names[cfg.avoid_formation] == want, count
    assert load(_team(tmp_path, 8, 'avoid = "smallest"')).agents[0].avoid_formation == 1
    assert load(_team(tmp_path, 8, 'avoid = "line"')).agents[0].avoid_formation == 1
    assert load(_team(tmp_path, 3, 'avoid = "triangle"')).agents[0].avoid_formation == 0
    msg = bad(tmp_path, PAPER.replace('avoid = "smallest"', 'avoid = "never"'))
    assert "switching.avoid" in msg and "auto" in msg and "smallest" in msg
    reserved = PAPER.replace("[formations.line]", "[formations.auto]").replace(
        'avoid = "smallest"', 'avoid = "auto"'
    )
    assert "formations.auto: is a rule of [switching] avoid" in bad(tmp_path, reserved)
    assert main(["check", str(_team(tmp_path, 5))]) == 0
    assert "keeps its triangle near obstacles" in capsys.readouterr().out
    assert main(["check", "paper"]) == 0
    assert "switches from triangle to line near obstacles" in capsys.readouterr().out


def test_trail_passage_is_refused_for_a_team_that_does_not_switch_to_a_line(tmp_path):
    trail = '\n[protocol]\npassage = "trail"\n'
    assert load(_team(tmp_path, 3)).agents[0].protocol.passage == "none"
    p = _team(tmp_path, 3)
    p.write_text(p.read_text() + trail)
    assert load(p).agents[0].protocol.passage == "trail"  # the paper's team files into a line
    p = _team(tmp_path, 5)
    p.write_text(p.read_text() + trail)
    with pytest.raises(ScenarioError) as exc:
        load(p)
    msg = str(exc.value)
    assert "protocol.passage" in msg and "team of 5 keeps its triangle" in msg and str(p) in msg
    p = _team(tmp_path, 5, 'avoid = "smallest"')
    p.write_text(p.read_text() + trail)
    assert load(p).agents[0].protocol.passage == "trail"


def test_check_warns_about_starts_inside_walls_and_obstacles(tmp_path):
    from formation.cli import check_warnings

    text = PAPER + "\n[[walls]]\nstart = [-5.0, 0.6]\nend = [5.0, 0.6]\nthickness_m = 0.2\n"
    p = tmp_path / "w.toml"
    p.write_text(text)
    warnings = check_warnings(load(p))
    assert any("starts inside wall 0" in w for w in warnings)
    assert check_warnings(load("paper")) == []


SHIPPED = sorted(
    p.stem for p in (Path(__file__).resolve().parent.parent / "scenarios").glob("*.toml")
)


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_scenario_loads_and_checks_without_warnings(name):
    from formation.cli import check_warnings

    sc = load(name)
    assert sc.n_agents >= 3 and sc.ticks > 0
    assert check_warnings(sc) == []


def test_the_five_robot_scenario_runs_as_five_robots_and_forms():
    from formation import summary as summary_mod
    from formation.inprocess import run_inprocess

    sc = load("five", {"scenario.duration_s": 8.0})
    s = summary_mod.build(sc, run_inprocess(sc, 0), "inprocess", 0)
    assert sc.n_agents == 5 and s["agents"] == 5
    assert s["fallen"] == 0 and s["collisions"] == 0
    assert s["formation_error_m"]["final"] < s["formation_error_m"]["max"] / 2


def test_a_scenario_name_that_is_also_a_folder_here_is_the_scenario(tmp_path, monkeypatch):
    """`formation run paper --out paper` twice: the second run's "paper" is the scenario, not
    the first run's folder; a folder given as a path is still refused."""
    from formation.scenario import resolve

    monkeypatch.chdir(tmp_path)
    (tmp_path / "paper").mkdir()
    (tmp_path / "mine").mkdir()
    assert resolve("paper") == load.__globals__["SCENARIO_DIR"] / "paper.toml"
    for folder in ("mine", str(tmp_path / "paper")):
        with pytest.raises(ScenarioError, match="is a folder, not a scenario file"):
            resolve(folder)
