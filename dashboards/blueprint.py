"""The layout of a formation recording: every entity path, and the viewer blueprint.

Entity paths are spelled here and nowhere else (:class:`Paths`); the
recorder writes them, the blueprint shows them, the report and the tests
read them. Two timelines index every temporal row: ``sim_time`` (simulated
seconds, a duration) and ``tick`` (the control tick, a sequence).

=====================================  ==================================================
entity                                 what (archetype)
=====================================  ==================================================
``world/robots/<i>``                   pose every tick (Points2D, radius = robot radius)
``world/robots/<i>/heading``           heading arrow every tick (Arrows2D)
``world/robots/<i>/trail``             path so far, one row per batch (LineStrips2D)
``world/slots/<i>``                    assigned formation point, protocol ticks (Points2D)
``world/target``                       the virtual target, protocol ticks (Points2D)
``world/obstacles``                    static obstacles (Points2D with radii)
``world/obstacles/detection_rings``    static detection rings, r + R_det (LineStrips2D)
``world/collisions``, ``world/falls``  every collision / fall so far (Points2D markers)
``plots/formation_error/team``         sqrt(mean e_i^2) over standing robots (Scalars)
``plots/formation_error/robots/<i>``   robot i's error (Scalars)
``plots/robots/<i>/<q>``               q in tilt, tilt_rate, speed, C_L, C_R (every tick),
                                       u1, u2, u3, V (x, y), formation, detecting
``plots/robots/<i>/l1/<q>``            x_tilde, w_hat, theta_hat_0, theta_hat_1,
                                       sigma_hat, u_ad (one series per component)
``plots/robots/<i>/pid/<q>``           p, i, d (per channel)
``plots/world/min_clearance``          obstacle, robot, so far (Scalars, 3 series)
``plots/bus/<src>_to_<dst>/<q>``       counts (sent, delivered, dropped, duplicated) and
                                       delay (median, p99, max) per link
``plots/misc/<source>/<stream>``       any stream the recorder does not know, raw
``events/<kind>``                      TextLog per kind: collision, fall, detection,
                                       switch, fault, ...
``scenario``                           static: the scenario file (TextDocument)
``scenario/info``                      static: JSON facts the report needs (TextDocument)
``formations/<name>``                  static: the formation's basic points (Points2D)
=====================================  ==================================================
"""

from __future__ import annotations

import numpy as np
import rerun.blueprint as rrb

TIME = "sim_time"  # simulated seconds (duration timeline)
TICK = "tick"  # control ticks (sequence timeline)

ROBOT_SERIES = ("tilt", "tilt_rate", "speed", "C_L", "C_R")
PROTOCOL_VECTORS = ("u1", "u2", "u3", "V")
L1_GROUPS = ("x_tilde", "w_hat", "theta_hat_0", "theta_hat_1", "sigma_hat", "u_ad")
PID_GROUPS = ("p", "i", "d")
BUS_GROUPS = ("counts", "delay")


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
    SCENARIO = "scenario"
    SCENARIO_INFO = "scenario/info"
    FORMATIONS = "formations"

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
    def l1(i: int, name: str) -> str:
        return f"plots/robots/{i}/l1/{name}"

    @staticmethod
    def pid(i: int, name: str) -> str:
        return f"plots/robots/{i}/pid/{name}"

    @staticmethod
    def bus_link(src: int | str, dst: int | str, name: str) -> str:
        """``plots/bus/<src>_to_<dst>/<name>``; name is ``counts`` or ``delay``."""
        return f"plots/bus/{src}_to_{dst}/{name}"

    @staticmethod
    def event(kind: str) -> str:
        return f"events/{kind}"

    @staticmethod
    def formation(name: str) -> str:
        return f"formations/{name}"

    @staticmethod
    def misc(source: str, stream: str) -> str:
        return f"plots/misc/{source}/{stream}"


def links_of(adjacency: np.ndarray | None) -> list[tuple[int, int]]:
    """Directed links (src, dst) an agent dst hears: dst's neighbours src."""
    if adjacency is None:
        return []
    a = np.asarray(adjacency)
    return [(j, i) for i in range(a.shape[0]) for j in range(a.shape[1]) if i != j and a[i, j]]


def _series(name: str, paths: list[str], **kw) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(name=name, contents=[f"+ /{p}" for p in paths], **kw)


