"""One reader per scenario table, each returning a frozen dataclass (nothing is built here:
:mod:`formation.scenario.build` does that).

Every reader takes a :class:`formation.config.Table` and refuses unknown keys,
wrong types, non-finite numbers and impossible values with one line naming
the file and the key. ``docs/scenario.md`` lists every key. The readers live
by table group:

* :mod:`.world`: [scenario], [timing], [robot], [[robots]] / [team], [uncertainty], [firmware];
* :mod:`.scene`: [target], [[obstacles]], [[walls]], [protocol.cbf], [protocol.gap];
* :mod:`.control`: [formations], [switching], [graph], [controller], [l1], [pid], [dob], [protocol];
* :mod:`.faults`: [faults];
* :mod:`.runtime`: [bus], [runtime].
"""

from __future__ import annotations

from formation.scenario.sections.base import MAX_DURATION_S, MAX_SEED, ScenarioError
from formation.scenario.sections.control import (
    CONTROLLERS,
    Control,
    Graph,
    Switching,
    read_control,
    read_formations,
    read_graph,
    read_protocol,
)
from formation.scenario.sections.faults import read_faults
from formation.scenario.sections.runtime import Runtime, read_bus, read_runtime
from formation.scenario.sections.scene import (
    Obstacles,
    TargetSection,
    read_obstacles,
    read_target,
    read_walls,
)
from formation.scenario.sections.world import (
    TEAM_LAYOUTS,
    Firmware,
    Meta,
    RobotDefaults,
    RobotStart,
    Timing,
    check_duration,
    read_firmware,
    read_meta,
    read_robot,
    read_robots,
    read_team,
    read_timing,
    read_uncertainty,
)

__all__ = [
    "CONTROLLERS",
    "MAX_DURATION_S",
    "MAX_SEED",
    "TEAM_LAYOUTS",
    "Control",
    "Firmware",
    "Graph",
    "Meta",
    "Obstacles",
    "RobotDefaults",
    "RobotStart",
    "Runtime",
    "ScenarioError",
    "Switching",
    "TargetSection",
    "Timing",
    "check_duration",
    "read_bus",
    "read_control",
    "read_faults",
    "read_firmware",
    "read_formations",
    "read_graph",
    "read_meta",
    "read_obstacles",
    "read_protocol",
    "read_robot",
    "read_robots",
    "read_runtime",
    "read_target",
    "read_team",
    "read_timing",
    "read_uncertainty",
    "read_walls",
]
