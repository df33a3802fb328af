"""The in-process run: the world and every agent in one Python process, through the one tick loop.

Every message takes the path it takes over the bus (the same inboxes, the same
faults, the same membership), only moved by a function call instead of
Zenoh, so a distributed run in lock-step reproduces this run bit for bit.
Process faults are modelled: a crashed agent is dropped and a fresh one (its
next incarnation) starts at the restart tick; a paused one does not tick but
its inboxes keep receiving, as a stopped process's sockets do.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from formation.loop import AgentLoop, Membership, PlantLoop, ProcessEvent, schedule, silent_windows
from formation.reports import AgentReport
from formation.result import RunResult, assemble, interrupted
from formation.scenario import Scenario
from formation.telemetry import Sink, Telemetrist


class Team:
    """The plant and every agent of a scenario, ticked together in one process."""

    def __init__(self, scenario: Scenario, seed: int, telemetry: Sink | None = None) -> None:
        sc = scenario
        self.scenario = sc
        self.fault_seed = sc.fault_config.resolved(seed)
        self.sink = telemetry
        plant_tel = Telemetrist("plant", telemetry) if telemetry is not None else None
        self.plant = PlantLoop(sc.world, sc.fault_config, seed, self.fault_seed,
                               sc.formation_every, plant_tel)  # fmt: skip
        self.events = schedule(sc.fault_config, sc.control_period, sc.ticks)
        self.membership = Membership(sc.n_agents, self.events)
        self.loops: dict[int, AgentLoop] = {i: self._new_agent(i, 0, 0) for i in range(sc.n_agents)}
        self.reports: list[AgentReport] = []

    def _new_agent(self, i: int, incarnation: int, joined: int) -> AgentLoop:
        tel = Telemetrist(f"agent/{i}", self.sink) if self.sink is not None else None
        sc = self.scenario
        return AgentLoop(sc.agents[i], sc.fault_config, self.fault_seed, incarnation, joined, tel,
                         silent_windows(self.events, sc.formation_every), local=True)  # fmt: skip

    def process_event(self, ev: ProcessEvent) -> None:
        """A scheduled crash, restart, pause or resume at the start of its tick (a paused
        agent is out of the roster: no reading, so no tick; its inboxes keep receiving)."""
        i = ev.agent
        self.membership.apply(ev)
        if ev.kind == "crash":
            self._close(self.loops.pop(i))
        elif ev.kind == "restart":
            self.loops[i] = self._new_agent(i, self.membership.incarnation[i], ev.tick)
        self.plant.membership_event(ev, ev.tick * self.scenario.control_period)

    def _close(self, loop: AgentLoop) -> None:
        if loop.tel is not None:
            loop.tel.flush()
        self.reports.append(loop.report())

    def tick(self, k: int) -> None:
        for ev in self.membership.due(k):
            self.process_event(ev)
        plant, loops = self.plant, self.loops
        for reading in plant.readings(self.membership.roster):
            i = reading.agent_id
            cmd, share = loops[i].offer_and_tick(reading)
            plant.take_command(cmd)
            if share is not None:
                for j, other in loops.items():
                    if j != i:
                        other.offer_share(share)
        plant.step()

    def finish(self) -> list[AgentReport]:
        for loop in self.loops.values():
            loop.close_telemetry()  # the end of the run (a crashed life is closed as it was)
            self._close(loop)
        self.loops = {}
        self.plant.close_telemetry()
        return self.reports


def run_inprocess(
    scenario: Scenario,
    seed: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    telemetry: Sink | None = None,
) -> RunResult:
    """Run ``scenario`` in this process; ``telemetry`` receives every telemetry batch.

    Ctrl-C raises a KeyboardInterrupt carrying the result of the ticks run so far
    (``formation.result.interruption_of(exc).partial``, with ``extra["complete"]`` False).
    """
    seed = scenario.seed if seed is None else seed
    team = Team(scenario, seed, telemetry)
    ticks = scenario.ticks
    start = time.perf_counter()
    k = 0
    try:
        for k in range(ticks):
            team.tick(k)
            if progress is not None and k % 200 == 0:
                progress(k, ticks)
    except KeyboardInterrupt as exc:
        result = _finish(scenario, team, time.perf_counter() - start)
        result.extra["complete"] = False
        account = f"interrupted at tick {k} (t = {k * scenario.control_period:.2f} s)"
        raise interrupted(exc, result, account) from None
    return _finish(scenario, team, time.perf_counter() - start)


def _finish(scenario: Scenario, team: Team, wall: float) -> RunResult:
    agents = team.finish()
    plant = team.plant.report(team.membership.log, wall)
    return assemble(scenario, plant, agents, wall)
