"""The paper's scenario end to end, in one process."""

import json
import subprocess
import sys

import numpy as np
import pytest

from formation import summary as summary_mod
from formation.inprocess import run_inprocess
from formation.scenario import load


@pytest.fixture(scope="module")
def paper():
    return load("paper")


@pytest.fixture(scope="module")
def l1_run(paper):
    result = run_inprocess(paper, 0)
    return summary_mod.build(paper, result, "inprocess", 0), result


def test_l1_forms_avoids_and_settles(l1_run):
    s, _ = l1_run
    assert s["collisions"] == 0
    assert s["fallen"] == 0
    assert s["min_clearance_m"] > 0
    assert s["formation_error_m"]["final"] < 0.05
    to = [sw["to"] for sw in s["formation_switches"]]
    assert "line" in to and "triangle" in to
    assert to.index("line") < len(to) - 1 - to[::-1].index("triangle")  # back after the line
    first_line = next(sw["t"] for sw in s["formation_switches"] if sw["to"] == "line")
    assert 20.0 < first_line < 45.0  # when the team reaches the obstacles


def test_summary_contract(l1_run, paper):
    s, result = l1_run
    for key in (
        "schema",
        "scenario",
        "controller",
        "mode",
        "seed",
        "agents",
        "sim_time_s",
        "ticks",
        "control_period_s",
        "wall_time_s",
        "code",
        "real_time_factor",
        "formation_error_m",
        "min_clearance_m",
        "collisions",
        "fallen",
        "formation_switches",
        "design",
        "final_states",
        "final_state_digest",
    ):
        assert key in s, key
    assert s["schema"] == "formation.summary/1"
    assert s["ticks"] == paper.ticks and s["sim_time_s"] == pytest.approx(paper.duration)
    assert set(s["formation_error_m"]) >= {"final", "rms", "max", "rms_steady"}
    assert np.array(s["final_states"]).shape == (3, 8)
    assert s["final_state_digest"] == summary_mod.state_digest(np.array(s["final_states"]))
    json.dumps(s)  # serialisable
    poles = s["design"]["closed_loop_poles"]
    assert min(abs(complex(*p) - complex(-101.5689, 0)) for p in poles) < 1e-3


def test_same_seed_same_digest(paper, l1_run):
    short = paper.with_overrides({"scenario.duration_s": 5.0})
    a = summary_mod.state_digest(run_inprocess(short, 7).final_states)
    b = summary_mod.state_digest(run_inprocess(short, 7).final_states)
    c = summary_mod.state_digest(run_inprocess(short, 8).final_states)
    assert a == b != c


def test_l1_beats_pid_in_steady_state(paper, l1_run):
    s_l1, _ = l1_run
    pid = paper.with_controller("pid")
    s_pid = summary_mod.build(pid, run_inprocess(pid, 0), "inprocess", 0)
    assert s_l1["formation_error_m"]["rms_steady"] < s_pid["formation_error_m"]["rms_steady"]
    # The baseline is a fair one: it touched robot 0 with robot 1 at 0.13 s (the paper's
    # starts are 30 mm apart) before its reference model (agents/motion.py, PIDController).
    assert s_pid["collisions"] == 0 and s_pid["fallen"] == 0


def test_cli_run_writes_summary_and_figures(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "formation.cli",
            "run",
            "paper",
            "--mode",
            "inprocess",
            "--controller",
            "lqr",
            "--seed",
            "1",
            "--duration",
            "5",  # what is checked is the command's outputs, not the run (the fixture's)
            "--summary",
            str(tmp_path / "s.json"),
            "--plots",
            str(tmp_path / "plots"),
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["controller"] == "lqr" and s["seed"] == 1 and s["mode"] == "inprocess"
    for name in ("trajectories.png", "formation_error.png"):
        data = (tmp_path / "plots" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10000
    assert "formation error" in proc.stdout


# Two obstacles the team meets at ~5 s (the paper's at ~35 s): it switches to the line and
# back by ~22 s and settles by 40 s, the same test of the protocol in less than half the run.
NEAR = [{"center": [7.0, 8.5], "radius_m": 1.0}, {"center": [9.5, 6.5], "radius_m": 1.0}]


@pytest.mark.parametrize("graph", ["line", "ring"])
def test_graphs_that_are_not_complete_still_settle(tmp_path, graph):
    """On a line graph robots 0 and 2 never hear each other: relays let them agree on the map."""
    text = (load.__globals__["SCENARIO_DIR"] / "paper.toml").read_text()
    text = text.replace('kind = "complete"', f'kind = "{graph}"')
    p = tmp_path / f"{graph}.toml"
    p.write_text(text)
    sc = load(p, {"scenario.duration_s": 40.0, "obstacles": NEAR})
    assert sum(sc.agents[0].adjacency_row) == (1 if graph == "line" else 2)
    s = summary_mod.build(sc, run_inprocess(sc, 0), "inprocess", 0)
    assert s["collisions"] == 0
    assert s["formation_error_m"]["final"] < 0.05


def test_shares_relay_what_the_sender_knows():
    import numpy as np

    from bus.messages import NeighbourShare, decode, encode

    known = np.array([[2.0, 0.95, 1.0, 2.0, 0.1, 0.2, 0.0]])
    share = NeighbourShare(20, 1.0, 1, (0.0, 0.0), (0.0, 0.0), False, 0, False, known=known)
    back = decode(encode(share))
    np.testing.assert_array_equal(back.known, known)
    sc = load("paper")
    from dataclasses import replace

    from agents.agent import RobotAgent

    cfg = replace(sc.agents[0], adjacency_row=(0.0, 1.0, 0.0), graph="line")
    a = RobotAgent(cfg)
    a.receive(back)  # from neighbour 1, relaying robot 2
    assert set(a.records()) == {1, 2}
    assert a.records()[2][0] == 0.95
