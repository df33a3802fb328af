"""Scenario files: the paper's loads; bad ones fail naming the file, the key and the problem."""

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
    np.testing.assert_allclose(sc.agents[0].target_velocity, [np.sqrt(0.5)] * 2)
    assert [f.name for f in sc.agents[0].formations] == ["triangle", "line"]
    assert sc.agents[0].avoid_formation == 1 and sc.agents[0].switch_hold == 3.0
    assert sc.agents[0].l1.gamma == 5000 and sc.agents[0].l1.k == (90.0, 100.0)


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
