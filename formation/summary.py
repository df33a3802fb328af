"""The run summary: a JSON contract (schema "formation.summary/1") and its text form."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from agents.agent import Switch
from agents.margins import design_report
from agents.navigation import NavigationParams, StallDetector
from formation import compiled
from formation.history import error_stats, team_error
from formation.inprocess import RunResult
from formation.scenario import Scenario

SCHEMA = "formation.summary/1"


def state_digest(final_states: np.ndarray) -> str:
    """sha256 of the final states as little-endian float64, row-major."""
    return hashlib.sha256(np.ascontiguousarray(final_states, dtype="<f8").tobytes()).hexdigest()


def team_switches(
    per_agent: list[list[Switch]], formation_names: list[str], reference: int
) -> list[dict]:
    """The team's formation changes: the first robot to switch leads the team.

    Every robot decides for itself (it or a neighbour detected an obstacle);
    with a connected graph they agree within a protocol tick or two, so the
    team's formation changes when the first robot's does.
    """
    events = sorted((s.t, s.from_formation, s.to_formation) for sw in per_agent for s in sw)
    current = reference
    out = []
    for t, _, to in events:
        if to != current:
            out.append(
                {"t": round(t, 9), "from": formation_names[current], "to": formation_names[to]}
            )
            current = to
    return out


def stalls(h: dict, params: NavigationParams | None = None) -> tuple[list[dict], list[int]]:
    """Stalls measured on the run's history: a robot far from its slot (> stall_error_m),
    not getting closer and hardly moving over stall_window_s (agents.navigation's
    StallDetector, the rule each agent's navigator applies to itself, here on the true
    positions and slots). Returns (every stall's start {t, robot, error_m}, the robots
    stalled at the end)."""
    params = params or NavigationParams()
    out, at_end = [], []
    t, pos, err = h["t"], h["positions"], h["errors"]
    for i in range(pos.shape[1] if pos.ndim == 3 else 0):
        det = StallDetector(i, params)
        for k in range(len(t)):
            if np.isfinite(err[k, i]):  # fallen or down: not stalled, not counted
                det.update(float(t[k]), pos[k, i], float(err[k, i]))
        out += [{"t": round(s.t, 9), "robot": i, "error_m": s.error} for s in det.stalls]
        if det.stalled:
            at_end.append(i)
    return sorted(out, key=lambda s: (s["t"], s["robot"])), at_end


def episodes(t: np.ndarray, flags: np.ndarray) -> list[dict]:
    """Per robot, the runs of samples with a non-zero flag (``flags`` (samples, n)): start
    time, robot, how long (to the first sample without it, or the last sample) and the
    largest flag in the run, in time order."""
    out = []
    for i in range(flags.shape[1] if flags.ndim == 2 else 0):
        k, f = 0, flags[:, i]
        while k < len(t):
            if not f[k]:
                k += 1
                continue
            end = k
            while end < len(t) and f[end]:
                end += 1
            stop = t[end] if end < len(t) else t[-1]
            out.append({"t": round(float(t[k]), 9), "robot": i,
                        "duration_s": round(float(stop - t[k]), 9), "worst": int(f[k:end].max())})  # fmt: skip
            k = end
    return sorted(out, key=lambda e: (e["t"], e["robot"]))


def filter_events(h: dict) -> dict:
    """When the safety filters could not keep every barrier (AgentSample.relaxed): episodes
    of relaxed robot barriers, and of obstacle barriers too (``obstacles``: a contact may
    follow); when robots said they were boxed in between others (NeighbourShare.boxed); and
    when robots gave way to one they met face to face (agents/standoff.py)."""
    t = h["t"]
    relaxed = [{"t": e["t"], "robot": e["robot"], "duration_s": e["duration_s"],
                "obstacles": e["worst"] >= 2} for e in episodes(t, h["relaxed"])]  # fmt: skip
    keys = ("t", "robot", "duration_s")
    boxed = [{k: e[k] for k in keys} for e in episodes(t, h["boxed"])]
    gave_way = [{k: e[k] for k in keys} for e in episodes(t, h["giving_way"])]
    return {"relaxed": relaxed, "boxed": boxed, "gave_way": gave_way}


def contacts(events) -> list[dict]:
    """The world's contact events (kind "collision"): time, pair, approach speed."""
    return [
        {"t": ev.t, "robot": ev.robot, "other": ev.other, "other_kind": ev.other_kind,
         "approach_speed_m_s": ev.speed, "penetration_m": max(0.0, -ev.distance)}
        for ev in events if ev.kind == "collision"
    ]  # fmt: skip


