"""The scenario flags of ``formation run``, ``check``, ``plant`` and ``agent``, and the
subcommand parser they share (``formation.cli`` and ``formation.sweep.cli`` build on it).

Every flag that changes the scenario is a dotted-key override of the file (``--set
KEY=VALUE`` in general): an inline table merges into the table already there, a key a flag
sets and a ``--set`` sets again is refused, whatever the order. Validated like the file, and
passed on to every child process.
"""

from __future__ import annotations

import argparse
import math
import re
from typing import Any

from formation.scenario import CONTROLLERS, Scenario, ScenarioError, load
from formation.scenario.overrides import flatten, parse_set


class UsageError(ValueError):
    """A flag with an impossible value."""


# -- arguments shared by run, plant and agent ------------------------------------------------
CHANNEL_FLAGS = ("sensor", "command", "share")


def add_scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", default=None,
                   help="scenario file or name from scenarios/ (default: paper)")  # fmt: skip
    p.add_argument("--controller", choices=CONTROLLERS, default=None,
                   help="override [controller].motion")  # fmt: skip
    p.add_argument("--seed", type=int, default=None, help="override scenario.seed (>= 0)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="override scenario.duration_s (short runs)")  # fmt: skip
    p.add_argument("--loss", type=float, default=None,
                   help="loss probability on the [faults].channels (default: the share links)")  # fmt: skip
    p.add_argument("--delay-ms", type=float, default=None, help="delay on the [faults].channels")
    p.add_argument("--jitter-ms", type=float, default=None, help="jitter on the [faults].channels")
    p.add_argument("--channels", default=None, metavar="LIST",
                   help="comma-separated channels the --loss/--delay-ms/--jitter-ms defaults "
                        "apply to: sensor, command, share")  # fmt: skip
    for c in CHANNEL_FLAGS:
        p.add_argument(f"--{c}-loss", type=float, default=None, help=f"loss on every {c} link")
        p.add_argument(f"--{c}-delay-ms", type=float, default=None, help=f"delay on every {c} link")
    p.add_argument("--crash", action="append", default=[], metavar="AGENT@AT[+DOWN]",
                   help="kill agent AGENT's process at AT s, restart it DOWN s later "
                        "(repeatable; without +DOWN it stays down)")  # fmt: skip
    p.add_argument("--pause", action="append", default=[], metavar="AGENT@AT+PAUSE",
                   help="freeze agent AGENT's process at AT s for PAUSE s (repeatable)")  # fmt: skip
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="sets",
                   help="set any scenario key, e.g. --set faults.sensor.jitter_ms=2 "
                        "(VALUE is TOML; a bare word is a string). An inline table merges "
                        "into the table: --set 'faults.share={delay_ms=60}' sets "
                        "faults.share.delay_ms and keeps the table's other keys (the file's, "
                        "the flags', earlier --set's); an array replaces. A key set twice: the "
                        "last --set wins; a key a flag sets too (e.g. --share-loss and "
                        "faults.share.loss) is refused")  # fmt: skip
    p.add_argument("--clock", choices=("lockstep", "realtime"), default=None,
                   help="override [runtime].clock")  # fmt: skip


def _number(value: float | None, flag: str, lo: float = 0.0, hi: float = math.inf) -> float | None:
    if value is None:
        return None
    if not math.isfinite(value) or not lo <= value <= hi:
        raise UsageError(f"{flag}: must be a finite number in [{lo:g}, {hi:g}], got {value}")
    return value


def _process_faults(specs: list[str], flag: str, pause: bool) -> list[dict]:
    out = []
    for spec in specs:
        agent, at, span = spec.partition("@")[0], spec.partition("@")[2], None
        if "+" in at:
            at, span = at.split("+", 1)
        try:
            row: dict[str, Any] = {"agent": int(agent), "at_s": float(at)}
            if span is not None:
                row["pause_s" if pause else "down_s"] = float(span)
        except ValueError:
            form = "AGENT@AT+PAUSE" if pause else "AGENT@AT[+DOWN]"
            raise UsageError(f"{flag} {spec!r}: expected {form}, e.g. 1@20+5") from None
        if pause and "pause_s" not in row:
            raise UsageError(f"{flag} {spec!r}: a pause needs its length, e.g. 1@20+3")
        out.append(row)
    return out


