"""One reader per scenario table, each returning a frozen dataclass (nothing is built here).

Every reader takes a :class:`formation.config.Table` and refuses unknown keys,
wrong types, non-finite numbers and impossible values with one line naming
the file and the key. ``docs/scenario.md`` lists every key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

from agents.agent import ProtocolParams
from agents.dob import DOBParams
from agents.formations import SHAPES, Formation
from agents.graph import KINDS
from agents.l1 import L1Params
from agents.motion import CONTROLLERS, PIDGains
from agents.safe_motion import NAVIGATION_MODES, SAFETY_MODES
from bus.faults import (
    CHANNELS,
    JITTER_KINDS,
    PERFECT,
    Burst,
    Crash,
    FaultConfig,
    LinkFaults,
    Partition,
    Pause,
    link,
    link_name,
)
from bus.session import MODES, BusConfig, BusConfigError
from formation.config import (
    ConfigError,
    Table,
    all_of,
    at_most,
    in_range,
    non_negative,
    one_of,
    positive,
    probability,
)
from formation.scenario.scene import (  # noqa: F401 - the scene's tables, read there
    Obstacles,
    TargetSection,
    read_cbf,
    read_gap,
    read_obstacles,
    read_target,
    read_walls,
)
from model.robot import STATE_NAMES, RobotParams
from plant.uncertainty import ThetaTerm, Uncertainty


class ScenarioError(ConfigError):
    """A scenario that cannot be run; the message names the file and the key."""


MAX_DURATION_S = 1e6  # about 11 days of simulated time: anything longer is a typo
MAX_SEED = 2**32 - 1


# -- [scenario], [timing] ------------------------------------------------------------------
@dataclass(frozen=True)
class Meta:
    name: str
    duration_s: float
    seed: int
    steady_window_s: float
    angle_unit: str  # "deg" or "rad": psi in initial states and target.heading

    @property
    def to_rad(self) -> float:
        return math.pi / 180 if self.angle_unit == "deg" else 1.0


def read_meta(t: Table, default_name: str) -> Meta:
    meta = Meta(
        name=t.get("name", str, default_name),
        duration_s=t.number("duration_s", 90.0, all_of(positive, at_most(MAX_DURATION_S))),
        seed=t.get("seed", int, 0, in_range(0, MAX_SEED)),
        steady_window_s=t.number("steady_window_s", 10.0, positive),
        angle_unit=t.get("angle_unit", str, "deg", one_of(("deg", "rad"))),
    )
    t.done()
    return meta


@dataclass(frozen=True)
class Timing:
    control_period_s: float
    physics_dt_s: float
    formation_period_s: float

    @property
    def formation_every(self) -> int:
        return int(round(self.formation_period_s / self.control_period_s))


def read_timing(t: Table, duration_s: float) -> Timing:
    tm = Timing(
        control_period_s=t.number("control_period_s", 0.005, all_of(positive, at_most(1.0))),
        physics_dt_s=t.number("physics_dt_s", 0.001, positive),
        formation_period_s=t.number("formation_period_s", 0.05, positive),
    )
    substeps = tm.control_period_s / tm.physics_dt_s
    if abs(substeps - round(substeps)) > 1e-9 or round(substeps) < 1:
        raise t.fail("physics_dt_s", f"must divide control_period_s ({tm.control_period_s}), "
                     f"got {tm.physics_dt_s}")  # fmt: skip
    every = tm.formation_period_s / tm.control_period_s
    if abs(every - round(every)) > 1e-9 or round(every) < 1:
        raise t.fail("formation_period_s", f"must be a multiple of control_period_s "
                     f"({tm.control_period_s}), got {tm.formation_period_s}")  # fmt: skip
    if duration_s < tm.control_period_s:
        raise t.fail("control_period_s", f"longer than the scenario ({duration_s} s)")
    if duration_s / tm.control_period_s > 2**31:
        raise t.fail("control_period_s", f"{duration_s / tm.control_period_s:.3g} ticks: too many")
    t.done()
    return tm


# -- [robot], [[robots]], [team] -------------------------------------------------------------
@dataclass(frozen=True)
class RobotDefaults:
    params: RobotParams
    model: str  # "linear" (eq. 2) or "nonlinear" (eq. 1)
    fall_angle_rad: float
    radius_m: float
    detection_radius_m: float


def read_robot(t: Table) -> RobotDefaults:
    d = RobotParams()
    physical = {f.name: t.number(f.name, getattr(d, f.name), positive)
                for f in fields(RobotParams) if f.name != "wheel_torque_max"}  # fmt: skip
    params = RobotParams(
        **physical,
        wheel_torque_max=t.number("wheel_torque_max_nm", d.wheel_torque_max, positive),
    )
    robot = RobotDefaults(
        params=params,
        model=t.get("model", str, "linear", one_of(("linear", "nonlinear"))),
        fall_angle_rad=t.number("fall_angle_deg", 35.0, in_range(1.0, 89.0)) * math.pi / 180,
        radius_m=t.number("radius_m", 0.5, positive),
        detection_radius_m=t.number("detection_radius_m", 3.5, positive),
    )
    t.done()
    return robot


@dataclass(frozen=True)
class RobotStart:
    """One robot's start: eq. 2 state, planar position, sizes."""

    state: tuple[float, ...]  # [p, theta, p_dot, theta_dot, psi, psi_dot], radians
    position: tuple[float, float]
    radius_m: float
    detection_radius_m: float


