"""The viewer blueprint of a formation recording: map, events and time series in tabs.

The entity paths it shows are :class:`dashboards.paths.Paths`; the layout
is built from a run's :class:`dashboards.runinfo.RunInfo` (team size,
controller, bus links, the map's extent).
"""

from __future__ import annotations

from dataclasses import dataclass

import rerun.blueprint as rrb

from dashboards.paths import LINK_GROUPS, PROTOCOL_VECTORS, TIME, Paths
from dashboards.runinfo import RunInfo
from formation import telemetry as tm


@dataclass(frozen=True)
class Layout:
    """What only the data tell: the controller's series groups (None: not seen yet), and
    whether the plant reports the command links it receives (its own ``bus`` stream)."""

    controller_groups: tuple[str, ...] | None = None
    command_links: bool = False


def _legend(modes: tuple[str, ...]) -> str:
    """``0 off, 1 direct, ...``: what the levels of a mode series mean."""
    return ", ".join(f"{k} {m.replace('_', ' ')}" for k, m in enumerate(modes))


def _series(name: str, paths: list[str], **kw) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(name=name, contents=[f"+ /{p}" for p in paths], **kw)


def _bus_views(
    n_robots: int, links: list[tuple[int, int]], command_links: bool
) -> list[rrb.TimeSeriesView]:
    """Per receiver (each agent, and the plant), its incoming links, with or without channel."""
    views = []
    for dst in range(n_robots):
        srcs = [s for s, d in links if d == dst]
        for group in LINK_GROUPS:
            paths = [Paths.bus_link(s, dst, group) for s in srcs]
            paths += [Paths.bus_link(s, dst, group, "share") for s in srcs]
            paths.append(Paths.bus_link("plant", dst, group, "sensor"))
            unit = " (s)" if group == "delay" else ""
            views.append(_series(f"Bus -> agent {dst}: {group}{unit}", paths))
    for group in LINK_GROUPS if command_links else ():
        paths = [Paths.bus_link(i, "plant", group, "command") for i in range(n_robots)]
        unit = " (s)" if group == "delay" else ""
        views.append(_series(f"Bus -> plant: {group}{unit}", paths))
    return views


def _controller_tab(
    n_robots: int, controller: str, groups: tuple[str, ...] | None
) -> rrb.Container:
    robots = range(n_robots)
    title = {"l1": "L1", "pid": "PID"}.get(controller, controller)
    if groups:
        views = [
            _series(f"{title} {g}", [Paths.controller(i, controller, g) for i in robots])
            for g in groups
        ]
    else:  # groups not known yet: one view per robot with everything its controller sends
        views = [
            rrb.TimeSeriesView(
                name=f"{title} robot {i}", origin=f"/{Paths.robot_plot(i, controller)}"
            )
            for i in robots
        ]
    name = {"l1": "L1 estimates", "pid": "PID terms"}.get(controller, f"{title} internals")
    return rrb.Grid(*views, name=name)


def build_blueprint(
    n_robots: int,
    controller: str = "l1",
    links: list[tuple[int, int]] | None = None,
    bounds: tuple[tuple[float, float], tuple[float, float]] | None = None,
    layout: Layout = Layout(),
) -> rrb.Blueprint:
    """The viewer layout: map and event log on the left, time series in tabs on the right.

    ``bounds`` is the map's initial ((x_min, x_max), (y_min, y_max)); ``links``
    the bus links shown per receiving agent (all of ``plots/bus`` is in its
    own tab too, so a link missing here still shows); ``layout`` what the
    data told so far (the recorder re-sends the blueprint when it learns more:
    the controller's groups from its first batch, the plant's command links).
    """
    robots = range(n_robots)
    # y up: the map shows the root space, where world/ is mirrored (scene.Y_UP); so are its bounds
    map_view = rrb.Spatial2DView(
        name="Map",
        origin="/",
        contents=[f"+ /{Paths.WORLD}/**"],
        visual_bounds=None
        if bounds is None
        else rrb.VisualBounds2D(x_range=list(bounds[0]), y_range=[-bounds[1][1], -bounds[1][0]]),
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
        _series(
            f"Navigator mode ({_legend(tm.NAVIGATION_MODES)}) / filter mode "
            f"({_legend(tm.SAFETY_MODES)})",
            [Paths.robot_plot(i, q) for i in robots for q in ("navigation", "safety")],
        ),
        _series(
            "Target's delay D on its path (s)", [Paths.robot_plot(i, "behind_s") for i in robots]
        ),
        name="Protocol",
    )
    ctrl = _controller_tab(n_robots, controller, layout.controller_groups)
    bus_all = rrb.TimeSeriesView(name="Bus (all links)", origin=f"/{Paths.BUS}")
    bus = rrb.Grid(*_bus_views(n_robots, links or [], layout.command_links), bus_all, name="Bus")
    scenario = rrb.Horizontal(
        rrb.TextDocumentView(name="Scenario file", origin=f"/{Paths.SCENARIO}"),
        rrb.Spatial2DView(name="Formations", origin=f"/{Paths.FORMATIONS}"),
        name="Scenario",
    )
    misc = rrb.TimeSeriesView(name="Other streams", origin=f"/{Paths.MISC}")
    root = rrb.Horizontal(
        rrb.Vertical(map_view, events, row_shares=[3, 1]),
        rrb.Vertical(
            error,
            rrb.Tabs(states, torques, ctrl, protocol, bus, scenario, misc),
            row_shares=[1, 2],
        ),
        column_shares=[1, 1],
    )
    return rrb.Blueprint(
        root,
        rrb.TimePanel(timeline=TIME, play_state="following"),  # opens at the latest time
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        auto_views=False,
    )


def blueprint_for(info: RunInfo | None, layout: Layout = Layout()) -> rrb.Blueprint:
    """The blueprint of a recording of the run ``info`` describes (None: 3 robots)."""
    if info is None:
        return build_blueprint(3, "controller", layout=layout)
    return build_blueprint(
        info.n_robots, info.controller or "controller", info.links(), info.bounds(), layout
    )