def _flag_overrides(args: argparse.Namespace) -> dict[str, tuple[str, Any]]:
    """The dotted keys the scenario flags set: {key: (flag, value)}. ``scenario.seed`` is
    --seed's (the run seed, passed on by itself; here only so that a --set of it is refused)."""
    o: dict[str, tuple[str, Any]] = {}
    if args.controller:
        o["controller.motion"] = ("--controller", args.controller)
    if args.duration is not None:
        o["scenario.duration_s"] = ("--duration", _number(args.duration, "--duration", 1e-6, 1e6))
    if args.seed is not None:
        if not 0 <= args.seed < 2**32:
            raise UsageError(f"--seed: must be in [0, 2^32), got {args.seed}")
        o["scenario.seed"] = ("--seed", args.seed)
    if args.loss is not None:
        o["faults.loss"] = ("--loss", _number(args.loss, "--loss", 0.0, 1.0))
    if args.delay_ms is not None:
        o["faults.delay_ms"] = ("--delay-ms", _number(args.delay_ms, "--delay-ms", 0.0, 60000.0))
    if args.jitter_ms is not None:
        o["faults.jitter_ms"] = ("--jitter-ms",
                                 _number(args.jitter_ms, "--jitter-ms", 0.0, 60000.0))  # fmt: skip
    if args.channels is not None:
        o["faults.channels"] = ("--channels",
                                [c.strip() for c in args.channels.split(",") if c.strip()])  # fmt: skip
    for c in CHANNEL_FLAGS:
        for name, attr, hi in (("loss", "loss", 1.0), ("delay-ms", "delay_ms", 60000.0)):
            value = getattr(args, f"{c}_{attr}")
            if value is not None:
                flag = f"--{c}-{name}"
                o[f"faults.{c}.{attr}"] = (flag, _number(value, flag, 0.0, hi))
    if args.clock:
        o["runtime.clock"] = ("--clock", args.clock)
    return o


def _set_overrides(items: list[str]) -> dict[str, Any]:
    """The --set items as the dotted keys they set, in order: an inline table is its keys
    (formation.scenario.overrides.flatten: it merges, never replaces), and a key given twice
    takes the last value."""
    out: dict[str, Any] = {}
    for item in items:
        key, value = parse_set(item)
        for k, v in flatten(key, value):
            out.pop(k, None)  # moved to the end: applied after every key set before it
            out[k] = v
    return out


def _overlap(a: str, b: str) -> bool:
    """Whether setting dotted key ``a`` and ``b`` touch the same value (equal, or one inside
    the other's table)."""
    return a == b or a.startswith(b + ".") or b.startswith(a + ".")


def overrides_from_args(
    args: argparse.Namespace, flags: dict[str, tuple[str, Any]] | None = None
) -> dict[str, Any]:
    """The dotted-key overrides the flags ask for (without process faults): the flags' keys
    (``flags``: :func:`_flag_overrides` of ``args``, if the caller has it already), then every
    --set's. A --set of a key a flag sets to another value is refused: flags are applied
    first, so one of the two would be lost whatever their order on the command line. The
    same value twice is only said twice (a launcher passes its children ``--clock`` and
    ``--seed`` next to the scenario's own ``--set``)."""
    flags = _flag_overrides(args) if flags is None else flags
    sets = _set_overrides(args.sets)
    for key, (flag, value) in flags.items():
        for k in sets:
            if _overlap(key, k) and not (k == key and sets[k] == value):
                raise UsageError(f"{flag} and --set {k}: both set {key}; give one of them")
    o = {key: value for key, (_, value) in flags.items() if key != "scenario.seed"}
    return {**o, **sets}


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    """The scenario file with every flag applied as an override. An error about a key a
    flag set says which flag (the file's key alone sent users looking in the file)."""
    flags = _flag_overrides(args)
    try:
        sc = load(args.scenario, overrides_from_args(args, flags))
    except ScenarioError as e:
        raise _with_flag(e, {key: flag for key, (flag, _) in flags.items()}) from None
    crashes = _process_faults(args.crash, "--crash", pause=False)
    pauses = _process_faults(args.pause, "--pause", pause=True)
    more = {}
    if crashes:  # added to the file's own
        more["faults.crashes"] = list(sc.data.get("faults", {}).get("crashes", [])) + crashes
    if pauses:
        more["faults.pauses"] = list(sc.data.get("faults", {}).get("pauses", [])) + pauses
    try:
        return sc.with_overrides(more) if more else sc
    except ScenarioError as e:
        raise _with_flag(e, {"faults.crashes": "--crash", "faults.pauses": "--pause"}) from None


def _with_flag(error: ScenarioError, given: dict[str, str]) -> ScenarioError:
    """``error`` with the flag that set the key it names ("... (from --duration)"), if any."""
    text = str(error)
    for key, flag in given.items():
        if re.search(rf": {re.escape(key)}[:\[]", text):  # "file: key: ..." or "key[0]..."
            return ScenarioError(f"{text} (from {flag})")
    return error


class CommandParser(argparse.ArgumentParser):
    """A subcommand's parser: an unknown argument is its error ("formation check: error:
    unrecognized arguments: ..."), with its usage; argparse left it to the top parser
    ("formation: error:")."""

    def parse_known_args(self, args=None, namespace=None):
        namespace, extra = super().parse_known_args(args, namespace)
        if extra:  # all of a subcommand's arguments are its own: none is for another parser
            self.error(f"unrecognized arguments: {' '.join(extra)}")
        return namespace, extra
