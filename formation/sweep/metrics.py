"""The metrics of a run: the ``formation.summary/1`` summary flattened to named numbers.

Nested numbers become dotted names (``formation_error_m.rms_steady``, ``bus.total.dropped``);
the formation switches become ``switches.count``, ``switches.first_s`` (the first switch
away from the reference formation) and ``switches.back_s`` (the last switch back to it:
when the team has re-formed). Per-link bus counts, the design, the final states and the
event list are left out: they are not one number per run.
"""

from __future__ import annotations

import fnmatch
import math
from typing import Any

# Every metric a summary/1 has today; experiment files' `metrics` and `plots` patterns
# are checked against this list (new numeric summary fields are still kept under "*").
KNOWN_METRICS: tuple[str, ...] = (
    "formation_error_m.final",
    "formation_error_m.rms",
    "formation_error_m.max",
    "formation_error_m.rms_steady",
    "collisions",
    "fallen",
    "min_clearance_m",
    "min_clearance_obstacle_m",
    "min_clearance_robot_m",
    "switches.count",
    "switches.first_s",
    "switches.back_s",
    "agents",
    "sim_time_s",
    "ticks",
    "real_time_factor",
    "bus.total.sent",
    "bus.total.delivered",
    "bus.total.dropped",
    "bus.total.partitioned",
    "bus.total.duplicated",
    "bus.total.median_s",
    "bus.total.p99_s",
    "bus.total.max_s",
    "bus.deadline_misses",
    "bus.malformed",
    "motion.tilt_max_rad_all",
    "motion.torque_rms_nm_mean",
    "firmware_takeovers",
    "commands_not_applied",
    "target_delay_s",
    *(
        f"bus.channels.{c}.{k}"
        for c in ("sensor", "command", "share")
        for k in ("sent", "delivered", "dropped", "duplicated", "out_of_range", "median_s", "max_s")
    ),
)

# Metrics that cannot be negative: every known one but the clearances (below 0 when bodies
# overlap), the runs' own times, and every bus number (counts, delays). Their intervals are
# cut at 0 (formation.sweep.aggregate.interval).
NON_NEGATIVE: frozenset[str] = frozenset(
    [*(m for m in KNOWN_METRICS if "clearance" not in m), "wall_time_s", "run_time_s"]
)


def floor_of(metric: str) -> float:
    """The smallest value ``metric`` can take: 0 for :data:`NON_NEGATIVE` and ``bus.*``
    (the bus numbers a summary gains under "*" too), else -inf."""
    return 0.0 if metric in NON_NEGATIVE or metric.startswith("bus.") else -math.inf


# Plotted unless an experiment names its own `plots`.
DEFAULT_PLOTS: tuple[str, ...] = (
    "formation_error_m.rms_steady",
    "formation_error_m.max",
    "collisions",
    "fallen",
    "min_clearance_m",
    "switches.first_s",
    "switches.back_s",
)

# Not metrics: identity of the run (in the row's own columns) or not one number per run.
_SKIP = {
    "schema",
    "scenario_overrides",  # the run's inputs (the overrides column has them), not results
    "steady_window_s",
    "scenario",
    "scenario_file",
    "controller",
    "mode",
    "clock",
    "seed",
    "control_period_s",
    "formation_period_s",
    "wall_time_s",
    "final_state_digest",
    "design",
    "faults",
    "final_states",
    "events",
    "switches_by_agent",
    "formation_switches",
    "telemetry_sent",
    "recording",
    "bus.links",
    "bus.fault_seed",
    "agent_lives",
    "membership",
    "motion.tilt_max_rad",
    "motion.torque_rms_nm",
    "complete",
}


def flatten(summary: dict[str, Any]) -> dict[str, float]:
    """Every numeric leaf of ``summary`` as ``{dotted name: float}`` (None -> NaN)."""
    out: dict[str, float] = {}

    def walk(d: dict, prefix: str) -> None:
        for k, v in d.items():
            key = f"{prefix}.{k}" if prefix else str(k)
            if key in _SKIP:
                continue
            if isinstance(v, dict):
                walk(v, key)
            elif isinstance(v, bool):
                out[key] = float(v)
            elif isinstance(v, (int, float)):
                out[key] = float(v)
            elif v is None and key in KNOWN_METRICS:
                out[key] = math.nan

    walk(summary, "")
    out.update(switch_metrics(summary.get("formation_switches", [])))
    return out


def switch_metrics(switches: list[dict]) -> dict[str, float]:
    """Count, first switch away and last switch back to the reference formation (s)."""
    nan = math.nan
    if not switches:
        return {"switches.count": 0.0, "switches.first_s": nan, "switches.back_s": nan}
    reference = switches[0]["from"]  # the team starts in its reference formation
    back = [s["t"] for s in switches if s["to"] == reference]
    return {
        "switches.count": float(len(switches)),
        "switches.first_s": float(switches[0]["t"]),
        "switches.back_s": float(back[-1]) if back else nan,
    }


def select(metrics: dict[str, float], patterns: tuple[str, ...]) -> dict[str, float]:
    """The metrics whose names match any of ``patterns`` (fnmatch)."""
    return {k: v for k, v in metrics.items() if any(fnmatch.fnmatchcase(k, p) for p in patterns)}