def build_blueprint(
    n_robots: int,
    controller: str = "l1",
    links: list[tuple[int, int]] | None = None,
    bounds: tuple[tuple[float, float], tuple[float, float]] | None = None,
) -> rrb.Blueprint:
    """The viewer layout: map and event log on the left, time series in tabs on the right.

    ``bounds`` is the map's initial ((x_min, x_max), (y_min, y_max)); ``links``
    the bus links shown per receiving agent (all of ``plots/bus`` is in its
    own tab too, so a link missing here still shows).
    """
    robots = range(n_robots)
    map_view = rrb.Spatial2DView(
        name="Map",
        origin=f"/{Paths.WORLD}",
        visual_bounds=None
        if bounds is None
        else rrb.VisualBounds2D(x_range=list(bounds[0]), y_range=list(bounds[1])),
    )
    events = rrb.TextLogView(name="Events", origin=f"/{Paths.EVENTS}")
    error = rrb.TimeSeriesView(name="Formation error (m)", origin=f"/{Paths.FORMATION_ERROR}")

    states = rrb.Grid(
        _series("Tilt theta (rad)", [Paths.robot_plot(i, "tilt") for i in robots]),
        _series("Tilt rate (rad/s)", [Paths.robot_plot(i, "tilt_rate") for i in robots]),
        _series("Speed p_dot (m/s)", [Paths.robot_plot(i, "speed") for i in robots]),
        _series("Min clearance (m)", [Paths.MIN_CLEARANCE]),
        name="States",
    )
    torques = rrb.Vertical(
        _series("C_L (N m)", [Paths.robot_plot(i, "C_L") for i in robots]),
        _series("C_R (N m)", [Paths.robot_plot(i, "C_R") for i in robots]),
        name="Torques",
    )
    protocol = rrb.Grid(
        *[
            _series(f"{q} (x, y)", [Paths.robot_plot(i, q) for i in robots])
            for q in PROTOCOL_VECTORS
        ],
        _series(
            "Formation index / detecting",
            [Paths.robot_plot(i, q) for i in robots for q in ("formation", "detecting")],
        ),
        name="Protocol",
    )
    if controller == "pid":
        ctrl = rrb.Grid(
            *[_series(f"PID {g} term", [Paths.pid(i, g) for i in robots]) for g in PID_GROUPS],
            name="PID terms",
        )
    else:
        ctrl = rrb.Grid(
            *[_series(f"L1 {g}", [Paths.l1(i, g) for i in robots]) for g in L1_GROUPS],
            name="L1 estimates",
        )
    bus_views = []
    for dst in sorted({d for _, d in links or []}):
        srcs = [s for s, d in links or [] if d == dst]
        bus_views.append(
            _series(f"Bus -> agent {dst}: counts", [Paths.bus_link(s, dst, "counts") for s in srcs])
        )
        bus_views.append(
            _series(
                f"Bus -> agent {dst}: delay (s)", [Paths.bus_link(s, dst, "delay") for s in srcs]
            )
        )
    bus_all = rrb.TimeSeriesView(name="Bus (all links)", origin=f"/{Paths.BUS}")
    bus = rrb.Grid(*bus_views, bus_all, name="Bus") if bus_views else bus_all
    scenario = rrb.Horizontal(
        rrb.TextDocumentView(name="Scenario file", origin=f"/{Paths.SCENARIO}"),
        rrb.Spatial2DView(name="Formations", origin=f"/{Paths.FORMATIONS}"),
        name="Scenario",
    )
    misc = rrb.TimeSeriesView(name="Other streams", origin=f"/{Paths.MISC}")
    layout = rrb.Horizontal(
        rrb.Vertical(map_view, events, row_shares=[3, 1]),
        rrb.Vertical(
            error,
            rrb.Tabs(states, torques, ctrl, protocol, bus, scenario, misc),
            row_shares=[1, 2],
        ),
        column_shares=[1, 1],
    )
    return rrb.Blueprint(
        layout,
        rrb.TimePanel(timeline=TIME),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        auto_views=False,
    )


def scenario_bounds(scenario) -> tuple[tuple[float, float], tuple[float, float]]:
    """The map's initial extent: start positions, the target's path and the obstacles."""
    w = scenario.world
    cfg = scenario.agents[0]
    end = cfg.target_start + cfg.target_velocity * scenario.duration
    pts = [w.initial_positions, np.array([cfg.target_start, end])]
    if len(w.obstacles):
        r = w.obstacles[:, 2:3] + float(np.max(w.detection_radii))
        pts += [w.obstacles[:, :2] - r, w.obstacles[:, :2] + r]
    allp = np.vstack(pts)
    lo, hi = allp.min(axis=0) - 3.0, allp.max(axis=0) + 3.0
    return (float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1]))


def blueprint_for(scenario) -> rrb.Blueprint:
    """The blueprint of a recording of ``scenario`` (None: a generic 3-robot layout)."""
    if scenario is None:
        return build_blueprint(3)
    adjacency = np.array([a.adjacency_row for a in scenario.agents])
    return build_blueprint(
        scenario.n_agents, scenario.controller, links_of(adjacency), scenario_bounds(scenario)
    )