def read_robots(tables: list[Table], robot: RobotDefaults, to_rad: float) -> list[RobotStart]:
    out = []
    for r in tables:
        s = list(r.numbers("initial_state", 6, required=True))
        for k in (1, 3, 4, 5):  # the angles and their rates
            s[k] *= to_rad
        pos = r.numbers("position", 2)
        if pos is None:  # not given by the paper: p along the initial heading (docs/model.md)
            pos = (s[0] * math.cos(s[4]), s[0] * math.sin(s[4]))
        out.append(
            RobotStart(
                tuple(s),
                (float(pos[0]), float(pos[1])),
                r.number("radius_m", robot.radius_m, positive),
                r.number("detection_radius_m", robot.detection_radius_m, positive),
            )
        )
        r.done()
    return out


TEAM_LAYOUTS = ("grid", "line", "circle")


def read_team(t: Table, robot: RobotDefaults, heading: float) -> list[RobotStart]:
    """Robots generated from a count and a layout, facing the target's heading."""
    n = t.get("count", int, required=True, check=in_range(1, 1000))
    layout = t.get("layout", str, "grid", one_of(TEAM_LAYOUTS))
    spacing = t.number("spacing_m", 3.0, positive)
    cx, cy = t.numbers("center", 2, (0.0, 0.0))
    t.done()
    if spacing < 2 * robot.radius_m:
        raise t.fail("spacing_m", f"robots of radius {robot.radius_m} m would overlap")
    if layout == "line":
        local = [(0.0, -spacing * (k - (n - 1) / 2)) for k in range(n)]
    elif layout == "circle":
        radius = spacing * n / (2 * math.pi) if n > 1 else 0.0
        local = [(radius * math.cos(2 * math.pi * k / n), radius * math.sin(2 * math.pi * k / n))
                 for k in range(n)]  # fmt: skip
    else:
        cols = math.ceil(math.sqrt(n))
        rows = math.ceil(n / cols)
        local = [(-spacing * (k // cols - (rows - 1) / 2), -spacing * (k % cols - (cols - 1) / 2))
                 for k in range(n)]  # fmt: skip
    c, s = math.cos(heading), math.sin(heading)
    return [
        RobotStart(
            (0.0, 0.0, 0.0, 0.0, heading, 0.0),
            (cx + c * x - s * y, cy + s * x + c * y),
            robot.radius_m,
            robot.detection_radius_m,
        )  # fmt: skip
        for x, y in local
    ]


# -- [formations], [switching], [graph] ----------------------------------------------------
@dataclass(frozen=True)
class Switching:
    formations: tuple[Formation, ...]
    reference: int
    avoid: int | None  # None: the smallest-area formation for the team size
    hold_s: float


def read_formations(ft: Table, sw: Table) -> Switching:
    formations = []
    for name in ft.data:
        f = ft.table(name)
        formations.append(
            Formation(
                name,
                f.get("shape", str, required=True, check=one_of(tuple(SHAPES))),
                f.number("spacing_m", required=True, check=positive),
                f.number(
                    "apex_angle_deg",
                    120.0,
                    lambda v: None if 0 < v < 180 else "must be in (0, 180)",
                ),
            )
        )
        f.done()
    ft.done()
    if not formations:
        formations = [Formation("triangle", "wedge", 4.0, 120.0), Formation("line", "line", 3.0)]
    names = [f.name for f in formations]
    ref = sw.get("reference", str, names[0], one_of(names))
    avoid = sw.get("avoid", str, "smallest", one_of((*names, "smallest")))
    hold = sw.number("hold_s", 3.0, non_negative)
    sw.done()
    return Switching(tuple(formations), names.index(ref),
                     None if avoid == "smallest" else names.index(avoid), hold)  # fmt: skip


@dataclass(frozen=True)
class Graph:
    kind: str
    radius_m: float  # communication range of a "distance" graph


def read_graph(t: Table) -> Graph:
    g = Graph(t.get("kind", str, "complete", one_of(KINDS)), t.number("radius_m", 10.0, positive))
    t.done()
    return g


# -- [controller], [l1], [pid], [protocol] -------------------------------------------------
@dataclass(frozen=True)
class Control:
    motion: str
    gains: str  # "paper" or "lqr"
    l1: L1Params
    pid: PIDGains
    dob: DOBParams


def _pair(t: Table, key: str, default: tuple[float, float], check=positive) -> tuple[float, float]:
    """A per-channel pair [longitudinal, yaw]; a single number means both."""
    if t.has(key) and not isinstance(t.data[key], list):
        v = t.number(key, check=check)
        return (v, v)
    return t.numbers(key, 2, default, check)


def read_control(ct: Table, lt: Table, pt: Table, dt: Table) -> Control:
    motion = ct.get("motion", str, "l1", one_of(CONTROLLERS))
    gains = ct.get("gains", str, "paper", one_of(("paper", "lqr")))
    ct.done()
    ld = L1Params()
    sigma_max = lt.number("sigma_max", None, positive)
    l1 = L1Params(
        gamma=_pair(lt, "gamma", ld.gamma, non_negative),
        theta_max=lt.number("theta_max", ld.theta_max, positive),
        k=_pair(lt, "k", ld.k),
        w_bounds=lt.numbers("w_bounds", 2, ld.w_bounds, positive),
        sigma_max=sigma_max,
        eps=lt.number("eps", ld.eps, positive),
        adapt_w=lt.get("adapt_w", bool, ld.adapt_w),
    )
    if not l1.w_bounds[0] < 1.0 < l1.w_bounds[1]:
        raise lt.fail("w_bounds", f"must bracket 1, got {list(l1.w_bounds)}")
    lt.done()
    pd = PIDGains()
    pid = PIDGains(
        kp=pt.numbers("kp", 2, pd.kp, non_negative),
        ki=pt.numbers("ki", 2, pd.ki, non_negative),
        kd=pt.numbers("kd", 2, pd.kd, non_negative),
        integral_limit=pt.number("integral_limit", pd.integral_limit, positive),
    )
    pt.done()
    dd = DOBParams()
    dob = DOBParams(bandwidth=dt.numbers("bandwidth_rad_s", 2, dd.bandwidth, positive),
                    d_max=dt.number("d_max", None, positive))  # fmt: skip
    dt.done()
    return Control(motion, gains, l1, pid, dob)


def read_protocol(t: Table, graph_radius: float, period: float) -> ProtocolParams:
    d = ProtocolParams()
    safety = t.get("safety", str, d.safety, one_of(SAFETY_MODES))
    navigation = t.get("navigation", str, d.navigation, one_of(NAVIGATION_MODES))
    cbf, gap = t.table("cbf"), t.table("gap")
    if safety == "none" and cbf.data:
        raise t.fail("cbf", 'the filter\'s parameters, but safety = "none"')
    if navigation == "none" and gap.data:
        raise t.fail("gap", 'the navigator\'s parameters, but navigation = "none"')
    p = ProtocolParams(
        k_u=t.number("k_u", d.k_u, positive),
        eps=t.number("eps_m", d.eps, positive),
        k_avoid=t.number("k_avoid", d.k_avoid, non_negative),
        avoid_limit=t.number("avoid_limit", d.avoid_limit, positive),
        agent_avoid_radius=t.number("agent_avoid_radius_m", d.agent_avoid_radius, non_negative),
        v_max=t.number("v_max_m_s", d.v_max, positive),
        feedforward=t.get("feedforward", bool, d.feedforward),
        assign_margin=t.number("assign_margin", d.assign_margin, probability),
        stale_after=t.number("stale_after_s", d.stale_after, positive),
        p_window=t.number("p_window_m", d.p_window, positive),
        target_gain=t.number("target_gain", d.target_gain, in_range(0.0, 1.0)),
        graph_radius=graph_radius,
        safety=safety,
        navigation=navigation,
        safety_params=read_cbf(cbf, period),
        navigation_params=read_gap(gap),
        safety_range=t.number("safety_range_m", d.safety_range, positive),
    )
    t.done()
    return p


# -- [uncertainty] ---------------------------------------------------------------------------
def read_uncertainty(t: Table) -> Uncertainty:
    terms = []
    for th in t.tables("theta"):
        state = th.get("state", str, required=True, check=one_of(STATE_NAMES))
        terms.append(
            ThetaTerm(
                state=STATE_NAMES.index(state),
                channel=th.get("channel", int, required=True, check=one_of((0, 1))),
                amplitude=th.number("amplitude", required=True),
                omega=th.number("omega_rad_s", required=True),
                phase=th.number("phase_rad", 0.0),
            )
        )
        th.done()
    u = Uncertainty(
        w=t.numbers("w", 2, (1.0, 1.0), positive),
        theta=tuple(terms),
        noise_power=t.numbers("noise_power", 2, (0.0, 0.0), non_negative),
        noise_sample_time=t.number("noise_sample_time_s", 0.01, positive),
        delta_bias=t.numbers("delta_bias", 2, (0.0, 0.0)),
    )
    t.done()
    return u


# -- [faults] --------------------------------------------------------------------------------
_LINK_KEYS = ("loss", "delay_ms", "jitter_ms", "jitter", "duplicate", "reorder", "reorder_ms",
              "burst")  # fmt: skip
MAX_DELAY_MS = 60_000.0  # a minute: a longer delay is a lost message


def _read_link_faults(t: Table, base: LinkFaults) -> LinkFaults:
    """The link keys of ``t`` over ``base`` (keys absent keep base's value)."""
    changes = {}
    for key, attr in (("loss", "loss"), ("duplicate", "duplicate"), ("reorder", "reorder")):
        if t.has(key):
            changes[attr] = t.number(key, check=probability)
    for key, attr in (("delay_ms", "delay_s"), ("jitter_ms", "jitter_s"),
                      ("reorder_ms", "reorder_delay_s")):  # fmt: skip
        if t.has(key):
            changes[attr] = t.number(key, check=in_range(0.0, MAX_DELAY_MS)) / 1000.0
    if t.has("jitter"):
        changes["jitter"] = t.get("jitter", str, check=one_of(JITTER_KINDS))
    if t.has("burst"):
        b = t.table("burst")
        changes["burst"] = Burst(
            p_good_to_bad=b.number("p_good_to_bad", required=True, check=probability),
            p_bad_to_good=b.number("p_bad_to_good", required=True, check=probability),
            loss_in_good=b.number("loss_in_good", 0.0, probability),
            loss_in_bad=b.number("loss_in_bad", 1.0, probability),
        )
        b.done()
    for key in _LINK_KEYS:
        t.used.add(key)
    return replace(base, **changes)


def _endpoint(t: Table, key: str, n_agents: int) -> str:
    value = t.get(key, (int, str), required=True)
    if isinstance(value, str) and value != "plant":
        raise t.fail(key, f'must be an agent id or "plant", got {value!r}')
    if isinstance(value, int) and not 0 <= value < n_agents:
        raise t.fail(key, f"agent id must be in 0..{n_agents - 1}, got {value}")
    return str(value)


def _check_link(t: Table, lk: tuple[str, str]) -> None:
    if lk[0] == lk[1]:
        raise t.fail("dst", f"a link from {lk[0]} to itself")
    if lk[0] == "plant" == lk[1]:
        raise t.fail("dst", "no link from the plant to itself")


def read_faults(t: Table, n_agents: int, duration_s: float) -> FaultConfig:
    """[faults]: per-channel defaults, per-link overrides, partitions, crashes and pauses.

    ``[faults]``'s own link keys are the defaults of the channels it lists in
    ``channels`` (default ["share"]); ``[faults.sensor]``, ``[faults.command]``
    and ``[faults.share]`` override them per channel (a channel not listed
    starts perfect); ``[[faults.links]]`` override one link over its channel's
    default.
    """
    seed = t.get("seed", int, None, in_range(0, MAX_SEED))
    channels = t.get("channels", list, ["share"])
    if not all(c in CHANNELS for c in channels) or len(set(channels)) != len(channels):
        raise t.fail(
            "channels", f"must be distinct names from {', '.join(CHANNELS)}, got {channels!r}"
        )
    top = _read_link_faults(t, PERFECT)
    per_channel = {}
    for c in CHANNELS:
        base = top if c in channels else PERFECT
        if t.has(c):
            ct = t.table(c)
            per_channel[c] = _read_link_faults(ct, base)
            ct.done()
        else:
            t.used.add(c)
            per_channel[c] = base
    links = {}
    for lt in t.tables("links"):
        lk = link(_endpoint(lt, "src", n_agents), _endpoint(lt, "dst", n_agents))
        _check_link(lt, lk)
        if lk in links:
            raise lt.fail("src", f"link {link_name(lk)} given twice")
        from bus.faults import channel_of

        links[lk] = _read_link_faults(lt, per_channel[channel_of(lk)])
        lt.done()
    partitions = []
    for pt in t.tables("partitions"):
        start = pt.number("start_s", required=True, check=non_negative)
        end = pt.number("end_s", required=True)
        if not end > start:
            raise pt.fail("end_s", f"must be > start_s ({start}), got {end}")
        cut = pt.get("links", (str, list), required=True)
        pchannels = pt.get("channels", list, ["share"])
        if not all(c in CHANNELS for c in pchannels):
            raise pt.fail(
                "channels", f"must be names from {', '.join(CHANNELS)}, got {pchannels!r}"
            )
        if cut == "all":
            partitions.append(Partition(start, end, None, frozenset(pchannels)))
        elif isinstance(cut, list) and cut:
            pairs = set()
            for pair in cut:
                if not (isinstance(pair, list) and len(pair) == 2):
                    raise pt.fail(
                        "links", f'must be "all" or a list of [src, dst] pairs, got {pair!r}'
                    )
                for end_ in pair:
                    if isinstance(end_, bool) or not (end_ == "plant" or (isinstance(end_, int)
                                                                         and 0 <= end_ < n_agents)):  # fmt: skip
                        raise pt.fail(
                            "links", f'{end_!r} is not "plant" or an agent id in 0..{n_agents - 1}'
                        )
                pairs.add(link(*pair))
            partitions.append(Partition(start, end, frozenset(pairs)))
        else:
            raise pt.fail("links", f'must be "all" or a list of [src, dst] pairs, got {cut!r}')
        pt.done()
    crashes = []
    for ct in t.tables("crashes"):
        agent = ct.get("agent", int, required=True, check=in_range(0, n_agents - 1))
        at = ct.number("at_s", required=True, check=in_range(0.0, duration_s))
        down = ct.number("down_s", None, positive)
        crashes.append(Crash(agent, at, down))
        ct.done()
    pauses = []
    for pt in t.tables("pauses"):
        agent = pt.get("agent", int, required=True, check=in_range(0, n_agents - 1))
        at = pt.number("at_s", required=True, check=in_range(0.0, duration_s))
        pauses.append(Pause(agent, at, pt.number("pause_s", required=True, check=positive)))
        pt.done()
    _no_overlap(t, crashes, pauses)
    t.done()
    return FaultConfig(seed, per_channel, links, tuple(partitions), tuple(crashes), tuple(pauses))


def _no_overlap(t: Table, crashes: list[Crash], pauses: list[Pause]) -> None:
    """One process fault at a time per agent: windows must not overlap."""
    windows: dict[int, list[tuple[float, float, str]]] = {}
    for c in crashes:
        end = math.inf if c.down_s is None else c.at_s + c.down_s
        windows.setdefault(c.agent, []).append((c.at_s, end, "crash"))
    for p in pauses:
        windows.setdefault(p.agent, []).append((p.at_s, p.at_s + p.pause_s, "pause"))
    for agent, ws in windows.items():
        ws.sort()
        for (a0, a1, ka), (b0, _, kb) in zip(ws, ws[1:]):
            if b0 < a1:
                raise t.fail("crashes" if "crash" in (ka, kb) else "pauses",
                             f"agent {agent}: a {kb} at {b0:g} s overlaps a {ka} from {a0:g} s")  # fmt: skip


# -- [firmware], [bus], [runtime] ------------------------------------------------------------
@dataclass(frozen=True)
class Firmware:
    """The robot's onboard loop: what it does when no command arrives (docs/model.md)."""

    mode: str  # "hold": balance upright at zero speed; "none": no torque (it falls)
    timeout_s: float


def read_firmware(t: Table, control_period: float) -> Firmware:
    fw = Firmware(
        mode=t.get("mode", str, "hold", one_of(("hold", "none"))),
        timeout_s=t.number("timeout_s", 4 * control_period, all_of(positive, at_most(60.0))),
    )
    t.done()
    return fw


def read_bus(t: Table) -> BusConfig | None:
    """[bus]: checked here (``formation check`` sees it), built into a BusConfig."""
    if not t.data:
        return None
    t.used.update(("mode", "listen", "connect", "lease_ms", "lowlatency", "secure"))
    kw = {}
    if t.has("mode"):
        kw["mode"] = t.get("mode", str, check=one_of(MODES))
    for key in ("listen", "connect"):
        if t.has(key):
            v = t.get(key, (str, list))
            v = [v] if isinstance(v, str) else v
            if not all(isinstance(e, str) for e in v):
                raise t.fail(key, f"must be a list of endpoint strings, got {v!r}")
            kw[key] = tuple(v)
    if t.has("lease_ms"):
        kw["lease_ms"] = t.get("lease_ms", int, check=in_range(100, 600_000))
    if t.has("lowlatency"):
        kw["lowlatency"] = t.get("lowlatency", bool)
    if t.has("secure"):
        kw["secure"] = t.get("secure", bool)
    if t.has("credentials"):
        raise t.fail("credentials", "credentials are a run's own, not a scenario's: use "
                     "--credentials DIR")  # fmt: skip
    t.done()
    try:
        return BusConfig(**kw)  # secure: the credentials are added by the launcher and children
    except BusConfigError as exc:
        raise t.fail_here(str(exc)) from None


@dataclass(frozen=True)
class Runtime:
    """How the distributed runtime runs a scenario ([runtime])."""

    clock: str = "lockstep"  # or "realtime"
    deadline_s: float = 2.0  # lock-step: wait this long for a command or share, then go on
    startup_timeout_s: float = 60.0  # every process must be up by then (a loaded machine is slow)
    realtime_speed: float = 1.0  # realtime: simulated seconds per wall second
    watchdog_s: float = 30.0  # a run that makes no progress this long is ended with an account


def read_runtime(t: Table) -> Runtime:
    d = Runtime()
    rt = Runtime(
        clock=t.get("clock", str, d.clock, one_of(("lockstep", "realtime"))),
        deadline_s=t.number("deadline_s", d.deadline_s, in_range(0.001, 600.0)),
        startup_timeout_s=t.number("startup_timeout_s", d.startup_timeout_s, in_range(0.1, 3600.0)),
        realtime_speed=t.number("realtime_speed", d.realtime_speed, in_range(1e-3, 1e3)),
        watchdog_s=t.number("watchdog_s", d.watchdog_s, in_range(1.0, 86400.0)),
    )
    if rt.watchdog_s <= rt.deadline_s:
        raise t.fail("watchdog_s", f"must be longer than deadline_s ({rt.deadline_s})")
    t.done()
    return rt