def design_section(spec) -> dict:
    """The controller design (agents.design.design_report): K, poles, L1 lambda, the
    margins of every controller, and the gains of this run's controller."""
    d = design_report(spec)
    d["pid"] = {"kp": list(spec.pid.kp), "ki": list(spec.pid.ki), "kd": list(spec.pid.kd)}
    d["l1"] = {"gamma": list(spec.l1.gamma), "k": list(spec.l1.k), "adapt_w": spec.l1.adapt_w,
               "applied": spec.l1.applied, "lag_margin_s": spec.l1.lag_margin_s}  # fmt: skip
    d["dob"] = {"bandwidth_rad_s": list(spec.dob.bandwidth), "lag_margin_s": spec.dob.lag_margin_s}
    d["wheel_torque_max_nm"] = spec.wheel_torque_max
    return d


def build(
    scenario: Scenario, result: RunResult, mode: str, seed: int, clock: str | None = None
) -> dict:
    h = result.history.arrays()
    e = team_error(h["errors"])
    stats = result.world_stats
    cfg0 = scenario.agents[0]
    names = [f.name for f in cfg0.formations]
    d = design_section(cfg0.motion)
    d["gains"] = scenario.gains
    stall_list, stalled_at_end = stalls(h, cfg0.protocol.navigation_params)
    summary = {
        "schema": SCHEMA,
        "complete": result.extra.get("complete", True),
        "scenario": scenario.name,
        "scenario_file": scenario.source,
        # what the flags and --set changed in it: file + overrides is the scenario run
        "scenario_overrides": dict(scenario.overrides),
        "controller": scenario.controller,
        "mode": mode,
        "clock": clock,
        # a realtime run is paced at this many simulated seconds per wall second
        "realtime_speed": scenario.runtime.realtime_speed if clock == "realtime" else None,
        "seed": seed,
        "agents": scenario.n_agents,
        "sim_time_s": result.sim_time,
        "ticks": result.ticks,
        "control_period_s": scenario.control_period,
        "formation_period_s": scenario.formation_period,
        "wall_time_s": result.wall_time,
        "code": run_code(result.extra.get("codes", {})),  # the sources or their mypyc build
        "real_time_factor": result.sim_time / result.wall_time if result.wall_time > 0 else None,
        "formation_error_m": error_stats(h["t"], e, scenario.steady_window),
        "steady_window_s": scenario.steady_window,  # rms_steady's window
        "min_clearance_m": _finite_or_none(stats.min_clearance),
        "min_clearance_obstacle_m": _finite_or_none(stats.min_clearance_obstacle),
        "min_clearance_robot_m": _finite_or_none(stats.min_clearance_robot),
        "collisions": stats.collisions,
        "contacts": contacts(stats.events),
        "stalls": stall_list,
        "stalled_at_end": stalled_at_end,
        "safety": cfg0.protocol.safety,
        "safety_filter": filter_events(h),
        "navigation": cfg0.protocol.navigation,
        "firmware": scenario.world.firmware.mode,  # what firmware_takeovers counts: see text()
        "fallen": stats.falls,
        # How far the team's schedule on the target's path fell behind the path's own, at
        # the end (agents/pace.py; None: the target kept time, target.pace = "fixed").
        "target_delay_s": (float(h["behind"][-1]) if len(h["behind"]) else 0.0)
        if cfg0.pace is not None
        else None,
        "formation_switches": team_switches(result.switches, names, cfg0.reference_formation),
        "switches_by_agent": [
            [{"t": s.t, "from": names[s.from_formation], "to": names[s.to_formation]} for s in sw]
            for sw in result.switches
        ],
        "events": [
            {
                "t": ev.t,
                "kind": ev.kind,
                "robot": ev.robot,
                "other": ev.other,
                "other_kind": ev.other_kind,
                "clearance_m": ev.distance,
                "approach_speed_m_s": ev.speed,
            }
            for ev in stats.events
        ],
        "design": d,
        "final_states": result.final_states.tolist(),
        "final_state_digest": state_digest(result.final_states),
    }
    summary.update(result.extra)
    summary["commands_not_applied"] = commands_not_applied(summary)  # a sweep's metric
    return summary


