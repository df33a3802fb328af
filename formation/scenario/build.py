"""From a scenario file's tables to the system a run needs, in two steps.

:func:`read_sections` reads and checks every table (one reader per table in
:mod:`formation.scenario.sections`) into a frozen :class:`Sections`;
:func:`build_system` builds from it: the linear model and gain, the graph, the
per-robot configurations, the world. :func:`build` is both.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import formation.scenario.sections as sec
from agents.config import AgentConfig, ProtocolParams
from agents.design import gain
from agents.formations import avoid_formation
from agents.graph import adjacency
from agents.motion import MotionSpec
from agents.target import TargetPath
from bus.faults import FaultConfig
from bus.session import BusConfig
from formation.config import ConfigError, Table
from formation.scenario.overrides import set_dotted
from model.robot import linear_model
from plant.firmware import FirmwareConfig
from plant.interface import WorldConfig
from plant.uncertainty import Uncertainty


@dataclass
class Scenario:
    """Everything a run needs, validated and built."""

    name: str
    source: str
    duration: float
    seed: int
    world: WorldConfig
    agents: list[AgentConfig]
    controller: str
    gains: str
    formation_period: float
    fault_config: FaultConfig = field(default_factory=FaultConfig)
    bus: BusConfig | None = None
    runtime: sec.Runtime = field(default_factory=sec.Runtime)
    steady_window: float = 10.0
    target: sec.TargetSection | None = None
    data: dict[str, Any] = field(default_factory=dict, repr=False)  # the tables it was built from
    overrides: dict[str, Any] = field(default_factory=dict)  # dotted keys set over the file

    @property
    def control_period(self) -> float:
        return self.world.control_period

    @property
    def ticks(self) -> int:
        return int(round(self.duration / self.control_period))

    @property
    def n_agents(self) -> int:
        return self.world.n_robots

    @property
    def formation_every(self) -> int:
        return self.agents[0].formation_every

    def with_overrides(self, overrides: dict[str, Any]) -> Scenario:
        """The same file with more dotted-key overrides (validated like the file)."""
        sc = build_with_overrides(self.data, self.source, overrides)
        return dataclasses.replace(sc, overrides={**self.overrides, **overrides})

    def with_controller(self, controller: str) -> Scenario:
        """The same scenario run by another motion controller."""
        return self.with_overrides({"controller.motion": controller})


def build_with_overrides(data: dict[str, Any], source: str, overrides: dict[str, Any]) -> Scenario:
    """A copy of ``data`` with ``overrides`` set, read and built; any problem is one
    :class:`ScenarioError` line naming the file and the key."""
    data = copy.deepcopy(data)
    for key, value in overrides.items():
        set_dotted(data, key, value, source)
    try:
        return build(data, source, dict(overrides))
    except ConfigError as exc:
        if isinstance(exc, sec.ScenarioError):
            raise
        raise sec.ScenarioError(str(exc)) from None


@dataclass(frozen=True)
class Sections:
    """Every table of a scenario file, read and checked; nothing built yet."""

    meta: sec.Meta
    timing: sec.Timing
    robot: sec.RobotDefaults
    target: sec.TargetSection
    starts: tuple[sec.RobotStart, ...]
    obstacles: sec.Obstacles
    walls: np.ndarray  # k x 5: x1, y1, x2, y2, thickness
    switching: sec.Switching
    graph: sec.Graph
    control: sec.Control
    protocol: ProtocolParams
    uncertainty: Uncertainty
    faults: FaultConfig
    firmware: sec.Firmware
    bus: BusConfig | None
    runtime: sec.Runtime


def read_sections(data: dict[str, Any], source: str) -> Sections:
    """Read and check every table of ``data`` (unknown keys and tables refused)."""
    top = Table(data, "", source, sec.ScenarioError)
    meta = sec.read_meta(top.table("scenario"), Path(source).stem)
    timing = sec.read_timing(top.table("timing"))
    sec.check_duration(top.table("scenario"), top.table("timing"), meta.duration_s,
                       timing.control_period_s)  # fmt: skip
    robot = sec.read_robot(top.table("robot"))
    target = sec.read_target(top.table("target"), meta.to_rad)
    robot_tables = top.tables("robots")
    if top.has("team"):
        if robot_tables:
            raise top.fail("team", "give either [team] or [[robots]], not both")
        starts = sec.read_team(top.table("team"), robot, target.heading_rad)
    else:
        top.used.add("team")  # not there: only so that no "unknown table" lists it
        if not robot_tables:
            raise top.fail("robots", "at least one [[robots]] entry (or a [team]) is needed")
        starts = sec.read_robots(robot_tables, robot, meta.to_rad)
    n = len(starts)
    if target.informed is not None and max(target.informed) >= n:
        raise top.table("target").fail(
            "informed", f"robot {max(target.informed)} is not in a team of {n}"
        )
    graph = sec.read_graph(top.table("graph"))
    switching = sec.read_formations(top.table("formations"), top.table("switching"))
    # The formation held near obstacles, for this team's size: resolved once, here.
    switching = dataclasses.replace(switching, avoid=avoid_formation(
        list(switching.formations), switching.reference, switching.avoid, n))  # fmt: skip
    protocol = sec.read_protocol(top.table("protocol"), graph.radius_m, timing.formation_period_s)
    _check_passage(top, protocol, switching, n)
    _check_target_gain(top, target.informed, n)
    sections = Sections(
        meta=meta,
        timing=timing,
        robot=robot,
        target=target,
        starts=starts,
        obstacles=sec.read_obstacles(top.tables("obstacles")),
        walls=np.array(sec.read_walls(top.tables("walls")), dtype=float).reshape(-1, 5),
        switching=switching,
        graph=graph,
        control=sec.read_control(
            top.table("controller"), top.table("l1"), top.table("pid"), top.table("dob")
        ),
        protocol=protocol,
        uncertainty=sec.read_uncertainty(top.table("uncertainty")),
        faults=sec.read_faults(top.table("faults"), n, meta.duration_s, timing.control_period_s),
        firmware=sec.read_firmware(top.table("firmware"), timing.control_period_s),
        bus=sec.read_bus(top.table("bus")),
        runtime=sec.read_runtime(top.table("runtime")),
    )
    top.done()
    _check_blind_hold(top, sections)
    return sections


def _check_blind_hold(top: Table, x: Sections) -> None:
    """``[controller] blind_hold_s`` hands a robot whose brain has no recent reading to its
    firmware: refused below one control period (a reading one tick late would hold the
    robot) and, set in the file, with ``[firmware] mode = "none"`` (the hold would drop it;
    the default is then "none")."""
    s, ct = x.control.blind_hold_s, top.table("controller")
    if s is None or not ct.has("blind_hold_s"):
        return
    if s < x.timing.control_period_s:
        raise ct.fail("blind_hold_s", f"below one control period ({x.timing.control_period_s:g}"
                      " s): a reading one tick late would hand the robot to its firmware")  # fmt: skip
    if x.firmware.mode == "none":
        raise ct.fail("blind_hold_s", 'hands a blind robot to its firmware, but [firmware] mode '
                      '= "none" (no onboard loop: it would fall); set "none" here')  # fmt: skip


def blind_hold_ticks(x: Sections) -> int | None:
    """Control ticks a brain runs on a reading this old before it holds (None: never)."""
    s = x.control.blind_hold_s
    if s is None or x.firmware.mode == "none":
        return None
    return max(1, round(s / x.timing.control_period_s))


def _check_target_gain(top: Table, informed: tuple[int, ...] | None, n: int) -> None:
    """``target_gain`` is the gain of an uninformed robot's estimate of the target
    (agents/protocol.py target_consensus): refused when every robot is informed (it would
    do nothing)."""
    if top.table("protocol").has("target_gain") and (informed is None or len(informed) == n):
        raise top.table("protocol").fail(
            "target_gain", "the gain of an uninformed robot's estimate of the target, but "
            "every robot is informed (target.informed): it would do nothing"
        )  # fmt: skip


def _check_passage(top: Table, protocol: ProtocolParams, switching: sec.Switching, n: int) -> None:
    """``passage = "trail"`` follows the line the team switches to near obstacles: refused
    when this team keeps another formation there (it would do nothing)."""
    avoid = switching.formations[int(switching.avoid)]
    if protocol.passage == "trail" and (int(switching.avoid) == switching.reference
                                        or avoid.shape != "line"):  # fmt: skip
        held = "keeps its " + switching.formations[switching.reference].name
        if int(switching.avoid) != switching.reference:
            held = f"switches to {avoid.name}, a {avoid.shape}"
        raise top.table("protocol").fail(
            "passage", f'"trail" follows the line the team switches to near obstacles, but '
            f'this team of {n} {held} ([switching] avoid): name a line there, or "smallest"'
        )  # fmt: skip


def build(data: dict[str, Any], source: str, overrides: dict[str, Any]) -> Scenario:
    """Read every section of ``data`` and build the scenario (``overrides`` already applied)."""
    return build_system(read_sections(data, source), data, source, overrides)


def build_system(
    sections: Sections, data: dict[str, Any], source: str, overrides: dict[str, Any]
) -> Scenario:
    """The system a run needs from its read sections: the linear model and LQR gain, the
    graph, the world's configuration and every agent's."""
    x = sections
    meta, timing, robot, target, starts = x.meta, x.timing, x.robot, x.target, x.starts
    switching, graph, control, protocol = x.switching, x.graph, x.control, x.protocol
    obstacles, walls = x.obstacles, x.walls
    n = len(starts)

    A, B = linear_model(robot.params)
    K = gain(control.gains, A, B)
    A_graph = adjacency(graph.kind, n)
    avoid = int(switching.avoid)  # resolved for the team's size in read_sections
    path = TargetPath(
        target.start,
        (target.speed_m_s * math.cos(target.heading_rad),
         target.speed_m_s * math.sin(target.heading_rad)),
        target.motion,
    )  # fmt: skip
    world = WorldConfig(
        initial_states=np.array([s.state for s in starts]),
        initial_positions=np.array([s.position for s in starts], dtype=float),
        robot_radii=np.array([s.radius_m for s in starts]),
        detection_radii=np.array([s.detection_radius_m for s in starts]),
        obstacles=np.array(obstacles.discs, dtype=float).reshape(-1, 3),
        params=robot.params,
        uncertainty=x.uncertainty,
        model=robot.model,
        control_period=timing.control_period_s,
        physics_dt=timing.physics_dt_s,
        fall_angle=robot.fall_angle_rad,
        detect_every=timing.formation_every,
        firmware=FirmwareConfig(x.firmware.mode, x.firmware.timeout_s),
        walls=walls[:, :4].copy(),
        wall_thickness=walls[:, 4].copy(),
        obstacle_motions=obstacles.motions,
        wheel_torque_max=robot.params.wheel_torque_max,
    )
    motion = MotionSpec(control.motion, A, B, K, timing.control_period_s, control.l1, control.pid,
                        control.dob, robot.params.wheel_torque_max)  # fmt: skip
    agents = [
        AgentConfig(
            agent_id=i,
            n_agents=n,
            adjacency_row=tuple(float(a) for a in A_graph[i]),
            graph=graph.kind,
            formations=switching.formations,
            reference_formation=switching.reference,
            avoid_formation=avoid,
            switch_hold=switching.hold_s,
            target=path,
            informed=target.informed is None or i in target.informed,
            robot_radius=starts[i].radius_m,
            detection_radius=starts[i].detection_radius_m,
            motion=motion,
            control_period=timing.control_period_s,
            formation_every=timing.formation_every,
            protocol=protocol,
            blind_hold=blind_hold_ticks(x),
            pace=target.pace,
        )
        for i in range(n)
    ]
    return Scenario(
        name=meta.name,
        source=source,
        duration=meta.duration_s,
        seed=meta.seed,
        world=world,
        agents=agents,
        controller=control.motion,
        gains=control.gains,
        formation_period=timing.formation_period_s,
        fault_config=x.faults,
        bus=x.bus,
        runtime=x.runtime,
        steady_window=meta.steady_window_s,
        target=target,
        data=data,
        overrides=overrides,
    )
