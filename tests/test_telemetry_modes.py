"""The navigator's and the safety filter's modes in the protocol telemetry (formation/telemetry.py
NAVIGATION_MODES, SAFETY_MODES): every mode the code can return is listed, and a run with the
safety layer on streams them."""

from __future__ import annotations

import re
from pathlib import Path

from bus.messages import Telemetry
from formation import telemetry as tm
from formation.inprocess import run_inprocess
from formation.scenario import load

ROOT = Path(__file__).resolve().parent.parent


def _literals(source: str, pattern: str) -> set[str]:
    return set(re.findall(pattern, (ROOT / source).read_text()))


def test_every_mode_the_code_returns_is_listed():
    nav = _literals("agents/navigation.py", r'NavigationResult\([^,]+, "(\w+)"')
    assert {"detour", "route", "trail"} <= nav  # the pattern finds them
    nav |= {"direct", "reform"}  # _direct's: mode = "reform" if caught else "direct"
    give_way = _literals("agents/safe_motion.py", r'mode="(\w+)"')
    assert give_way == {"give_way"}  # SafeMotion.plan's, while agents/standoff.py acts
    nav |= give_way
    assert nav | {"off"} == set(tm.NAVIGATION_MODES)
    # SafetyResult.mode's documented values, and each one returned somewhere
    text = (ROOT / "agents/safety.py").read_text()
    documented = re.search(r"    mode: str  # (.*)", text)
    assert documented is not None
    safety = set(re.findall(r'"(\w+)"', documented.group(1)))
    assert all(text.count(f'"{m}"') >= 2 for m in safety)
    assert safety | {"off"} == set(tm.SAFETY_MODES)
    assert 'mode = "reform" if caught else "direct"' in (ROOT / "agents/navigation.py").read_text()


def test_a_run_with_the_safety_layer_streams_its_modes():
    """The paper's team meeting two obstacles on its path (the recorder test's run) with the
    safety layer on: each robot's navigator goes direct and detours, its filter acts."""
    sc = load("paper", {"scenario.duration_s": 12.0,
                        "obstacles": [{"center": [7.0, 8.5], "radius_m": 1.0},
                                      {"center": [9.5, 6.5], "radius_m": 1.0}]})  # fmt: skip
    rows: list[Telemetry] = []
    run_inprocess(sc, 0, telemetry=rows.append)
    proto = [m for m in rows if m.stream == "protocol"]
    nav_col = tm.PROTOCOL_COLUMNS.index("navigation")
    safe_col = tm.PROTOCOL_COLUMNS.index("safety")
    nav = {tm.NAVIGATION_MODES[int(v)] for m in proto for v in m.values[:, nav_col]}
    safety = {tm.SAFETY_MODES[int(v)] for m in proto for v in m.values[:, safe_col]}
    assert "off" not in nav and "off" not in safety
    assert {"direct", "detour"} <= nav
    assert {"nominal", "filtered"} <= safety