def run_code(codes: dict[str, str]) -> str:
    """What ran: this process's :func:`formation.compiled.status`, or, when a process of the
    run reported other code (``codes``: role -> status), ``mixed: ...`` naming them."""
    here = compiled.status()
    kind = here.split(" ", 1)[0]  # "compiled" or "python": the reason in brackets may differ
    others = {role: c for role, c in codes.items() if c.split(" ", 1)[0] != kind}
    if not others:
        return here
    return f"mixed: {here} here; " + "; ".join(f"{r}: {c}" for r, c in sorted(others.items()))


def _code_words(code: str) -> str:
    if code.startswith("mixed"):
        return ", mixed code (the sources and the compiled build: codes in summary.json)"
    return ", compiled code" if code.startswith("compiled") else ""


def commands_not_applied(summary: dict) -> int:
    """Commands the plant did not apply as sent, all agent lives together (per life:
    ``agent_lives[].overridden_commands``); the summary's own total when it has one."""
    if "commands_not_applied" in summary:
        return summary["commands_not_applied"]
    return sum(life.get("overridden_commands", 0) for life in summary.get("agent_lives", ()))


def _m(v: float | None) -> str:
    return "none" if v is None else f"{v:.3f} m"


def _finite_or_none(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


def write(summary: dict, path: str | Path) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(summary, indent=2) + "\n")


def _filter_line(events: dict | None) -> list[str]:
    """One line on the safety filters' relaxed barriers, boxed-in robots and robots that
    gave way, if any."""
    if not events or not (events["relaxed"] or events["boxed"] or events.get("gave_way")):
        return []

    def told(es: list[dict]) -> str:
        who = ", ".join(str(r) for r in sorted({e["robot"] for e in es}))
        return f"{len(es)} time(s)" + (f", robots {who}" if es else "")

    relaxed = events["relaxed"]
    on_obstacles = sum(e["obstacles"] for e in relaxed)
    return [f"  safety filter: barriers relaxed {told(relaxed)} ({on_obstacles} of them on "
            f"obstacles); boxed in {told(events['boxed'])}; gave way "
            f"{told(events.get('gave_way', []))}"]  # fmt: skip


_LINK_WORDS = (("loss", "loss", 1.0), ("delay_s", "delay", 1e3), ("jitter_s", "jitter", 1e3),
               ("duplicate", "duplicate", 1.0), ("reorder", "reorder", 1.0))  # fmt: skip


def _link_faults(f: dict) -> str:
    """A link's faults in a few words (delays and jitter in ms), '' if it is perfect."""
    words = [f"{word} {f[k] * scale:g}" + (" ms" if scale != 1.0 else "")
             for k, word, scale in _LINK_WORDS if f.get(k)]  # fmt: skip
    if f.get("burst"):
        words.append("burst loss")
    return ", ".join(words)


