"""The team and its world: [scenario], [timing], [robot], [[robots]] or [team], [uncertainty],
[firmware]. One reader per table, each returning a frozen dataclass."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from formation.config import (
    Table,
    all_of,
    at_most,
    in_range,
    non_negative,
    one_of,
    positive,
)
from formation.scenario.sections.base import MAX_DURATION_S, MAX_SEED, known_keys
from model.robot import STATE_NAMES, RobotParams
from plant.uncertainty import ThetaTerm, Uncertainty


# -- [scenario], [timing] ------------------------------------------------------------------
@dataclass(frozen=True)
class Meta:
    name: str
    duration_s: float
    seed: int
    steady_window_s: float
    angle_unit: str  # "deg" or "rad": [[robots]] initial_state's angles and rates, target.heading

    @property
    def to_rad(self) -> float:
        return math.pi / 180 if self.angle_unit == "deg" else 1.0


MAX_NAME = 100  # the name is part of a run folder's name (at most 255 bytes with the rest)
NAME_CHARS = "_-.+"  # besides letters and digits: safe in a folder name on every system


def _name_char(c: str) -> bool:
    return c.isalnum() or c in NAME_CHARS


def _name_problem(name: str) -> str | None:
    """Why ``name`` cannot be part of a run folder's name (runs/<stamp>-<name>-...), or None."""
    if not name:
        return "must not be empty"
    if len(name) > MAX_NAME:
        return f"at most {MAX_NAME} characters"
    bad = sorted({c for c in name if not _name_char(c)})
    if bad:
        return (f"{', '.join(map(repr, bad))} cannot be part of a run folder's name "
                f"(use letters, digits and {' '.join(NAME_CHARS)})")  # fmt: skip
    return None


def default_name(stem: str) -> str:
    """The name of a file without ``[scenario] name``: its stem, each character a name cannot
    have replaced by "_" (a file is not refused for its own name)."""
    return "".join(c if _name_char(c) else "_" for c in stem)[:MAX_NAME] or "scenario"


def read_meta(t: Table, stem: str) -> Meta:
    meta = Meta(
        name=t.get("name", str, default_name(stem), _name_problem),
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


def read_timing(t: Table) -> Timing:
    known_keys(t, ("control_period_s", "physics_dt_s", "formation_period_s"))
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
    t.done()
    return tm


def check_duration(st: Table, tt: Table, duration_s: float, period: float) -> None:
    """``scenario.duration_s`` (table ``st``) must be a whole number of control periods,
    at least one, and not too many of them (``timing.control_period_s``, table ``tt``).

    Refused rather than rounded: a run of 400 ticks for ``duration_s = 2.0012`` would not be
    the run the file asks for, and the summary would say 2.0012 s.
    """
    ticks = duration_s / period
    where = f"({tt.key('control_period_s')} = {period:g} s)"
    if ticks > 2**31:
        raise tt.fail("control_period_s", f"{ticks:.3g} ticks in {duration_s:g} s: too many "
                      "(at most 2^31)")  # fmt: skip
    if ticks < 1 - 1e-9:
        raise st.fail("duration_s", f"{duration_s:g} s is shorter than one control period "
                      f"{where}")  # fmt: skip
    whole = round(ticks)
    if abs(ticks - whole) > max(1e-9, 1e-12 * ticks):
        lo, hi = math.floor(ticks) * period, math.ceil(ticks) * period
        raise st.fail("duration_s", f"{duration_s:g} s is not a whole number of control periods "
                      f"{where}: give {lo:.10g} or {hi:.10g}")  # fmt: skip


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


def read_robots(tables: list[Table], robot: RobotDefaults, to_rad: float) -> tuple[RobotStart, ...]:
    """[[robots]]: one start per entry (angles in the scenario's unit)."""
    out = []
    for r in tables:
        known_keys(r, ("initial_state", "position", "radius_m", "detection_radius_m"))
        s = list(r.numbers("initial_state", 6, required=True))
        for k in (1, 3, 4, 5):  # the angles and their rates
            s[k] *= to_rad
        pos = r.pair("position")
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
    return tuple(out)


TEAM_LAYOUTS = ("grid", "line", "circle")


def _circle_layout(t: Table, n: int, spacing: float, radius_m: float) -> list[tuple[float, float]]:
    """``n`` starts on a circle, neighbours ``spacing`` apart along it (its circumference is
    ``n * spacing``); refused when the straight distance between neighbours, the chord,
    is less than a robot's diameter: the arc is longer, and two robots 1.2 m apart along a
    circle of two stand 0.76 m apart, overlapping."""
    if n == 1:
        return [(0.0, 0.0)]
    radius = spacing * n / (2 * math.pi)
    chord = 2 * radius * math.sin(math.pi / n)
    if chord < 2 * radius_m:
        raise t.fail("spacing_m", f"robots of radius {radius_m} m would overlap: {n} robots "
                     f"{spacing:g} m apart along a circle stand {chord:.2f} m apart")  # fmt: skip
    return [(radius * math.cos(2 * math.pi * k / n), radius * math.sin(2 * math.pi * k / n))
            for k in range(n)]  # fmt: skip


def read_team(t: Table, robot: RobotDefaults, heading: float) -> tuple[RobotStart, ...]:
    """Robots generated from a count and a layout, facing the target's heading."""
    known_keys(t, ("count", "layout", "spacing_m", "center"))
    n = t.get("count", int, required=True, check=in_range(1, 1000))
    layout = t.get("layout", str, "grid", one_of(TEAM_LAYOUTS))
    spacing = t.number("spacing_m", 3.0, positive)
    cx, cy = t.pair("center", (0.0, 0.0))
    t.done()
    if spacing < 2 * robot.radius_m:
        raise t.fail("spacing_m", f"robots of radius {robot.radius_m} m would overlap")
    if layout == "line":
        local = [(0.0, -spacing * (k - (n - 1) / 2)) for k in range(n)]
    elif layout == "circle":
        local = _circle_layout(t, n, spacing, robot.radius_m)
    else:
        cols = math.ceil(math.sqrt(n))
        rows = math.ceil(n / cols)
        local = [(-spacing * (k // cols - (rows - 1) / 2), -spacing * (k % cols - (cols - 1) / 2))
                 for k in range(n)]  # fmt: skip
    c, s = math.cos(heading), math.sin(heading)
    return tuple(
        RobotStart(
            (0.0, 0.0, 0.0, 0.0, heading, 0.0),
            (cx + c * x - s * y, cy + s * x + c * y),
            robot.radius_m,
            robot.detection_radius_m,
        )  # fmt: skip
        for x, y in local
    )


# -- [uncertainty] ---------------------------------------------------------------------------
def read_uncertainty(t: Table) -> Uncertainty:
    terms = []
    for th in t.tables("theta"):
        known_keys(th, ("state", "channel", "amplitude", "omega_rad_s", "phase_rad"))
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
        w=t.pair("w", (1.0, 1.0), positive),
        theta=tuple(terms),
        noise_power=t.pair("noise_power", (0.0, 0.0), non_negative),
        noise_sample_time=t.number("noise_sample_time_s", 0.01, positive),
        delta_bias=t.pair("delta_bias", (0.0, 0.0)),
    )
    t.done()
    return u


# -- [firmware] ([bus] and [runtime]: runtime.py) ------------------------------------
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
