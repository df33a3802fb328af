"""One call to run a scenario and get its summary: what scripts, sweeps and notebooks use.

    from formation.api import run
    from formation.scenario import load
    summary = run(load("paper", {"faults.loss": 0.2}), seed=3)

The summary is the ``formation.summary/1`` dict that ``formation run`` writes. As processes,
the run reads the ``FORMATION_ZENOH_*`` environment as ``formation run`` does
(:mod:`formation.placement`); a sweep, which makes several such runs at once, refuses what they
cannot share (:func:`formation.placement.refuse_for_sweeps`).
"""

from __future__ import annotations

from typing import Any

from formation.scenario import Scenario


def run(scenario: Scenario, seed: int | None = None, mode: str = "inprocess") -> dict[str, Any]:
    """Run ``scenario`` once (``mode``: "inprocess" or "processes") and summarise it."""
    from formation import summary

    seed = scenario.seed if seed is None else seed
    if mode == "inprocess":
        from formation.inprocess import run_inprocess

        result = run_inprocess(scenario, seed)
        return summary.build(scenario, result, mode, seed)
    if mode == "processes":
        from formation.launcher import LaunchOptions, run_processes, scenario_args

        result = run_processes(scenario, LaunchOptions(scenario_args(scenario), seed))
        return summary.build(scenario, result, mode, seed, clock=scenario.runtime.clock)
    raise ValueError(f"mode {mode!r}: expected 'inprocess' or 'processes'")
