"""The scenario every process of a distributed run runs, and the check that they all do.

A launcher gives each child its scenario as flags (:func:`scenario_args`: the file and
every override, ``--set KEY=VALUE``); a process started by hand gets whatever it was typed
with. Each process then announces in its READY what it resolved (:func:`ready_text`: a hash
of the built scenario's canonical form with the seed, and the form itself), and the launcher
refuses a run whose processes differ from its own scenario (:func:`mismatch`,
:func:`mismatch_line`): one line naming them and what differs, e.g.::

    agent/0, agent/1, agent/2 run a different scenario than the launcher: controller pid vs
    the launcher's l1, agents.*.motion.controller pid vs the launcher's l1 (every process of
    a run needs the same scenario and flags)

Every scenario key matters somewhere: faults act where a message is received (sensor and
share faults at the agents, command faults at the plant), so a fault flag given to one
process only would do nothing there while the summary said it did.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import math
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from bus.messages import PART_CHARS
from formation.scenario import Scenario


def scenario_args(scenario: Scenario) -> list[str]:
    """The scenario file and its overrides as flags for a child process."""
    out = [str(Path(scenario.source).resolve())]
    for key, value in scenario.overrides.items():
        out += ["--set", f"{key}={toml_value(value)}"]
    return out


def toml_value(v: Any) -> str:
    """A TOML value for ``v`` (what ``--set key=value`` reads back)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError(f"not a finite number: {v!r}")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise ValueError(f"cannot pass {type(v).__name__} {v!r} to a child process")


# Scenario fields that name or place it (its file's path, the tables it was read from, the
# [bus] table), not what runs: left out of its fingerprint. Every other field, as built
# (defaults filled in), is in it.
_NOT_RUN = ("source", "data", "overrides", "bus")
_FORM_NAMES = {"fault_config": "faults"}


def _canonical(v: Any) -> Any:
    """``v`` as JSON values, the same in every process for the same value."""
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {f.name: _canonical(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, np.ndarray):
        return _canonical(v.tolist())
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, enum.Enum):
        return _canonical(v.value)
    if isinstance(v, list | tuple):
        return [_canonical(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _canonical(x) for k, x in v.items()}
    if isinstance(v, set | frozenset):
        return sorted((_canonical(x) for x in v), key=repr)
    if v is None or isinstance(v, bool | int | float | str):
        return v
    if hasattr(v, "__dict__"):
        return {str(k): _canonical(x) for k, x in sorted(vars(v).items())}
    return repr(v)


def resolved_form(scenario: Scenario, seed: int) -> dict[str, Any]:
    """What a process runs: every field of the built scenario (defaults filled in, so a key
    given equal to its default changes nothing) but those of ``_NOT_RUN``, and the seed."""
    form = {_FORM_NAMES.get(f.name, f.name): _canonical(getattr(scenario, f.name))
            for f in dataclasses.fields(scenario) if f.name not in _NOT_RUN}  # fmt: skip
    form["seed"] = seed
    return form


def stable_digest(data: Any) -> str:
    """sha256 of canonical JSON: the same on every machine and Python (no salted hash). The
    scenario's fingerprint and a sweep's run ids and seeds (formation.sweep) are made by it."""
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def fingerprint(form: dict[str, Any]) -> str:
    """A short hash of a :func:`resolved_form`."""
    return stable_digest(form)[:16]


def ready_text(scenario: Scenario, seed: int) -> str:
    """What a process's READY says: its scenario's fingerprint, how many scheduled process
    faults it holds, and the resolved form itself (for the launcher to say what differs;
    left out when it would not fit one control message)."""
    form = resolved_form(scenario, seed)
    fc = scenario.fault_config
    out = {"scenario": fingerprint(form), "process_faults": len(fc.crashes) + len(fc.pauses),
           "resolved": form}  # fmt: skip
    text = json.dumps(out, separators=(",", ":"))
    if len(text) > PART_CHARS:
        del out["resolved"]
        text = json.dumps(out, separators=(",", ":"))
    return text


def _diff(a: Any, b: Any, path: str, out: list[tuple[str, Any, Any]]) -> None:
    """Every leaf where ``a`` and ``b`` differ (a list of tables of another length is one)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(a.keys() | b.keys()):
            _diff(a.get(k, _UNSET), b.get(k, _UNSET), f"{path}.{k}" if path else k, out)
    elif (isinstance(a, list) and isinstance(b, list) and len(a) == len(b)
          and any(isinstance(x, dict | list) for x in a + b)):  # fmt: skip
        for i, (x, y) in enumerate(zip(a, b)):
            _diff(x, y, f"{path}.{i}", out)
    elif a != b:
        out.append((path, a, b))


def _shown(v: Any) -> str:
    if v is _UNSET:
        return "unset"
    text = v if isinstance(v, str) else json.dumps(v, separators=(",", ":"))
    return text if len(text) <= 40 else text[:37] + "..."


_UNSET = object()
_AGENT_PATH = re.compile(r"^agents\.\d+\.")


def differences(theirs: dict[str, Any], mine: dict[str, Any], limit: int = 2) -> str:
    """What differs between two resolved forms, shortest keys first, as "key theirs vs the
    launcher's mine" (one robot's key stands for every robot's: ``agents.*.``)."""
    found: list[tuple[str, Any, Any]] = []
    _diff(theirs, mine, "", found)
    seen: dict[str, None] = {}
    for key, x, y in sorted(found, key=lambda d: (d[0].count("."), d[0])):
        shown = _AGENT_PATH.sub("agents.*.", key)
        seen[f"{shown} {_shown(x)} vs the launcher's {_shown(y)}"] = None
    said = list(seen)
    more = f" (and {len(said) - limit} more)" if len(said) > limit else ""
    return ", ".join(said[:limit]) + more


def mismatch(text: str, form: dict[str, Any], mine: str, spawned: bool) -> str | None:
    """How the process whose READY said ``text`` differs from the launcher's scenario
    (``form``, fingerprint ``mine``), or None. ``spawned``: the launcher started it (an
    attached run cannot carry out scheduled crashes and pauses)."""
    try:
        said = json.loads(text)
        theirs = str(said["scenario"])
        faults = int(said.get("process_faults", 0))
    except (ValueError, TypeError, KeyError):
        return "says nothing of its scenario (an older formation?)"
    if faults and not spawned:
        return ("has scheduled crashes or pauses, which need the launcher to start the "
                "processes (not --attach)")  # fmt: skip
    if theirs == mine:
        return None
    resolved = said.get("resolved")
    what = differences(resolved, form) if isinstance(resolved, dict) else ""
    return what or f"scenario {theirs} vs the launcher's {mine}"


def mismatch_line(mismatched: Mapping[str, str], roles: Iterable[str]) -> str:
    """One line: who (of ``roles``, in order) runs another scenario, and what differs."""
    by_why: dict[str, list[str]] = {}
    for role in roles:
        if role in mismatched:
            by_why.setdefault(mismatched[role], []).append(role)
    parts = []
    for why, who in by_why.items():
        if why.startswith(("has ", "says ")):
            parts.append(f"{', '.join(who)} {why}")
        else:
            verb = "runs" if len(who) == 1 else "run"
            parts.append(f"{', '.join(who)} {verb} a different scenario than the launcher: {why}")
    hint = any(not why.startswith(("has ", "says ")) for why in by_why)
    return "; ".join(parts) + (" (every process of a run needs the same scenario and flags)"
                               if hint else "")  # fmt: skip
