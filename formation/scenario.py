"""Scenario files (TOML): parsing, validation and the objects they build.

Every key is checked: an unknown key, a wrong type or an impossible value
raises :class:`ScenarioError` naming the file, the key and the problem, e.g.
``scenarios/x.toml: timing.control_period_s: must be > 0, got -1``.
``docs/scenario.md`` lists every key.
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents.agent import AgentConfig, ProtocolParams
from agents.design import gain
from agents.formations import SHAPES, Formation, smallest_area
from agents.graph import KINDS, adjacency
from agents.l1 import L1Params
from agents.motion import PIDGains
from bus.faults import FaultConfig, FaultConfigError
from bus.faults import from_dict as fault_from_dict
from model.robot import RobotParams, linear_model
from plant.uncertainty import ThetaTerm, Uncertainty
from plant.world import WorldConfig

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"
STATE_NAMES = ("p", "theta", "p_dot", "theta_dot", "psi", "psi_dot")
CONTROLLERS = ("l1", "pid", "lqr")


class ScenarioError(ValueError):
    """A scenario that cannot be run; the message names the file and the key."""


# -- a small typed reader ---------------------------------------------------------------
class _Table:
    """One TOML table with the keys read from it tracked, so leftovers are errors."""

    def __init__(self, data: dict, where: str, source: str):
        if not isinstance(data, dict):
            raise ScenarioError(f"{source}: {where}: must be a table, got {type(data).__name__}")
        self.data, self.where, self.source = data, where, source
        self.used: set[str] = set()

    def _key(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def fail(self, key: str, problem: str) -> ScenarioError:
        return ScenarioError(f"{self.source}: {self._key(key)}: {problem}")

    def get(self, key: str, kind: type | tuple, default: Any = None, check=None, required=False):
        self.used.add(key)
        if key not in self.data:
            if required:
                raise self.fail(key, "missing")
            return default
        value = self.data[key]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if float in kinds and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if isinstance(value, bool) and bool not in kinds:
            raise self.fail(key, f"expected {_names(kinds)}, got a boolean")
        if not isinstance(value, kinds):
            raise self.fail(key, f"expected {_names(kinds)}, got {type(value).__name__} {value!r}")
        if check is not None:
            problem = check(value)
            if problem:
                raise self.fail(key, f"{problem}, got {value!r}")
        return value

    def numbers(self, key: str, length: int | None, default=None, check=None, required=False):
        """A list of numbers (optionally of fixed length)."""
        value = self.get(key, list, default, required=required)
        if value is None or value is default:
            return default
        if length is not None and len(value) != length:
            raise self.fail(key, f"expected {length} numbers, got {len(value)}")
        out = []
        for v in value:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise self.fail(key, f"expected numbers, got {v!r}")
            out.append(float(v))
        if not np.all(np.isfinite(out)):
            raise self.fail(key, "must be finite")
        if check is not None:
            for v in out:
                problem = check(v)
                if problem:
                    raise self.fail(key, f"{problem}, got {v!r}")
        return out

    def table(self, key: str) -> _Table:
        self.used.add(key)
        return _Table(self.data.get(key, {}), self._key(key), self.source)

    def tables(self, key: str) -> list[_Table]:
        self.used.add(key)
        value = self.data.get(key, [])
        if not isinstance(value, list):
            raise self.fail(key, "expected an array of tables ([[...]])")
        return [_Table(v, f"{self._key(key)}[{i}]", self.source) for i, v in enumerate(value)]

    def done(self) -> None:
        extra = sorted(set(self.data) - self.used)
        if extra:
            raise self.fail(extra[0], f"unknown key (known: {', '.join(sorted(self.used))})")


def _names(kinds: tuple) -> str:
    names = {int: "an integer", float: "a number", str: "a string", bool: "a boolean"}
    names.update({list: "a list", dict: "a table"})
    return " or ".join(names.get(k, k.__name__) for k in kinds)


def positive(v) -> str | None:
    return None if v > 0 else "must be > 0"


def non_negative(v) -> str | None:
    return None if v >= 0 else "must be >= 0"


def probability(v) -> str | None:
    return None if 0 <= v <= 1 else "must be in [0, 1]"


def one_of(options) -> Callable:
    return lambda v: None if v in options else f"must be one of {', '.join(map(str, options))}"


# -- the scenario -------------------------------------------------------------------------
@dataclass(frozen=True)
class Runtime:
    """How the distributed runtime runs a scenario ([runtime])."""

    clock: str = "lockstep"  # or "realtime"
    deadline_s: float = 2.0  # lock-step: wait this long for a command or share, then go on
    startup_timeout_s: float = 20.0  # every process must be up by then
    realtime_speed: float = 1.0  # realtime: simulated seconds per wall second


@dataclass
class Scenario:
    """Everything a run needs, validated."""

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
    bus: dict = field(default_factory=dict)
    runtime: Runtime = field(default_factory=lambda: Runtime())
    steady_window: float = 10.0

    @property
    def control_period(self) -> float:
        return self.world.control_period

    @property
    def ticks(self) -> int:
        return int(round(self.duration / self.control_period))

    @property
    def n_agents(self) -> int:
        return self.world.n_robots

    def with_controller(self, controller: str) -> Scenario:
        """The same scenario run by another motion controller."""
        from dataclasses import replace

        if controller not in CONTROLLERS:
            raise ScenarioError(
                f"unknown controller {controller!r} (expected {', '.join(CONTROLLERS)})"
            )
        return replace(
            self,
            controller=controller,
            agents=[replace(a, controller=controller) for a in self.agents],
        )


def resolve(path: str | Path | None) -> Path:
    """A scenario path, or a name from scenarios/ ("paper" -> scenarios/paper.toml)."""
    if path is None:
        return SCENARIO_DIR / "paper.toml"
    p = Path(path)
    if p.exists():
        return p
    named = SCENARIO_DIR / f"{path}.toml"
    if named.exists():
        return named
    raise ScenarioError(f"{path}: no such scenario file (nor scenarios/{path}.toml)")


def load(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> Scenario:
    """Read and validate a scenario file, with ``overrides`` applied first.

    ``overrides`` maps dotted keys to values, e.g. ``{"controller.motion": "pid",
    "faults.loss": 0.1}``: each is set in the file's tables before validation, so a
    wrong key or value is reported like one written in the file.
    """
    p = resolve(path)
    source = str(p)
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    for key, value in (overrides or {}).items():
        set_dotted(data, key, value, source)
    return parse(data, source)


def set_dotted(data: dict, key: str, value: Any, source: str = "<scenario>") -> None:
    """Set ``data["a"]["b"] = value`` for ``key = "a.b"``, creating tables on the way."""
    parts = key.split(".")
    if not all(parts):
        raise ScenarioError(f"{source}: override {key!r}: not a dotted key")
    table = data
    for i, part in enumerate(parts[:-1]):
        table = table.setdefault(part, {})
        if not isinstance(table, dict):
            where = ".".join(parts[: i + 1])
            raise ScenarioError(f"{source}: override {key!r}: {where} is not a table")
    table[parts[-1]] = value


def parse(data: dict, source: str = "<scenario>") -> Scenario:
    top = _Table(data, "", source)

    sc = top.table("scenario")
    name = sc.get("name", str, Path(source).stem)
    duration = sc.get("duration_s", float, 90.0, positive)
    seed = sc.get("seed", int, 0, non_negative)
    steady = sc.get("steady_window_s", float, 10.0, positive)
    angle_unit = sc.get("angle_unit", str, "deg", one_of(("deg", "rad")))
    sc.done()
    to_rad = np.pi / 180 if angle_unit == "deg" else 1.0

    tm = top.table("timing")
    control_period = tm.get("control_period_s", float, 0.005, positive)
    physics_dt = tm.get("physics_dt_s", float, 0.001, positive)
    formation_period = tm.get("formation_period_s", float, 0.05, positive)
    tm.done()
    substeps = control_period / physics_dt
    if abs(substeps - round(substeps)) > 1e-9:
        raise ScenarioError(
            f"{source}: timing.physics_dt_s: must divide control_period_s "
            f"({control_period}), got {physics_dt}"
        )
    every = formation_period / control_period
    if abs(every - round(every)) > 1e-9:
        raise ScenarioError(
            f"{source}: timing.formation_period_s: must be a multiple of control_period_s "
            f"({control_period}), got {formation_period}"
        )
    if duration < control_period:
        raise ScenarioError(f"{source}: scenario.duration_s: shorter than one control period")

    rb = top.table("robot")
    pdefaults = RobotParams()
    params = RobotParams(
        **{
            k: rb.get(k, float, getattr(pdefaults, k), positive)
            for k in ("M", "R", "L", "J_psi", "m", "J_phi", "J_P", "D", "g")
        }
    )
    model = rb.get("model", str, "linear", one_of(("linear", "nonlinear")))
    fall_angle = rb.get("fall_angle_deg", float, 35.0, positive) * np.pi / 180
    default_radius = rb.get("radius_m", float, 0.5, positive)
    default_detection = rb.get("detection_radius_m", float, 3.5, positive)
    rb.done()

    robots = top.tables("robots")
    if not robots:
        raise ScenarioError(f"{source}: robots: at least one [[robots]] entry is needed")
    states, positions, radii, detection = [], [], [], []
    for r in robots:
        s = r.numbers("initial_state", 6, required=True)
        s = np.array(s)
        s[[4, 5]] *= to_rad
        s[[1, 3]] *= to_rad
        states.append(s)
        pos = r.numbers("position", 2)
        positions.append(pos if pos is not None else [s[0] * np.cos(s[4]), s[0] * np.sin(s[4])])
        radii.append(r.get("radius_m", float, default_radius, positive))
        detection.append(r.get("detection_radius_m", float, default_detection, positive))
        r.done()
    n = len(robots)

    tg = top.table("target")
    start = np.array(tg.numbers("start", 2, [0.0, 0.0]))
    speed = tg.get("speed_m_s", float, 1.0, non_negative)
    heading = tg.get("heading", float, 45.0 if angle_unit == "deg" else np.pi / 4) * to_rad
    tg.done()
    velocity = speed * np.array([np.cos(heading), np.sin(heading)])

    obstacles = []
    for o in top.tables("obstacles"):
        xy = o.numbers("center", 2, required=True)
        obstacles.append([*xy, o.get("radius_m", float, required=True, check=positive)])
        o.done()
    obstacles = np.array(obstacles, dtype=float).reshape(-1, 3)

    ft = top.table("formations")
    formations: list[Formation] = []
    for fname in ft.data:
        f = ft.table(fname)
        formations.append(
            Formation(
                fname,
                f.get("shape", str, required=True, check=one_of(tuple(SHAPES))),
                f.get("spacing_m", float, required=True, check=positive),
                f.get(
                    "apex_angle_deg",
                    float,
                    120.0,
                    lambda v: None if 0 < v < 180 else "must be in (0, 180)",
                ),
            )
        )
        f.done()
    if not formations:
        formations = [Formation("triangle", "wedge", 4.0, 120.0), Formation("line", "line", 3.0)]
    names = [f.name for f in formations]

    sw = top.table("switching")
    ref_name = sw.get("reference", str, names[0], one_of(names))
    avoid_name = sw.get("avoid", str, "smallest", one_of((*names, "smallest")))
    hold = sw.get("hold_s", float, 3.0, non_negative)
    sw.done()
    ref_idx = names.index(ref_name)
    avoid_idx = (
        smallest_area(formations, n) if avoid_name == "smallest" else names.index(avoid_name)
    )

    gr = top.table("graph")
    graph_kind = gr.get("kind", str, "complete", one_of(KINDS))
    graph_radius = gr.get("radius_m", float, 10.0, positive)
    gr.done()
    A_graph = adjacency(graph_kind, n)

    ct = top.table("controller")
    controller = ct.get("motion", str, "l1", one_of(CONTROLLERS))
    gains_name = ct.get("gains", str, "paper", one_of(("paper", "lqr")))
    ct.done()

    lt = top.table("l1")
    ld = L1Params()
    l1 = L1Params(
        gamma=lt.get("gamma", float, ld.gamma, positive),
        theta_max=lt.get("theta_max", float, ld.theta_max, positive),
        k=tuple(lt.numbers("k", 2, list(ld.k), positive)),
        w_bounds=tuple(lt.numbers("w_bounds", 2, list(ld.w_bounds), positive)),
        sigma_max=lt.get("sigma_max", float, ld.sigma_max, positive),
        eps=lt.get("eps", float, ld.eps, positive),
    )
    lt.done()
    if not l1.w_bounds[0] < 1.0 < l1.w_bounds[1]:
        raise ScenarioError(f"{source}: l1.w_bounds: must bracket 1, got {list(l1.w_bounds)}")

    pt = top.table("pid")
    from agents.pid_tuning import TUNED

    pid = PIDGains(
        kp=tuple(pt.numbers("kp", 2, list(TUNED.kp), non_negative)),
        ki=tuple(pt.numbers("ki", 2, list(TUNED.ki), non_negative)),
        kd=tuple(pt.numbers("kd", 2, list(TUNED.kd), non_negative)),
    )
    pt.done()

    pr = top.table("protocol")
    pd = ProtocolParams()
    protocol = ProtocolParams(
        k_u=pr.get("k_u", float, pd.k_u, positive),
        eps=pr.get("eps_m", float, pd.eps, positive),
        k_avoid=pr.get("k_avoid", float, pd.k_avoid, non_negative),
        avoid_limit=pr.get("avoid_limit", float, pd.avoid_limit, positive),
        agent_avoid_radius=pr.get(
            "agent_avoid_radius_m", float, pd.agent_avoid_radius, non_negative
        ),
        v_max=pr.get("v_max_m_s", float, pd.v_max, positive),
        feedforward=pr.get("feedforward", bool, pd.feedforward),
        assign_margin=pr.get("assign_margin", float, pd.assign_margin, probability),
        stale_after=pr.get("stale_after_s", float, pd.stale_after, positive),
        p_window=pr.get("p_window_m", float, pd.p_window, positive),
        graph_radius=graph_radius,
    )
    pr.done()

    un = top.table("uncertainty")
    theta_terms = []
    for th in un.tables("theta"):
        state = th.get("state", str, required=True, check=one_of(STATE_NAMES))
        theta_terms.append(
            ThetaTerm(
                state=STATE_NAMES.index(state),
                channel=th.get("channel", int, required=True, check=one_of((0, 1))),
                amplitude=th.get("amplitude", float, required=True),
                omega=th.get("omega_rad_s", float, required=True),
                phase=th.get("phase_rad", float, 0.0),
            )
        )
        th.done()
    uncertainty = Uncertainty(
        w=tuple(un.numbers("w", 2, [1.0, 1.0], positive)),
        theta=tuple(theta_terms),
        noise_power=tuple(un.numbers("noise_power", 2, [0.0, 0.0], non_negative)),
        noise_sample_time=un.get("noise_sample_time_s", float, 0.01, positive),
        delta_bias=tuple(un.numbers("delta_bias", 2, [0.0, 0.0])),
    )
    un.done()

    faults = top.get("faults", dict, {})
    try:
        fault_config = fault_from_dict(faults, "faults")
    except FaultConfigError as exc:
        raise ScenarioError(f"{source}: {exc}") from None
    bus = top.get("bus", dict, {})
    rt = top.table("runtime")
    rd = Runtime()
    runtime = Runtime(
        clock=rt.get("clock", str, rd.clock, one_of(("lockstep", "realtime"))),
        deadline_s=rt.get("deadline_s", float, rd.deadline_s, positive),
        startup_timeout_s=rt.get("startup_timeout_s", float, rd.startup_timeout_s, positive),
        realtime_speed=rt.get("realtime_speed", float, rd.realtime_speed, positive),
    )
    rt.done()
    top.done()

    A, B = linear_model(params)
    K = gain(gains_name, A, B)
    world = WorldConfig(
        initial_states=np.array(states),
        initial_positions=np.array(positions, dtype=float),
        robot_radii=np.array(radii),
        detection_radii=np.array(detection),
        obstacles=obstacles,
        params=params,
        uncertainty=uncertainty,
        model=model,
        control_period=control_period,
        physics_dt=physics_dt,
        fall_angle=fall_angle,
        detect_every=int(round(every)),
    )
    agents = [
        AgentConfig(
            agent_id=i,
            n_agents=n,
            adjacency_row=A_graph[i].copy(),
            graph=graph_kind,
            formations=tuple(formations),
            reference_formation=ref_idx,
            avoid_formation=avoid_idx,
            switch_hold=hold,
            target_start=start,
            target_velocity=velocity,
            robot_radius=radii[i],
            detection_radius=detection[i],
            controller=controller,
            A=A,
            B=B,
            K=K,
            control_period=control_period,
            formation_every=int(round(every)),
            l1=l1,
            pid=pid,
            protocol=protocol,
        )
        for i in range(n)
    ]
    return Scenario(
        name=name,
        source=source,
        duration=duration,
        seed=seed,
        world=world,
        agents=agents,
        controller=controller,
        gains=gains_name,
        formation_period=formation_period,
        fault_config=fault_config,
        bus=bus,
        runtime=runtime,
        steady_window=steady,
    )
