"""What goes into the world and what comes out: its configuration, what the robots sense
after a step, what happened (events) and the run's statistics. :class:`plant.world.World`
takes a :class:`WorldConfig` and returns :class:`Observation` s.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from model.robot import RobotParams
from model.trajectory import Motion
from plant.firmware import FirmwareConfig
from plant.uncertainty import Uncertainty


@dataclass(frozen=True)
class WorldConfig:
    """What the plant needs to know about the world."""

    initial_states: np.ndarray  # (n, 6) eq. 2 states
    initial_positions: np.ndarray  # (n, 2) planar x, y
    robot_radii: np.ndarray  # (n,)
    detection_radii: np.ndarray  # (n,)
    obstacles: np.ndarray  # (q, 3): x, y, radius
    params: RobotParams = RobotParams()
    uncertainty: Uncertainty = Uncertainty()
    model: str = "linear"
    control_period: float = 0.005
    physics_dt: float = 0.001
    fall_angle: float = 0.6  # rad
    detect_every: int = 1  # ticks between range-sensor scans (the agents' protocol period)
    firmware: FirmwareConfig = FirmwareConfig()
    wheel_torque_max: float = np.inf  # N m per wheel: the motors cannot give more
    walls: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # (m, 4): x1, y1, x2, y2
    wall_thickness: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (m,) m
    # One per obstacle (None: it stands still), or empty: every obstacle stands still. A
    # moving obstacle's ``obstacles`` row gives its radius; its motion, where it is.
    obstacle_motions: tuple[Motion | None, ...] = ()

    @property
    def n_robots(self) -> int:
        return len(self.initial_states)

    @property
    def substeps(self) -> int:
        return int(round(self.control_period / self.physics_dt))


@dataclass(frozen=True)
class Event:
    """Something that happened in the world at time t."""

    t: float
    tick: int
    kind: str  # "collision", "fall", "firmware_on", "firmware_off"
    robot: int
    other: int  # obstacle, wall or robot index, or -1
    other_kind: str  # "obstacle", "wall", "robot", ""
    distance: float  # surface-to-surface clearance (negative: overlap) before the correction
    speed: float = 0.0  # collisions: approach speed along the contact normal, m/s


@dataclass
class Observation:
    """What every robot senses after a step."""

    tick: int
    t: float
    states: np.ndarray  # (n, 8): x, y, p, theta, p_dot, theta_dot, psi, psi_dot
    fallen: np.ndarray  # (n,) bool
    detections: list[np.ndarray]  # per robot (k, 5): kind, id, x, y, radius; empty between scans
    firmware: np.ndarray  # (n,) bool: the onboard loop holds the robot (no brain's command)
    walls: list[np.ndarray] = field(default_factory=list)  # per robot (w, 6): the parts it sees
    # ``states`` as Python floats (rows of 8), when the step had them (the float step of a
    # small team): the plant's loop reads them without converting the array again.
    rows: list[list[float]] | None = None


@dataclass
class WorldStats:
    collisions: int = 0  # new contacts (events of kind "collision")
    falls: int = 0
    min_clearance: float = np.inf
    min_clearance_obstacle: float = np.inf
    min_clearance_robot: float = np.inf
    events: list[Event] = field(default_factory=list)
