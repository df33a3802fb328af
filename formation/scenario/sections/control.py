"""The brain's tables: [formations], [switching], [graph], [controller], [l1], [pid], [dob],
[protocol] (with the scene's [protocol.cbf] and [protocol.gap], read in
:mod:`.scene`). One reader per table group, each returning a frozen dataclass."""

from __future__ import annotations

from dataclasses import dataclass

from agents.config import ProtocolParams
from agents.dob import DOBParams
from agents.formations import AVOID_RULES, SHAPES, Formation
from agents.graph import KINDS
from agents.l1 import APPLIED, L1Params
from agents.motion import CONTROLLERS, PIDGains
from agents.passage import PASSAGES, PassageParams
from agents.protocol import REFERENCE_PULLS
from agents.safe_motion import NAVIGATION_MODES, SAFETY_MODES, TURN_PLANS
from agents.standoff import STANDOFF_MODES, StandoffParams
from formation.config import (
    Check,
    Table,
    all_of,
    at_most,
    in_range,
    non_negative,
    one_of,
    positive,
    probability,
)
from formation.scenario.sections.base import known_keys
from formation.scenario.sections.scene import read_cbf, read_gap

__all__ = ["CONTROLLERS", "Control", "Graph", "Switching"]


# -- [formations], [switching], [graph] ----------------------------------------------------
@dataclass(frozen=True)
class Switching:
    formations: tuple[Formation, ...]
    reference: int
    avoid: int | str  # a formation's index, or a rule for the team size (AVOID_RULES)
    hold_s: float


# The parameters a shape has besides spacing_m (agents/formations.py): the others' are refused.
SHAPE_KEYS: dict[str, tuple[str, ...]] = {"wedge": ("apex_angle_deg",)}


def _only_for_its_shape(f: Table, shape: str) -> None:
    """A shape's own parameter on another shape would do nothing: refused."""
    for owner, keys in SHAPE_KEYS.items():
        for key in keys:
            if f.has(key) and shape != owner:
                raise f.fail(key, f'only for a "{owner}"; this formation is a "{shape}"')


