"""What ``formation check`` (and ``formation run``) warns about in a scenario that loads: legal,
but probably not what its author meant. Each warning is one line; none refuses the file.

* a formation whose slots are closer than two robots plus the safety filter's margin: the
  robots cannot hold it, and the run ends with a steady formation error;
* a robot that starts tilted at or past the fall angle: it falls at the first step;
* a share delay (and jitter) below one formation period, with no other share fault: shares
  are read once a period, on protocol ticks, so it changes nothing;
* a sensor delay beyond the brain's sensor timeout (``controller.blind_hold_s``): the brains
  hold their robots (the firmware balances them) instead of driving them;
* a run that ends less than 15 s after the target's path leaves the last obstacle or wall
  behind: the team cannot be seen re-forming after it (issue 9's check), and a team the
  target waits for leaves later still.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from bus.faults import LinkFaults, Partition, channel_of

if TYPE_CHECKING:
    from agents.formations import Formation
    from formation.scenario.build import Scenario


def scenario_warnings(sc: Scenario) -> list[str]:
    """Every warning below, in a fixed order (formations, starts, faults)."""
    return (formation_warnings(sc) + tilt_warnings(sc) + share_delay_warnings(sc)
            + tick_delay_warnings(sc) + blind_delay_warnings(sc) + unused_key_warnings(sc)
            + duration_warnings(sc))  # fmt: skip


# -- formations ------------------------------------------------------------------------------
def team_sizes(sc: Scenario) -> list[int]:
    """The team sizes a formation is laid out for: the team, and each size it shrinks to
    while robots that crash or pause are out of it (agents lay a formation out for the
    robots they hear, agents/agent.py ``_formation_points``)."""
    n = sc.n_agents
    faults = sc.fault_config
    down = len({c.agent for c in faults.crashes} | {p.agent for p in faults.pauses})
    return list(range(n, max(n - down, 2) - 1, -1))


def closest_slots(f: Formation, n: int) -> tuple[float, int, int]:
    """The distance between the two closest slots of ``f`` for ``n`` robots, and which."""
    pts = f.points(n)
    d = np.hypot(*(pts[:, None, :] - pts[None, :, :]).transpose(2, 0, 1))
    d[np.diag_indices(n)] = math.inf
    i, j = np.unravel_index(int(np.argmin(d)), d.shape)
    return float(d[i, j]), int(min(i, j)), int(max(i, j))


def _needed_gap(sc: Scenario) -> tuple[float, str]:
    """The least distance two slots need for two robots to hold them, and how it is made up
    (to say so): the two largest radii (any robot may be assigned any slot) plus the
    filter's robot margin, which the CBF filter keeps between robots (agents/safety.py);
    and the reach of u3 between robots (eq. 7-8: R of protocol.agent_avoid_radius_m plus
    the other's radius), which pushes robots apart inside it. Measured (a grid, 25 s): a
    steady error of 0.70 m with slots 1.9 m apart, 0.09 m at 2.0 m (u3's reach)."""
    radii = sorted((float(r) for r in sc.world.robot_radii), reverse=True)
    width = radii[0] + radii[1]
    protocol = sc.agents[0].protocol
    reach = protocol.agent_avoid_radius + radii[0]
    said_reach = (f"the reach of u3 between robots (eq. 7-8: protocol.agent_avoid_radius_m "
                  f"{protocol.agent_avoid_radius:g} m plus a robot's radius {radii[0]:g} m)")  # fmt: skip
    if protocol.safety == "none":
        side = width, f"two robots side by side ({width:g} m)"
    else:
        margin = protocol.safety_params.robot_margin
        side = width + margin, (f"two robots side by side ({width:g} m) plus the filter's "
                                f"robot margin (protocol.cbf.robot_margin_m = {margin:g} m)")  # fmt: skip
    return max(side, (reach, said_reach))


def formation_warnings(sc: Scenario) -> list[str]:
    """Formations the team cannot hold: two slots closer than :func:`_needed_gap`. The
    safety filter keeps the robots that far apart, so they settle off their slots (a grid
    0.5 m apart for robots of radius 0.5 m: a steady error of 1.56 m)."""
    if sc.n_agents < 2:
        return []
    need, why = _needed_gap(sc)
    out = []
    for f in sc.agents[0].formations:
        for n in team_sizes(sc):
            d, i, j = closest_slots(f, n)
            if d < need - 1e-9:
                out.append(f"formations.{f.name} ({f.shape}, spacing_m = {f.spacing:g}): slots "
                           f"{i} and {j} are {d:.2f} m apart for a team of {n}, less than {why}:"
                           f" {need:.2f} m; the robots cannot hold it (a steady formation error)")  # fmt: skip
                break
    return out


# -- starts ----------------------------------------------------------------------------------
def tilt_warnings(sc: Scenario) -> list[str]:
    """Robots that start tilted at or past the plant's fall angle (``robot.fall_angle_deg``):
    the plant marks a robot fallen once |theta| passes it (plant/world.py ``_check_falls``),
    so it falls at the first step and takes no part in the run."""
    fall = sc.world.fall_angle
    out = []
    for i, state in enumerate(sc.world.initial_states):
        theta = float(state[1])
        if abs(theta) >= fall - 1e-12:
            out.append(f"robot {i} starts tilted {math.degrees(theta):.3g} deg (initial_state "
                       f"theta), at or past the fall angle {math.degrees(fall):.3g} deg "
                       "(robot.fall_angle_deg): it falls at once")  # fmt: skip
    return out


# -- faults ----------------------------------------------------------------------------------
def _other_share_fault(f: LinkFaults) -> bool:
    """A share fault besides delay and jitter: it acts, so a short delay may matter with it."""
    return f.loss > 0 or f.burst is not None or f.duplicate > 0 or f.reorder > 0


def _longest_delay(f: LinkFaults) -> float:
    """The longest delay ``f`` can give a message: a normal jitter has no bound."""
    if f.jitter_s > 0 and f.jitter == "normal":
        return math.inf
    return f.delay_s + f.jitter_s


def _cuts_shares(p: Partition) -> bool:
    """Whether partition ``p`` cuts share links (all of them, or listed ones)."""
    if p.links is None:
        return "share" in p.channels
    return any(channel_of(lk) == "share" for lk in p.links)


def share_delay_warnings(sc: Scenario) -> list[str]:
    """A share delay (+ jitter) > 0 but below one formation period, with no other share
    fault: a robot reads its neighbours' shares only on protocol ticks, once a period
    (bus/delivery.py), and a share sent on one is due before the next however it is
    delayed, so the run is the fault-free one. Said once, for the whole channel."""
    fc = sc.fault_config
    share = [fc.channels.get("share", LinkFaults())]
    share += [f for lk, f in fc.links.items() if channel_of(lk) == "share"]
    cut = any(map(_cuts_shares, fc.partitions))
    longest = max(_longest_delay(f) for f in share)
    if cut or any(map(_other_share_fault, share)) or not 0 < longest < sc.formation_period:
        return []
    return [f"share delay {longest * 1000:g} ms (delay_ms + jitter_ms, at most) is below one "
            f"formation period (timing.formation_period_s = {sc.formation_period * 1000:g} ms): "
            "shares are read once a period, so it changes nothing (docs/scenario.md)"]  # fmt: skip


def _channel_faults(sc: Scenario, channels: tuple[str, ...]) -> list[tuple[str, LinkFaults]]:
    """(where, faults) of each of ``channels``' defaults, then of each link of them that has
    its own ("src->dst"), in a fixed order."""
    fc = sc.fault_config
    out = [(name, fc.channels.get(name, LinkFaults())) for name in channels]
    out += [(f"{lk[0]}->{lk[1]}", f) for lk, f in sorted(fc.links.items(), key=str)
            if channel_of(lk) in channels]  # fmt: skip
    return out


def tick_delay_warnings(sc: Scenario) -> list[str]:
    """A fixed sensor or command delay (no jitter) that is not a whole number of control
    periods: the message is delivered at the first control tick at or after its delay
    (bus/delivery.py), so it acts as the next multiple of the period, and every delay
    between two multiples gives the same run (a sweep of 1-5 ms delays: five copies of one
    run). Said once per channel, or per link where a link has its own."""
    period = sc.control_period
    out = []
    for where, f in _channel_faults(sc, ("sensor", "command")):
        ticks = f.delay_s / period
        if f.delay_s > 0 and f.jitter_s == 0 and abs(ticks - round(ticks)) > 1e-9:
            acts = math.ceil(ticks - 1e-9) * period
            out.append(f"{where} delay {f.delay_s * 1000:g} ms is delivered at the first control "
                       f"tick at or after it: it acts as {acts * 1000:g} ms (control periods of "
                       f"timing.control_period_s = {period * 1000:g} ms: every delay in "
                       f"({(acts - period) * 1000:g}, {acts * 1000:g}] ms gives the same run)")  # fmt: skip
    return out


def blind_delay_warnings(sc: Scenario) -> list[str]:
    """A sensor delay that makes readings older than ``controller.blind_hold_s`` when they
    arrive (at the first control tick at or after the delay): the brain holds its robot on
    such a reading (agents/estimate.py), for the whole run when the fixed delay does it."""
    blind, period = sc.agents[0].blind_hold, sc.control_period
    if blind is None:
        return []
    limit = f"controller.blind_hold_s = {blind * period * 1000:g} ms"
    out = []
    for where, f in _channel_faults(sc, ("sensor",)):
        if math.ceil(f.delay_s / period - 1e-9) > blind:
            out.append(f"{where} delay {f.delay_s * 1000:g} ms: every reading arrives older than "
                       f"{limit}, so the brains hold their robots (the firmware balances "
                       "them) for the whole run instead of driving them")  # fmt: skip
        elif math.ceil(_longest_delay(f) / period - 1e-9) > blind:
            out.append(f"{where} delay {f.delay_s * 1000:g} ms with jitter "
                       f"{f.jitter_s * 1000:g} ms ({f.jitter}): a reading older than {limit} "
                       "makes its brain hold its robot until a more recent one arrives")  # fmt: skip
    return out


def unused_key_warnings(sc: Scenario) -> list[str]:
    """Keys the run as set up does not read, where the same file is right for another set-up
    (said, not refused: ``--clock`` chooses the clock of a file written for the other one,
    and a sweep may vary ``l1.adapt_w`` under a fixed ``l1.w_bounds``): the other clock's
    key, w_hat's bounds while it is not adapted, and a PID whose reference model cannot run
    (the sampled LQR loop unstable at this control period: agents.motion.PIDController)."""
    from agents.motion import reference_model_stable

    out = []
    runtime = sc.data.get("runtime", {})
    if sc.runtime.clock == "lockstep" and "realtime_speed" in runtime:
        out.append('runtime.realtime_speed: not used, only clock = "realtime" is paced '
                   '(the clock is "lockstep")')  # fmt: skip
    if sc.runtime.clock == "realtime" and "deadline_s" in runtime:
        out.append('runtime.deadline_s: not used, only clock = "lockstep" waits for commands '
                   'and shares (the clock is "realtime")')  # fmt: skip
    motion = sc.agents[0].motion
    if "w_bounds" in sc.data.get("l1", {}) and not motion.l1.adapt_w:
        out.append(
            "l1.w_bounds: not used, w is adapted only with l1.adapt_w = true (w_hat stays 1)"
        )
    if motion.controller == "pid" and not reference_model_stable(motion.A, motion.B, motion.K,
                                                           motion.control_period):  # fmt: skip
        out.append(f"the PID's reference model (the LQR loop sampled at timing.control_period_s "
                   f"= {motion.control_period * 1000:g} ms) is unstable: it runs as a "
                   "one-degree-of-freedom PID, e = X_ref - X (docs/model.md, PID)")  # fmt: skip
    return out


# -- the run's length ------------------------------------------------------------------------
REFORM_WINDOW_S = 15.0  # s: the team is checked back in its slots this long after (issue 9)
PATH_STEP_S = 0.1  # s between the path's points looked at


def last_in_reach(sc: Scenario) -> float | None:
    """The last time the target's path (on its own schedule: the earliest a team passes)
    has an obstacle or a wall within reach of the team: the detection radius plus the
    formations' spread (their slots' farthest from the centre) plus the obstacle's radius,
    or the wall's half thickness. None without any, or never in reach."""
    from model.segments import point_segment_distance

    w = sc.world
    if not len(w.obstacles) and not len(w.walls):
        return None
    n = sc.n_agents
    spread = 0.0
    for f in sc.agents[0].formations:
        pts = f.points(n)
        spread = max(spread, float(np.hypot(*(pts - pts.mean(axis=0)).T).max()))
    reach = float(max(w.detection_radii)) + spread
    path = sc.agents[0].target
    last = None
    for k in range(int(round(sc.duration / PATH_STEP_S)) + 1):
        t = k * PATH_STEP_S
        x, y = path.at(t)[:2]
        for (cx, cy, r), motion in zip(w.obstacles, w.obstacle_motions):
            if motion is not None:
                cx, cy = motion.at(t)[:2]
            if math.hypot(x - cx, y - cy) <= reach + r:
                last = t
        for (x1, y1, x2, y2), thick in zip(w.walls, w.wall_thickness):
            if point_segment_distance(x, y, x1, y1, x2, y2) <= reach + 0.5 * thick:
                last = t
    return last


def duration_warnings(sc: Scenario) -> list[str]:
    """A run too short to see the team re-form after the last obstacle: it ends less than
    ``REFORM_WINDOW_S`` after :func:`last_in_reach`."""
    last = last_in_reach(sc)
    if last is None or sc.duration >= last + REFORM_WINDOW_S:
        return []
    return [f"scenario.duration_s = {sc.duration:g}: the target's path has obstacles or walls "
            f"within the team's reach until t = {last:.1f} s, so the run ends "
            f"{max(sc.duration - last, 0.0):.1f} s after it, less than the "
            f"{REFORM_WINDOW_S:g} s in which the team should re-form; a team the target waits "
            f"for leaves later still"]  # fmt: skip
