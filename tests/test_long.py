"""The checks of the issues on the full paper scenario (90 s) as processes. Long: run with
``python -m pytest -m long`` (about a minute each on 2 cores)."""

import dataclasses

import pytest

from formation import summary as summary_mod
from formation.inprocess import run_inprocess
from formation.launcher import LaunchOptions, run_processes
from formation.scenario import SCENARIO_DIR, load

PAPER = str(SCENARIO_DIR / "paper.toml")
pytestmark = pytest.mark.long


def test_full_paper_lockstep_equals_inprocess():
    sc = load(PAPER)
    result = run_processes(sc, LaunchOptions([PAPER], 0))
    ref = run_inprocess(sc, 0)
    assert summary_mod.state_digest(result.final_states) == summary_mod.state_digest(
        ref.final_states
    )
    s = summary_mod.build(sc, result, "processes", 0)
    assert s["collisions"] == 0 and s["fallen"] == 0
    assert s["formation_error_m"]["final"] < 0.05


def test_full_paper_with_30_percent_loss_and_100_ms_delay():
    sc = load(PAPER)
    fc = sc.fault_config
    sc = dataclasses.replace(
        sc, fault_config=dataclasses.replace(
            fc, default=dataclasses.replace(fc.default, loss=0.3, delay_s=0.1)
        ),
    )  # fmt: skip
    result = run_processes(sc, LaunchOptions([PAPER, "--loss", "0.3", "--delay-ms", "100"], 0))
    s = summary_mod.build(sc, result, "processes", 0)
    assert s["collisions"] == 0
    for name, link in s["bus"]["links"].items():
        assert link["dropped"] / link["sent"] == pytest.approx(0.3, abs=0.05), name
        assert link["median_s"] == pytest.approx(0.1, abs=1e-6)
