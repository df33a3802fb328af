"""What a run leaves behind, whichever runner ran it: :class:`RunResult`, from the typed reports.

Both runners end with one :class:`~formation.reports.PlantReport` and one
:class:`~formation.reports.AgentReport` per agent incarnation (sent over the
bus as JSON in a distributed run, handed over directly in process);
:func:`assemble` joins them the same way for both.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from agents.agent import Switch
from bus.faults import CHANNELS, channel_of, delay_summary, describe, link_totals
from formation import history
from formation.history import AgentSample, RunHistory
from formation.reports import AgentReport, PlantReport
from formation.scenario import Scenario
from plant.interface import WorldStats


@dataclass
class RunResult:
    """What any runner hands to the summary."""

    history: RunHistory
    world_stats: WorldStats
    final_states: np.ndarray  # (n, 8)
    switches: list[list[Switch]]  # per agent (all its lives)
    ticks: int
    sim_time: float
    wall_time: float
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Interruption:
    """What a run interrupted by Ctrl-C knew: ``partial`` (the result of the ticks run, with
    ``extra["complete"]`` False, or None) and a one-line ``account``."""

    partial: RunResult | None
    account: str


def interrupted(
    exc: KeyboardInterrupt, result: RunResult | None, account: str
) -> KeyboardInterrupt:
    """The KeyboardInterrupt to raise for ``exc``, carrying the run's :class:`Interruption`
    (read it with :func:`interruption_of`). Exactly a KeyboardInterrupt, not a subclass:
    uncaught, only that type ends a Python program as Ctrl-C does (by SIGINT, status 130)."""
    out = KeyboardInterrupt(account).with_traceback(exc.__traceback__)
    out.interruption = Interruption(result, account)  # type: ignore[attr-defined]
    return out


def interruption_of(exc: BaseException) -> Interruption | None:
    """The :class:`Interruption` a run's KeyboardInterrupt carries, or None."""
    found = getattr(exc, "interruption", None)
    return found if isinstance(found, Interruption) else None


def _codes(plant: PlantReport, agents: list[AgentReport]) -> dict[str, str]:
    """What each process ran, by role, where its report said (not in process)."""
    codes = {"plant": plant.code} if plant.code else {}
    # a restarted agent's lives each (a new process each: it may run other code)
    codes.update({r.role if r.incarnation == 0 else f"{r.role}#{r.incarnation}": r.code
                  for r in agents if r.code})  # fmt: skip
    return codes


def assemble(scenario: Scenario, plant: PlantReport, agents: list[AgentReport],
             wall: float) -> RunResult:  # fmt: skip
    """The run's result from the plant's report and every agent incarnation's."""
    n = scenario.n_agents
    agents = sorted(agents, key=lambda r: (r.agent, r.incarnation))
    per_agent: list[list[AgentSample]] = [[] for _ in range(n)]
    switches: list[list[Switch]] = [[] for _ in range(n)]
    for rep in agents:
        per_agent[rep.agent].extend(rep.samples)
        switches[rep.agent].extend(Switch(*s) for s in rep.switches)
    hist = history.build(plant.samples, per_agent, scenario.agents[0].target.at)
    links = dict(plant.links)
    delays = {k: list(v) for k, v in plant.delays.items()}
    for rep in agents:
        for name, st in rep.links.items():
            # A restarted agent's links: its lives' counts add up.
            links[name] = _add_link(links[name], st) if name in links else st
            delays.setdefault(name, []).extend(rep.delays.get(name, []))
    extra = {
        "bus": bus_summary(links, plant.fault_seed, delays),
        "faults": describe(scenario.fault_config, plant.fault_seed),
        "agent_lives": [{"agent": r.agent, "incarnation": r.incarnation, "joined_tick": r.joined_tick,
                    **r.counters} for r in agents],  # fmt: skip
        "membership": plant.membership,
        "firmware_takeovers": plant.firmware_takeovers,
        "motion": {**plant.motion,
                   "tilt_max_rad_all": max(plant.motion.get("tilt_max_rad", [0.0])),
                   "torque_rms_nm_mean": float(np.mean(plant.motion.get("torque_rms_nm", [0.0])))},
        "telemetry_sent": {"plant": plant.telemetry_sent, **_sent_by_role(agents)},
        # what each process ran, where it said (a report of another process than this one)
        "codes": _codes(plant, agents),
    }  # fmt: skip
    return RunResult(
        history=hist,
        world_stats=plant.stats,
        final_states=plant.final_states.copy(),
        switches=switches,
        ticks=plant.ticks,
        sim_time=plant.sim_time,
        wall_time=wall,
        extra=extra,
    )


def _add_link(a: dict, b: dict) -> dict:
    out = dict(a)
    for k in ("sent", "delivered", "dropped", "partitioned", "duplicated", "out_of_range"):
        out[k] = a.get(k, 0) + b.get(k, 0)
    return out


def bus_summary(links: dict, fault_seed: int, delays: dict[str, list[float]], **more) -> dict:
    """The summary's ``bus`` section: per link, per channel and in total, measured at the
    receivers. ``links`` maps ``"src->dst"`` to :meth:`LinkStats.to_dict`, ``delays`` to
    every delivery's simulated delay on that link."""
    by_channel: dict[str, list[str]] = {c: [] for c in CHANNELS}
    for name in links:
        src, dst = name.split("->")
        by_channel[channel_of((src, dst))].append(name)
    channels: dict[str, dict[str, float | None]] = {}  # counts, delay statistics, links
    for c, names in by_channel.items():
        channels[c] = {
            **link_totals({k: links[k] for k in names}),
            **delay_summary([d for k in names for d in delays.get(k, ())]),
            "links": len(names),
        }
    total = {**link_totals(links), **delay_summary([d for per in delays.values() for d in per])}
    return {"links": links, "channels": channels, "total": total, "fault_seed": fault_seed, **more}


def _sent_by_role(agents: list[AgentReport]) -> dict[str, dict[str, dict[str, int]]]:
    """What each agent sent the recorder, its lives (a crashed agent's restarts) added up."""
    out: dict[str, dict[str, dict[str, int]]] = {}
    for r in agents:
        per = out.setdefault(r.role, {})
        for stream, c in r.telemetry_sent.items():
            have = per.setdefault(stream, {"batches": 0, "rows": 0})
            have["batches"] += c["batches"]
            have["rows"] += c["rows"]
    return {role: per for role, per in out.items() if per}
