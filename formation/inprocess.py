"""The in-process reference run: the world and every agent in one Python process.

Messages between agents take the same path as over the bus: a share sent at
protocol tick k reaches the neighbours before tick k + 1, and each agent only
ever sees its own sensor reading and its neighbours' shares. The distributed
runtime in lock-step reproduces this run bit for bit.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from agents.agent import RobotAgent, Switch
from bus.faults import FaultInjector, link_totals
from bus.messages import SensorReading
from formation import telemetry as tm
from formation.history import RunHistory
from formation.links import ShareInbox
from formation.scenario import Scenario
from formation.telemetry import Sink, Telemetrist
from plant.world import Observation, World, WorldStats


@dataclass
class RunResult:
    """What any runner hands to the summary."""

    history: RunHistory
    world_stats: WorldStats
    final_states: np.ndarray  # (n, 8)
    switches: list[list[Switch]]  # per agent
    ticks: int
    sim_time: float
    wall_time: float
    extra: dict = field(default_factory=dict)


def readings(obs: Observation) -> list[SensorReading]:
    """Per-robot sensor messages from a world observation."""
    return [
        SensorReading(
            obs.tick, obs.t, i, bool(obs.fallen[i]), obs.states[i].copy(), obs.detections[i]
        )
        for i in range(len(obs.states))
    ]


def record_sample(
    history: RunHistory,
    obs: Observation,
    agents_tel: list,
    formations: list[int],
    target: np.ndarray,
) -> None:
    """One history sample from the observation and each agent's protocol telemetry."""
    n = len(obs.states)
    slots = np.array([tel.slot for tel in agents_tel])
    errors = np.array(
        [np.nan if obs.fallen[i] else agents_tel[i].error for i in range(n)], dtype=float
    )
    history.add(
        obs.t,
        obs.states[:, :2],
        obs.states[:, 6],
        slots,
        errors,
        formations,
        target,
        obs.states[:, 3],
    )


class Detections:
    """Tracks which (robot, obstacle) pairs are in detection range, to report onsets."""

    def __init__(self, scan_every: int = 1) -> None:
        self.active: set[tuple[int, int]] = set()
        self.scan_every = scan_every

    def update(self, obs: Observation) -> tuple[set, list[dict]]:
        if obs.tick % self.scan_every:
            return set(), []  # no scan this tick: nothing new is known
        now, dist = set(), []
        for i, det in enumerate(obs.detections):
            d = {}
            for kind, k, x, y, _ in det:
                if kind == 0:
                    now.add((i, int(k)))
                    d[int(k)] = float(np.hypot(x - obs.states[i, 0], y - obs.states[i, 1]))
            dist.append(d)
        new = now - self.active
        self.active = now
        return new, dist


def run_inprocess(
    scenario: Scenario,
    seed: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    telemetry: Sink | None = None,
) -> RunResult:
    seed = scenario.seed if seed is None else seed
    world = World(scenario.world)
    obs = world.reset(seed)
    agents = [RobotAgent(cfg) for cfg in scenario.agents]
    history = RunHistory(scenario.n_agents)
    every = scenario.agents[0].formation_every
    target_start = scenario.agents[0].target_start
    target_velocity = scenario.agents[0].target_velocity
    injector = FaultInjector(scenario.fault_config)
    inboxes = [ShareInbox(a.id, injector, scenario.control_period) for a in agents]
    ticks = scenario.ticks
    start = time.perf_counter()
    torques = np.zeros((scenario.n_agents, 2))
    if telemetry is not None:
        plant_tel = Telemetrist("plant", telemetry)
        agent_tel = [Telemetrist(f"agent/{a.id}", telemetry) for a in agents]
        names = [f.name for f in scenario.agents[0].formations]
        switch_counts = [0] * len(agents)
        detections = Detections(scenario.world.detect_every)
        partitions = scenario.fault_config.partitions
        n_events = 0
    for tick in range(ticks):
        for agent, inbox in zip(agents, inboxes):
            for share in inbox.release(obs.t):
                agent.receive(share)
        for i, (agent, reading) in enumerate(zip(agents, readings(obs))):
            cmd, share = agent.step(reading)
            torques[i] = cmd.torques
            if share is not None:
                for j in agent.neighbours:
                    inboxes[j].offer(share)
        if telemetry is not None:
            plant_tel_tick(plant_tel, world, obs, torques, detections)
            ev = world.stats.events
            tm.plant_events(plant_tel, ev[n_events:])
            n_events = len(ev)
            tm.partition_events(plant_tel, partitions, obs.t - scenario.control_period, obs.t, tick)
            if tick % every == 0:
                for k, (a, at) in enumerate(zip(agents, agent_tel)):
                    tm.agent_protocol(at, a, tick, obs.t)
                    switch_counts[k] = tm.agent_switches(at, a, names, switch_counts[k])
                    tm.agent_bus(at, injector, a.id, a.neighbours, tick, obs.t)
                    tm.fault_events(at, tick, obs.t, inboxes[k].take_faults())
        if tick % every == 0:
            record_sample(
                history,
                obs,
                [a.telemetry for a in agents],
                [a.formation for a in agents],
                target_start + target_velocity * obs.t,
            )
        obs = world.step(torques)
        if progress is not None and tick % 200 == 0:
            progress(tick, ticks)
    wall = time.perf_counter() - start
    delays = [x for st in injector.all_stats().values() for x in st.delays]
    faults = injector.to_dict()
    extra = {"bus": bus_summary(faults["links"], faults["seed"], 0, 0, delays)}
    if telemetry is not None:
        tm.plant_events(plant_tel, world.stats.events[n_events:])
        plant_tel.flush()
        for at in agent_tel:
            at.flush()
        extra["telemetry_sent"] = {t.source: t.sent() for t in [plant_tel, *agent_tel]}
    return RunResult(
        history=history,
        world_stats=world.stats,
        final_states=obs.states.copy(),
        switches=[a.switches for a in agents],
        ticks=ticks,
        sim_time=obs.t,
        wall_time=wall,
        extra=extra,
    )


def bus_summary(
    links: dict, fault_seed: int, deadline_misses: int, malformed: int, delays=(), **more
) -> dict:
    """The summary's ``bus`` section: per link and in total, measured at the receivers.

    ``links`` maps link names to :meth:`LinkStats.to_dict`; ``delays`` are every observed
    delay (release time - send time) of every link.
    """
    totals = link_totals(links)
    d = np.sort(np.asarray(delays, dtype=float))
    totals.update(
        median_s=float(np.median(d)) if d.size else None,
        p99_s=float(np.quantile(d, 0.99)) if d.size else None,
        max_s=float(d[-1]) if d.size else None,
    )
    return {
        "links": links,
        "total": totals,
        "fault_seed": fault_seed,
        "deadline_misses": deadline_misses,
        "malformed": malformed,
        **more,
    }


def plant_tel_tick(tel: Telemetrist, world: World, obs: Observation, torques, detections) -> None:
    """The plant's telemetry for the observation it is about to hand out."""
    c_obs, c_rob = world.last_clearances()
    tm.plant_tick(tel, obs, torques, world.stats, c_obs, c_rob)
    new, dist = detections.update(obs)
    if new:
        tm.detection_events(tel, obs.tick, obs.t, new, dist)
