"""What a robot's brain is configured with: the protocol's gains and one agent's set-up.

Built from a scenario file by :mod:`formation.scenario.build`; read by
:class:`agents.agent.RobotAgent` and the safety layer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from agents.formations import Formation
from agents.motion import MotionSpec
from agents.navigation import NavigationParams
from agents.pace import PaceParams
from agents.passage import PassageParams
from agents.safety import SafetyParams
from agents.standoff import StandoffParams
from agents.target import TargetPath


@dataclass(frozen=True)
class ProtocolParams:
    """Gains of the planar law V = v_target + k_u (u1 + u2 + u3) (eq. 9)."""

    k_u: float = 0.25  # m/s per unit of u
    eps: float = 1.0  # boundary layer of the normalised terms (eq. 5-6), m
    k_avoid: float = 1.0  # weight of u3
    avoid_limit: float = 4.0  # cap of |u3| per object
    agent_avoid_radius: float = 1.5  # R for other robots in eq. 7-8, m
    v_max: float = 2.0  # saturation of the planar speed command, m/s
    feedforward: bool = True  # add the navigator's velocity to V
    assign_margin: float = 0.2  # re-map only if L^F drops by this fraction
    stale_after: float = 1.0  # s: a neighbour silent this long is left out
    p_window: float = 1.0  # m: |p_ref - p| is held within this (anti-windup)
    # m: p - p_ref is held within this while re-forming in the open (agents/agent.py
    # _advance_reference, docs/safety.md round 5); >= p_window: off
    p_window_reform: float = 0.3
    # m: |p_ref - p| is held within this while the heading reference has more than a
    # quarter turn to go (agents/agent.py _advance_reference): a robot turning round does
    # not chase a position error along its old heading (docs/safety.md round 8); >= p_window: off
    p_window_turn: float = 0.1
    heading_tau: float = 0.3  # s: time constant of the heading reference filter
    speed_tau: float = 0.2  # s: time constant of the speed reference filter
    accel_max: float = 1.0  # m/s^2: rate limit of the speed reference
    graph_radius: float = math.inf  # m: communication range of a "distance" graph
    target_gain: float = 0.5  # per protocol tick: consensus gain of the target estimate
    # The safety layer (agents/safe_motion.py, docs/safety.md): "cbf" | "none", "gap" | "none".
    safety: str = "cbf"
    navigation: str = "gap"
    safety_params: SafetyParams = field(default_factory=SafetyParams)
    navigation_params: NavigationParams = field(default_factory=NavigationParams)
    safety_range: float = 6.0  # m: robots heard of within this enter the filter
    # How a robot near barriers turns at speed (agents/safe_motion.py choose_turn):
    # "rollout" (the short way, the long way or brake first, by a 1.2 s rollout), "none".
    turn_plan: str = "rollout"
    # Ordered passage (agents/passage.py): in the line formation near obstacles a robot
    # follows the trail its predecessor in the file drove ("trail") or its slot ("none").
    passage: str = "none"
    passage_params: PassageParams = field(default_factory=PassageParams)
    # Two robots stopped face to face, each pushing into the other: one gives way
    # (agents/standoff.py): "give_way" | "none".
    standoff: str = "give_way"
    standoff_params: StandoffParams = field(default_factory=StandoffParams)
    # How far the position reference may pull near barriers (agents/protocol.py
    # reference_window): "window" (p_window's bounds only) | "filter" (also the speeds the
    # safety filter allows; docs/safety.md round 13).
    reference_pull: str = "window"


@dataclass(frozen=True)
class AgentConfig:
    agent_id: int
    n_agents: int
    adjacency_row: tuple[float, ...]  # (n,) a_ij of the fixed graph
    graph: str
    formations: tuple[Formation, ...]
    reference_formation: int
    avoid_formation: int
    switch_hold: float  # s without detection before going back (section 4: 3 s)
    target: TargetPath
    informed: bool  # this robot knows the target; else it estimates it from shares
    robot_radius: float
    detection_radius: float
    motion: MotionSpec
    control_period: float
    formation_every: int  # control ticks per protocol update
    protocol: ProtocolParams = ProtocolParams()
    # Control ticks a brain runs on a reading this old before it sends hold commands, so the
    # robot's firmware balances it on its own sensors (agents/estimate.py); None: never.
    blind_hold: int | None = None
    # The target waits for a team that lags behind it (agents/pace.py); None: it keeps the
    # path's schedule (eq. 6's c(t)).
    pace: PaceParams | None = None

    @property
    def neighbours(self) -> tuple[int, ...]:
        return tuple(j for j, a in enumerate(self.adjacency_row) if a > 0)

    @property
    def target_start(self) -> np.ndarray:
        return np.array(self.target.start)

    @property
    def target_velocity(self) -> np.ndarray:
        return np.array(self.target.velocity)