def read_formations(ft: Table, sw: Table) -> Switching:
    formations = []
    for name in ft.data:
        if name in AVOID_RULES:  # [switching] avoid = "auto" must not mean two things
            raise ft.fail(name, f"is a rule of [switching] avoid ({', '.join(AVOID_RULES)}); "
                                "give the formation another name")  # fmt: skip
        f = known_keys(ft.table(name), ("shape", "spacing_m", *SHAPE_KEYS["wedge"]))
        shape = f.get("shape", str, required=True, check=one_of(tuple(SHAPES)))
        _only_for_its_shape(f, shape)
        formations.append(
            Formation(
                name,
                shape,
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
    avoid = sw.get("avoid", str, "auto", one_of((*names, *AVOID_RULES)))
    hold = sw.number("hold_s", 3.0, non_negative)
    sw.done()
    return Switching(tuple(formations), names.index(ref),
                     avoid if avoid in AVOID_RULES else names.index(avoid), hold)  # fmt: skip


@dataclass(frozen=True)
class Graph:
    kind: str
    radius_m: float  # communication range of a "distance" graph


def read_graph(t: Table) -> Graph:
    g = Graph(t.get("kind", str, "complete", one_of(KINDS)), t.number("radius_m", 10.0, positive))
    t.done()
    if t.has("radius_m") and g.kind != "distance":  # a fixed graph: the range is never used
        raise t.fail("radius_m", f'the communication range of a "distance" graph, but kind = '
                     f'"{g.kind}": a fixed graph\'s links do not depend on range')  # fmt: skip
    return g


# -- [controller], [l1], [pid], [protocol] -------------------------------------------------
BLIND_HOLD_S = 0.2  # s: [controller] blind_hold_s, the brain's sensor timeout (docs/model.md)


@dataclass(frozen=True)
class Control:
    motion: str
    gains: str  # "paper" or "lqr"
    l1: L1Params
    pid: PIDGains
    dob: DOBParams
    blind_hold_s: float | None = BLIND_HOLD_S  # None: never hand a blind robot to its firmware


def _seconds_or_none(v: float | str) -> str | None:
    if isinstance(v, str):
        return None if v == "none" else 'must be a number of seconds or "none"'
    return positive(v)


def _pair(
    t: Table, key: str, default: tuple[float, float], check: Check = positive
) -> tuple[float, float]:
    """A per-channel pair [longitudinal, yaw]; a single number means both."""
    if t.has(key) and not isinstance(t.data[key], list):
        v = t.number(key, check=check)
        return (v, v)
    return t.pair(key, default, check)


def read_control(ct: Table, lt: Table, pt: Table, dt: Table) -> Control:
    motion = ct.get("motion", str, "l1", one_of(CONTROLLERS))
    gains = ct.get("gains", str, "paper", one_of(("paper", "lqr")))
    blind = ct.get("blind_hold_s", (float, str), BLIND_HOLD_S, _seconds_or_none)
    ct.done()
    ld = L1Params()
    sigma_max = lt.number("sigma_max", None, positive)
    l1 = L1Params(
        gamma=_pair(lt, "gamma", ld.gamma, non_negative),
        theta_max=lt.number("theta_max", ld.theta_max, positive),
        k=_pair(lt, "k", ld.k),
        w_bounds=lt.pair("w_bounds", ld.w_bounds, positive),
        sigma_max=sigma_max,
        eps=lt.number("eps", ld.eps, positive),
        adapt_w=lt.get("adapt_w", bool, ld.adapt_w),
        applied=lt.get("applied", str, ld.applied, one_of(APPLIED)),
        lag_margin_s=lt.number("lag_margin_s", ld.lag_margin_s, non_negative),
    )
    if l1.applied != "auto" and lt.has("lag_margin_s"):
        raise lt.fail("lag_margin_s", f'only "auto" reads it, but applied = "{l1.applied}"')
    if not l1.w_bounds[0] < 1.0 < l1.w_bounds[1]:
        raise lt.fail("w_bounds", f"must bracket 1, got {list(l1.w_bounds)}")
    lt.done()
    pd = PIDGains()
    pid = PIDGains(
        kp=pt.pair("kp", pd.kp, non_negative),
        ki=pt.pair("ki", pd.ki, non_negative),
        kd=pt.pair("kd", pd.kd, non_negative),
        integral_limit=pt.number("integral_limit", pd.integral_limit, positive),
    )
    pt.done()
    dd = DOBParams()
    dob = DOBParams(bandwidth=dt.pair("bandwidth_rad_s", dd.bandwidth, positive),
                    d_max=dt.number("d_max", None, positive),
                    lag_margin_s=dt.number("lag_margin_s", dd.lag_margin_s, non_negative))  # fmt: skip
    dt.done()
    return Control(motion, gains, l1, pid, dob, None if blind == "none" else blind)


def read_protocol(t: Table, graph_radius: float, period: float) -> ProtocolParams:
    d = ProtocolParams()
    safety = t.get("safety", str, d.safety, one_of(SAFETY_MODES))
    navigation = t.get("navigation", str, d.navigation, one_of(NAVIGATION_MODES))
    cbf, gap, trail = t.table("cbf"), t.table("gap"), t.table("trail")
    passage = t.get("passage", str, d.passage, one_of(PASSAGES))
    if passage == "none" and trail.data:
        raise t.fail("trail", 'the trail follower\'s parameters, but passage = "none"')
    if safety == "none" and cbf.data:
        raise t.fail("cbf", 'the filter\'s parameters, but safety = "none"')
    if safety == "none" and t.data.get("turn_plan", "none") != "none":
        raise t.fail("turn_plan", 'plans turns against the filter\'s barriers, but safety = "none"')
    if navigation == "none" and gap.data:
        raise t.fail("gap", 'the navigator\'s parameters, but navigation = "none"')
    standoff, standoff_table = (
        t.get("standoff", str, d.standoff, one_of(STANDOFF_MODES)),
        t.table("give_way"),
    )
    if standoff == "none" and standoff_table.data:
        raise t.fail("give_way", 'the give-way rule\'s parameters, but standoff = "none"')
    reference_pull = t.get("reference_pull", str, d.reference_pull, one_of(REFERENCE_PULLS))
    if safety == "none" and reference_pull != "window":
        raise t.fail(
            "reference_pull", 'holds the pull to the filter\'s speeds, but safety = "none"'
        )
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
        p_window_reform=t.number("p_window_reform_m", d.p_window_reform, positive),
        p_window_turn=t.number("p_window_turn_m", d.p_window_turn, positive),
        target_gain=t.number("target_gain", d.target_gain, in_range(0.0, 1.0)),
        graph_radius=graph_radius,
        safety=safety,
        navigation=navigation,
        safety_params=read_cbf(cbf, period),
        navigation_params=read_gap(gap),
        safety_range=t.number("safety_range_m", d.safety_range, positive),
        turn_plan=t.get("turn_plan", str, d.turn_plan, one_of(TURN_PLANS)),
        passage=passage,
        passage_params=read_trail(trail),
        standoff=standoff,
        standoff_params=read_standoff(standoff_table),
        reference_pull=reference_pull,
    )
    t.done()
    return p


def read_trail(t: Table) -> PassageParams:
    """[protocol.trail]: the trail follower of ``passage = "trail"`` (agents/passage.py)."""
    d = PassageParams()
    p = PassageParams(
        lookahead=t.number("lookahead_m", d.lookahead, all_of(positive, at_most(100.0))),
        gap_gain=t.number("gap_gain", d.gap_gain, in_range(0.0, 100.0)),
        catch_up=t.number("catch_up_m_s", d.catch_up, in_range(0.0, 10.0)),
        max_offset=t.number("max_offset_m", d.max_offset, all_of(positive, at_most(1e3))),
        keep_s=t.number("keep_s", d.keep_s, all_of(positive, at_most(1e4))),
    )
    t.done()
    return p


def read_standoff(t: Table) -> StandoffParams:
    """[protocol.give_way]: the give-way rule of two robots stopped face to face
    (agents/standoff.py)."""
    d = StandoffParams()
    p = StandoffParams(
        range_m=t.number("range_m", d.range_m, all_of(positive, at_most(10.0))),
        speed=t.number("speed_m_s", d.speed, all_of(positive, at_most(10.0))),
        hold_s=t.number("hold_s", d.hold_s, all_of(positive, at_most(600.0))),
        give_way_s=t.number("give_way_s", d.give_way_s, all_of(positive, at_most(600.0))),
        give_way_speed=t.number(
            "give_way_speed_m_s", d.give_way_speed, all_of(positive, at_most(10.0))
        ),  # fmt: skip
    )
    t.done()
    return p
