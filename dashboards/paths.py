"""Every entity path of a formation recording, spelled once (:class:`Paths`).

The recorder writes them, the blueprint shows them, the report and the
tests read them (this module imports nothing heavy, so a launcher can use
it without loading Rerun). Two timelines index every temporal row: ``sim_time`` (simulated
seconds, a duration) and ``tick`` (the control tick, a sequence).

==========================================  ==============================================
entity                                      what (archetype)
==========================================  ==============================================
``world/robots/<i>``                        pose every tick (Points2D, radius = robot's)
``world/robots/<i>/heading``                heading arrow every tick (Arrows2D)
``world/robots/<i>/trail``                  path so far, one row per batch (LineStrips2D)
``world/slots/<i>``                         assigned formation point, protocol ticks
``world/target``                            the virtual target, protocol ticks (Points2D):
                                            c(t - D), the team's largest D (agents/pace.py)
``world/obstacles``                         static obstacles (Points2D with radii)
``world/obstacles/detection_rings``         static detection rings, r + R_det
``world/collisions``, ``world/falls``       every collision / fall so far (markers)
``plots/formation_error/team``              sqrt(mean e_i^2) over standing robots
``plots/formation_error/robots/<i>``        robot i's error (Scalars)
``plots/robots/<i>/<q>``                    q in tilt, tilt_rate, speed, C_L, C_R (every
                                            tick), u1, u2, u3, V (x, y), formation,
                                            detecting, navigation, safety, behind_s
                                            (the target's delay D, agents/pace.py;
                                            protocol ticks)
``plots/robots/<i>/<controller>/<group>``   the controller's columns grouped by the name
                                            before a ``_<digit>`` suffix: l1/x_tilde,
                                            l1/w_hat, ..., pid/p, pid/i, pid/d
``plots/world/min_clearance``               obstacle, robot, so far (Scalars, 3 series)
``plots/bus/[<channel>/]<src>_to_<dst>/<q>``  counts (sent, delivered, dropped,
                                            duplicated) and delay (median, p99, max) per
                                            link; ``<channel>`` (sensor, command, share)
                                            when the stream has a channel column
``plots/misc/<source>/<stream>``            any stream the recorder does not know, raw
``events/<kind>``                           TextLog per kind of
                                            ``formation.telemetry.EVENT_KINDS``;
                                            ``events/other`` for an unknown kind
``scenario``                                static: the scenario file (TextDocument)
``scenario/info``                           static: the run's facts (RunInfo JSON)
``formations/<name>``                       static: the formation's basic points
``recording/received``                      static, rewritten: batches and rows received
                                            per source and stream (JSON), so a file cut
                                            short still says what it holds
==========================================  ==============================================
"""

from __future__ import annotations

import re

TIME = "sim_time"  # simulated seconds (duration timeline)
TICK = "tick"  # control ticks (sequence timeline)

PROTOCOL_VECTORS = ("u1", "u2", "u3", "V")
LINK_GROUPS = ("counts", "delay")
_SUFFIX = re.compile(r"_\d+$")


def column_group(column: str) -> str:
    """A controller column's series group: its name without a ``_<digit>`` suffix.

    ``x_tilde_3`` -> ``x_tilde``, ``theta_hat_0_2`` -> ``theta_hat_0``, ``p_1`` -> ``p``,
    ``gain`` -> ``gain``.
    """
    return _SUFFIX.sub("", column)


def column_groups(columns: tuple[str, ...] | list[str]) -> dict[str, list[str]]:
    """``{group: [columns]}`` in first-seen order (see :func:`column_group`)."""
    out: dict[str, list[str]] = {}
    for c in columns:
        out.setdefault(column_group(c), []).append(c)
    return out


class Paths:
    """Every entity path of a recording (see the module docstring)."""

    WORLD = "world"
    ROBOTS = "world/robots"
    SLOTS = "world/slots"
    TARGET = "world/target"
    OBSTACLES = "world/obstacles"
    DETECTION_RINGS = "world/obstacles/detection_rings"
    COLLISIONS = "world/collisions"
    FALLS = "world/falls"
    PLOTS = "plots"
    FORMATION_ERROR = "plots/formation_error"
    TEAM_ERROR = "plots/formation_error/team"
    MIN_CLEARANCE = "plots/world/min_clearance"
    BUS = "plots/bus"
    MISC = "plots/misc"
    EVENTS = "events"
    OTHER_EVENTS = "events/other"
    SCENARIO = "scenario"
    SCENARIO_INFO = "scenario/info"
    FORMATIONS = "formations"
    RECEIVED = "recording/received"

    @staticmethod
    def robot(i: int) -> str:
        return f"world/robots/{i}"

    @staticmethod
    def heading(i: int) -> str:
        return f"world/robots/{i}/heading"

    @staticmethod
    def trail(i: int) -> str:
        return f"world/robots/{i}/trail"

    @staticmethod
    def slot(i: int) -> str:
        return f"world/slots/{i}"

    @staticmethod
    def robot_error(i: int) -> str:
        return f"plots/formation_error/robots/{i}"

    @staticmethod
    def robot_plot(i: int, name: str) -> str:
        """``plots/robots/<i>/<name>``: tilt, tilt_rate, speed, C_L, C_R, u1, ..."""
        return f"plots/robots/{i}/{name}"

    @staticmethod
    def controller(i: int, controller: str, group: str) -> str:
        """``plots/robots/<i>/<controller>/<group>``, e.g. ``plots/robots/0/l1/w_hat``."""
        return f"plots/robots/{i}/{controller}/{group}"

    @staticmethod
    def bus_link(src: int | str, dst: int | str, name: str, channel: str | None = None) -> str:
        """``plots/bus/[<channel>/]<src>_to_<dst>/<name>``; name is ``counts`` or ``delay``."""
        where = f"{channel}/" if channel else ""
        return f"plots/bus/{where}{src}_to_{dst}/{name}"

    @staticmethod
    def event(kind: str) -> str:
        return f"events/{kind}"

    @staticmethod
    def formation(name: str) -> str:
        return f"formations/{name}"

    @staticmethod
    def misc(source: str, stream: str) -> str:
        return f"plots/misc/{source}/{stream}"
