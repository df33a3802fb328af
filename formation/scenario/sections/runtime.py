"""How a scenario runs: [bus] (checked here, built into a frozen :class:`bus.session.BusConfig`)
and [runtime] (the distributed runtime's clock and deadlines)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from bus.session import MAX_THREADS, MODES, BusConfig, BusConfigError
from formation.config import Table, in_range, one_of

BUS_KEYS = ("mode", "listen", "connect", "lease_ms", "lowlatency", "shared_memory", "threads",
            "secure")  # fmt: skip


def read_bus(t: Table) -> BusConfig | None:
    """[bus]: checked here (``formation check`` sees it), built into a BusConfig."""
    if not t.data:
        return None
    t.used.update(BUS_KEYS)
    kw: dict[str, Any] = {}  # BusConfig's fields, for its constructor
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
    if t.has("shared_memory"):
        kw["shared_memory"] = t.get("shared_memory", bool)
    if t.has("threads"):
        kw["threads"] = t.get("threads", int, check=in_range(0, MAX_THREADS))
    if t.has("secure"):
        kw["secure"] = t.get("secure", bool)
    if t.has("credentials"):
        raise t.fail("credentials", "credentials are a run's own, not a scenario's: use "
                     "--credentials DIR")  # fmt: skip
    t.done()
    try:
        return BusConfig(**kw)  # secure: the credentials are added by the launcher and children
    except BusConfigError as exc:  # "connect: ..." names one of the table's keys
        key, sep, why = str(exc).partition(": ")
        raise (t.fail(key, why) if sep and key in BUS_KEYS else t.fail_here(str(exc))) from None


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