def _faults_lines(faults: dict | None) -> list[str]:
    """What was injected, in one line (the JSON has the whole configuration); none when
    nothing was."""
    if not faults or faults.get("noop", True):
        return []
    told = [f"{c} {w}" for c, f in faults.get("channels", {}).items() if (w := _link_faults(f))]
    told += [f"link {k} {w}" for k, f in faults.get("links", {}).items() if (w := _link_faults(f))]
    for part in faults.get("partitions", ()):
        links = part["links"]
        # a listed link is on its own channel; "all" is cut on the channels named
        which = (f"all links ({'/'.join(part['channels'])})" if links == "all"
                 else ", ".join("->".join(map(str, k)) for k in links))  # fmt: skip
        told.append(f"partition {which} {_secs(part['start_s'])}-{_secs(part['end_s'])} s")
    told += [f"crash agent {c['agent']}@{_secs(c['at_s'])}s" for c in faults.get("crashes", ())]
    told += [f"pause agent {q['agent']}@{_secs(q['at_s'])}s" for q in faults.get("pauses", ())]
    return [f"  faults (seed {faults.get('seed')}): " + "; ".join(told)] if told else []


def _bus_line(bus: dict) -> str:
    """The bus's counts; what was delivered and then discarded, dropped by partitions or
    duplicated is said when there was any."""
    tot = bus.get("total", {})
    delivered = f"{tot.get('delivered', 0)} delivered"
    if tot.get("out_of_range"):
        delivered += f" ({tot['out_of_range']} from beyond the range, discarded)"
    dropped = f"{tot.get('dropped', 0)} dropped"
    if tot.get("partitioned"):
        dropped += f" ({tot['partitioned']} by partitions)"
    dup = f", {tot['duplicated']} duplicated" if tot.get("duplicated") else ""
    return (f"  bus: {tot.get('sent', 0)} sent, {delivered}, {dropped}{dup}, "
            f"{bus.get('deadline_misses', 0)} deadline misses, {bus.get('malformed', 0)} "
            "malformed")  # fmt: skip


def _finite(v: object) -> bool:
    return isinstance(v, int | float) and bool(np.isfinite(v))


def _secs(t: float | None) -> str:
    """Seconds with enough digits: two decimals from 1 s on, three significant below
    (a 5 ms run is 0.005 s, not 0.01)."""
    if t is None or not _finite(t):
        return "?"
    return f"{t:.2f}" if abs(t) >= 1 or t == 0 else f"{t:.3g}"


def _count(n: int, word: str) -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")


def _steady_words(summary: dict, window: float) -> str:
    """The window rms_steady is taken over: the steady window, or the whole run if shorter
    (:func:`formation.history.error_stats` takes every sample then)."""
    run = summary.get("sim_time_s")
    if run is not None and window >= run:
        return f"rms over the whole run ({_secs(run)} s)"
    return f"rms over last {window:g} s"


def _error_line(summary: dict, window: float) -> str:
    fe = summary["formation_error_m"]
    if not all(_finite(fe.get(k)) for k in ("final", "rms", "max", "rms_steady")):
        return "  formation error: none (no standing robot was sampled)"
    return (f"  formation error: final {fe['final']:.4f} m, rms {fe['rms']:.4f} m, "
            f"max {fe['max']:.3f} m, {_steady_words(summary, window)} {fe['rms_steady']:.4f} m")  # fmt: skip


def _time_line(summary: dict) -> str:
    rtf = summary.get("real_time_factor")
    pace = f"{rtf:.1f}x real time" if rtf is not None else "real time factor unknown"
    asked = summary.get("realtime_speed")
    if asked and rtf is not None and rtf < 0.95 * asked:  # the processes could not keep up
        pace += f", BEHIND the {asked:g}x its realtime clock asked"
    return (f"  simulated {_secs(summary['sim_time_s'])} s in {_count(summary['ticks'], 'tick')}, "
            f"wall {_secs(summary['wall_time_s'])} s ({pace})")  # fmt: skip


def _pace_line(delay: float | None) -> list[str]:
    if delay is None or delay < 0.05:  # under a protocol period: a brief lag at the start
        return []
    return [f"  the target waited for the team: {delay:.2f} s behind its path's schedule at "
            "the end (target.pace)"]  # fmt: skip


