"""formation/reports.py: the DONE reports of the plant and the agents, and what they refuse."""

from __future__ import annotations

import json

import pytest

from formation.loop import AgentLoop, Membership, PlantLoop, ProcessEvent
from formation.reports import AgentReport, PlantReport, ReportError, parse_report
from formation.scenario import load


@pytest.fixture(scope="module")
def texts() -> dict[str, str]:
    """A plant's and an agent's report after a few ticks of the paper's team."""
    sc = load("paper", {"scenario.duration_s": 0.2})
    plant = PlantLoop(sc.world, sc.fault_config, 0, 0, sc.formation_every)
    agent = AgentLoop(sc.agents[1], sc.fault_config, 0)
    roster = Membership(sc.n_agents).roster
    for _ in range(20):
        (reading,) = plant.readings(roster, [1])
        agent.offer_reading(reading)
        cmd, _ = agent.tick(reading)
        plant.offer_command(cmd)
        plant.step()
    membership = [ProcessEvent(3, "pause", 2), ProcessEvent(9, "resume", 2)]
    return {
        "plant": plant.report(membership, 0.1, {2: 1}).to_json(),
        "agent": agent.report(share_waits=0).to_json(),
    }


def test_reports_round_trip_through_json(texts) -> None:
    plant = parse_report(texts["plant"], 3)
    agent = parse_report(texts["agent"], 3)
    assert isinstance(plant, PlantReport) and isinstance(agent, AgentReport)
    assert plant.ticks == 20 and plant.deadline_misses == {2: 1}
    assert [e["kind"] for e in plant.membership] == ["pause", "resume"]
    assert agent.agent == 1 and agent.samples and agent.samples[0].tick == 0
    assert PlantReport.from_json(plant.to_json(), 3).to_json() == plant.to_json()
    assert AgentReport.from_json(agent.to_json(), 3).to_json() == agent.to_json()


def test_an_agent_sample_keeps_its_safety_filter_state_through_json(texts) -> None:
    d = json.loads(texts["agent"])
    d["samples"][0][6:8] = [2, True]  # obstacle barriers relaxed, boxed in
    sample = parse_report(json.dumps(d), 3).samples[0]
    assert (sample.relaxed, sample.boxed) == (2, True)


DEFECTS = [
    ("agent", {"switches": [["x", 1, 2]]}, "ValueError"),  # float("x") once escaped as a traceback
    ("agent", {"samples": [[0, 0.0, [0, 0], 0, 3, False, 7]]}, "bad sample row"),
    ("agent", {"samples": [[0, 0.0, [0, 0], 0, 3, False, 5, False]]}, "bad sample row"),
    # the schedule delay (agents/pace.py): negative, a string, an int no float holds
    ("agent", {"samples": [[0, 0.0, [0, 0], 0, 3, False, 0, False, False, -1.0]]}, "bad sample"),
    ("agent", {"samples": [[0, 0.0, [0, 0], 0, 3, False, 0, False, False, "2.5"]]}, "bad sample"),
    ("agent", {"samples": [[0, 0.0, [0, 0], 0, 3, False, 0, False, False, 10**400]]}, "Overflow"),
    ("agent", {"agent": 5}, "agent 5 outside 0..2"),
    ("agent", {"counters": {"ticks": "many"}}, "counters must be integers"),
    ("agent", {"telemetry_sent": "junk"}, "telemetry_sent must be"),
    ("agent", {"telemetry_sent": {"robot": {"batches": -1, "rows": 3}}}, "telemetry_sent must be"),
    ("agent", {"receive": {"key": 3}}, "receive must be a table of tables"),
    ("agent", {"links": {"0->1": {"sent": 1.5}}}, "counts must be integers"),
    ("plant", {"deadline_misses": {"two": 1}}, "ValueError"),
    (
        "plant",
        {"membership": [{"tick": 3, "t": 0.0, "kind": "pause", "agent": 9}]},
        "bad membership",
    ),
    ("plant", {"membership": ["pause"]}, "bad membership"),
    ("plant", {"samples": [[0, 0.0, [[0, 0]], [0], [0]]]}, "shape"),
    ("plant", {"final_states": "none"}, "final_states must be"),
    ("plant", {"telemetry_sent": {"plant": {"rows": 3}}}, "telemetry_sent must be"),
    ("plant", {"code": 1}, "code must be a string"),
    ("agent", {"code": ["compiled"]}, "code must be a string"),
]


@pytest.mark.parametrize(("role", "change", "message"), DEFECTS)
def test_a_malformed_report_is_refused_with_what_is_wrong(texts, role, change, message) -> None:
    d = {**json.loads(texts[role]), **change}
    with pytest.raises(ReportError, match=message):
        parse_report(json.dumps(d), 3)


@pytest.mark.parametrize("text", ["", "[1, 2]", '{"role": "router"}', "\x00"])
def test_what_is_no_report_at_all_is_refused(text) -> None:
    with pytest.raises(ReportError):
        parse_report(text, 3)


def test_an_agent_whose_tick_raised_is_named_with_the_exception_in_the_summary() -> None:
    from formation import summary as summary_mod
    from formation.launcher import tick_errors

    output = ["READY agent 1", "formation.agent_node: agent 1: tick 0 failed",
              "Traceback (most recent call last):", '  File "x.py", line 1, in tick',
              "    boom()", "AttributeError: 'AgentCounters' object has no attribute 'x'"]  # fmt: skip
    causes = tick_errors({"agent/1": output, "agent/0": ["READY agent 0"]})
    assert causes == {"agent/1": "AttributeError: 'AgentCounters' object has no attribute 'x'"}
    s = {"scenario": "paper", "agents": 2, "controller": "l1", "mode": "processes", "seed": 0,
         "sim_time_s": 1.0, "ticks": 200, "wall_time_s": 1.0, "real_time_factor": 1.0,
         "formation_error_m": {"final": 1.0, "rms": 1.0, "max": 1.0, "rms_steady": 1.0},
         "collisions": 0, "fallen": 0, "min_clearance_m": 1.0, "formation_switches": [],
         "final_state_digest": "0" * 64, "steady_window_s": 10.0,
         "processes": {"tick_errors": causes},
         "agent_lives": [{"agent": 0, "incarnation": 0, "errors": 0},
                         {"agent": 1, "incarnation": 0, "errors": 1}]}  # fmt: skip
    text = summary_mod.text(s)
    assert "ERROR agent 1 (life 0): a tick raised and the agent stopped: AttributeError" in text
    assert "ERROR agent 0" not in text


def test_the_summary_names_processes_that_ran_other_code_than_the_launcher(texts) -> None:
    """A run whose processes did not all run what the launcher runs (another venv, a
    container, a stale build) says so instead of claiming the launcher's code for all."""
    from formation import compiled
    from formation.summary import run_code

    here = compiled.status()
    plant = parse_report(texts["plant"], 3)
    assert plant.code == ""  # in process: no code of its own
    plant.code = "python (FORMATION_COMPILED=0)"
    assert PlantReport.from_json(plant.to_json(), 3).code == plant.code
    assert run_code({}) == here and run_code({"plant": here, "agent/0": here}) == here
    other = "python (x)" if here.startswith("compiled") else "compiled (x)"
    assert run_code({"plant": here, "agent/1": other}) == f"mixed: {here} here; agent/1: {other}"
    same_kind = here.split(" ")[0] + " (for another reason)"  # the sources both, say
    assert run_code({"plant": same_kind}) == here
    d = json.loads(texts["agent"])
    del d["code"]  # a report of a process from before the field: nothing claimed
    assert parse_report(json.dumps(d), 3).code == ""