def text(summary: dict) -> str:
    """A short readable account of a run. ``formation_error_m.rms_steady`` is said over
    the summary's ``steady_window_s``; a run shorter than it, as measured whole."""
    window = float(summary["steady_window_s"])
    sw = summary["formation_switches"]
    switches = ", ".join(f"{s['to']}@{s['t']:.2f}s" for s in sw) or "none"
    lines = [
        f"{summary['scenario']}: {_count(summary['agents'], 'robot')}, {summary['controller']}, "
        f"{summary['mode']}{'/' + summary['clock'] if summary.get('clock') else ''}"
        f"{', secure' if (summary.get('processes') or {}).get('secure') else ''}, seed {summary['seed']}"
        + _code_words(str(summary.get("code", ""))),
        _time_line(summary),
        _error_line(summary, window),
        f"  collisions {summary['collisions']}, stalls {len(summary.get('stalls', ()))}"
        f" (at the end: {summary.get('stalled_at_end') or 'none'}), fallen {summary['fallen']}, "
        f"min clearance {_m(summary['min_clearance_m'])}",
        *_filter_line(summary.get("safety_filter")),
        f"  formation switches: {switches}",
        *_pace_line(summary.get("target_delay_s")),
        f"  final state digest {summary['final_state_digest'][:16]}",
    ]
    causes = (summary.get("processes") or {}).get("tick_errors", {})
    for life in summary.get("agent_lives", ()):  # a brain that raised stops: firmware holds it
        if life.get("errors"):
            why = causes.get(f"agent/{life['agent']}", "see its output")
            lines.append(f"  ERROR agent {life['agent']} (life {life['incarnation']}): a tick "
                         f"raised and the agent stopped: {why}")  # fmt: skip
    lines += _faults_lines(summary.get("faults"))
    events = summary.get("membership") or ()
    takeovers = summary.get("firmware_takeovers", 0)
    # The watchdog's count: with firmware "none" (no onboard loop) it cut the torques to
    # zero, it held nothing.
    took = (f"the watchdog cut the torques {takeovers} time(s) (firmware none)"
            if summary.get("firmware") == "none" else f"firmware took over {takeovers} time(s)")  # fmt: skip
    if events:
        told = ", ".join(f"agent {e['agent']} {e['kind']}@{e['t']:.2f}s" for e in events)
        lines.append(f"  membership: {told}; {took}")
    elif takeovers:  # a robot's link cut long enough for its firmware to hold it
        lines.append(f"  {took} (no fresh command)")
    blind: dict[int, int] = {}
    for life in summary.get("agent_lives", ()):  # every life of a robot's brain
        if life.get("blind_ticks"):
            blind[life["agent"]] = blind.get(life["agent"], 0) + life["blind_ticks"]
    if blind:  # hold commands from brains whose newest reading was too old to run on
        held = ", ".join(f"robot {i} {n}" for i, n in sorted(blind.items()))
        lines.append(f"  brains without a recent reading held their robots (ticks: {held}; "
                     "controller.blind_hold_s)")  # fmt: skip
    overridden = commands_not_applied(summary)
    if overridden:  # lost or late commands held, or the firmware's
        why = "lost or late: the plant held an older one, or the firmware drove"
        lines.append(f"  {overridden} command(s) not applied as sent ({why})")
    bus = summary.get("bus")
    if bus:
        tot = bus.get("total", {})
        lines.append(_bus_line(bus))
        if tot.get("median_s") is not None:
            lines.append(
                f"  bus delays: median {tot['median_s'] * 1e3:.1f} ms, "
                f"p99 {tot['p99_s'] * 1e3:.1f} ms, max {tot['max_s'] * 1e3:.1f} ms"
            )
    procs = summary.get("processes")
    if procs and procs.get("secure"):
        by = ", ".join(procs.get("secure_by") or ()) or "the launcher"
        folder = procs.get("credentials") or "made for the run, removed with it"
        lines.append(f"  secure: mutual TLS + access control (asked by {by}); credentials "
                     f"{folder}")  # fmt: skip
    if procs:
        for role, t in sorted(procs.get("agents_gone", {}).items()):
            code = procs["exit_codes"].get(role)
            lines.append(f"  {role} was gone from t = {t:.2f} s (exit code {code}); "
                         "its robot got no torque from then on")  # fmt: skip
    return "\n".join(lines)
