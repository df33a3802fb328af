"""What a distributed run checks before it starts anything, and the recorder's patience.

No distributed run here (no plant or agent process): the scenario fingerprint every
process announces in its READY and what the launcher says when one differs
(:mod:`formation.same_scenario`), the refusals of a launcher before any process starts,
and the recorder's account of a launcher that drops out for a moment.
"""

import json
import subprocess
import sys

import pytest

from bus import keys
from bus.liveliness import AliveEvent
from bus.messages import Control, ControlKind
from bus.security import RunCredentials, team_roles
from dashboards.recorder_process import StopWatch
from formation.cli import build_parser, scenario_from_args
from formation.launcher import Launcher, LaunchError, LaunchOptions
from formation.same_scenario import (
    fingerprint,
    mismatch,
    mismatch_line,
    ready_text,
    resolved_form,
    scenario_args,
)
from formation.scenario import load


def _resolved(*flags: str) -> tuple[str, dict]:
    """What `formation plant FLAGS` would announce: its fingerprint and resolved form."""
    args = build_parser(everything=False).parse_args(["plant", *flags])
    sc = scenario_from_args(args)
    form = resolved_form(sc, sc.seed if args.seed is None else args.seed)
    return fingerprint(form), form


def test_one_scenario_has_one_fingerprint_however_it_is_spelled():
    base, _ = _resolved("paper", "--duration", "2")
    assert _resolved("paper", "--duration", "2.0", "--clock", "lockstep", "--seed", "0")[0] == base
    assert (
        _resolved("paper", "--set", "scenario.duration_s=2", "--set", "scenario.seed=0")[0] == base
    )
    # What a launcher gives its children resolves to what it runs itself.
    sc = load("paper", {"scenario.duration_s": 2.0, "faults.share.loss": 0.3,
                        "faults.crashes": [{"agent": 1, "at_s": 1.0, "down_s": 0.5}]})  # fmt: skip
    child = _resolved(*scenario_args(sc), "--seed", "4", "--clock", "lockstep")[0]
    assert child == fingerprint(resolved_form(sc, 4)) != fingerprint(resolved_form(sc, 0))
    # What the scenario does, not where its file is or how its bus is placed.
    assert _resolved("paper", "--duration", "2", "--set", "bus.lease_ms=2000")[0] == base
    for other in (["--controller", "pid"], ["--share-loss", "0.5"], ["--seed", "1"],
                  ["--set", "target.informed=[0]"]):  # fmt: skip
        assert _resolved("paper", "--duration", "2", *other)[0] != base, other


def test_what_differs_is_said_in_one_line_naming_the_processes_and_the_keys():
    sc = load("paper", {"scenario.duration_s": 2.0})
    form, mine = resolved_form(sc, 0), fingerprint(resolved_form(sc, 0))
    pid = load("paper", {"scenario.duration_s": 2.0, "controller.motion": "pid"})
    lossy = load("paper", {"scenario.duration_s": 2.0, "faults.share.loss": 0.5})
    crash = load("paper", {"scenario.duration_s": 2.0, "faults.crashes": [{"agent": 1, "at_s": 1}]})
    assert mismatch(ready_text(sc, 0), form, mine, spawned=False) is None
    said = {"plant": mismatch(ready_text(lossy, 0), form, mine, spawned=False)}
    for i in range(3):
        said[keys.agent_role(i)] = mismatch(ready_text(pid, 0), form, mine, spawned=False)
    line = mismatch_line(said, ["plant", "agent/0", "agent/1", "agent/2"])
    assert line == (
        "plant runs a different scenario than the launcher: faults.channels.share.loss 0.5 vs "
        "the launcher's 0.0; agent/0, agent/1, agent/2 run a different scenario than the "
        "launcher: controller pid vs the launcher's l1, agents.*.motion.controller pid vs the "
        "launcher's l1 (every process of a run needs the same scenario and flags)"
    )
    assert mismatch(ready_text(sc, 3), form, mine, spawned=True) == "seed 3 vs the launcher's 0"
    # An attached run cannot kill or freeze a process it did not start: said as such.
    refused = mismatch(ready_text(crash, 0), form, mine, spawned=False)
    assert mismatch_line({"plant": refused}, ["plant"]) == (
        "plant has scheduled crashes or pauses, which need the launcher to start the processes "
        "(not --attach)"
    )
    assert "older formation" in mismatch("", form, mine, spawned=True)
    # Too large a form for one message: the hashes still differ, and say so.
    bare = json.dumps({"scenario": "0123456789abcdef"})
    assert mismatch(bare, form, mine, True) == f"scenario 0123456789abcdef vs the launcher's {mine}"


def test_a_recording_path_that_cannot_be_is_refused_before_anything_starts(tmp_path):
    sc = load("paper", {"scenario.duration_s": 1.0})
    with pytest.raises(LaunchError) as err:
        Launcher(sc, LaunchOptions(scenario_args(sc), 0, record=True, record_path=str(tmp_path)))
    assert str(err.value) == f"--record {tmp_path}: is a folder, not a .rrd file"
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "formation.cli", "run", "paper", "--duration", "1", "--out",
         str(out), "--record", str(tmp_path)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2
    assert (
        proc.stderr.strip() == f"formation run: --record {tmp_path}: is a folder, not a .rrd file"
    )


def test_credentials_without_a_recorder_are_refused_before_anything_starts(tmp_path):
    folder = RunCredentials.create(tmp_path / "creds", "norec", team_roles(3)).folder
    sc = load("paper", {"scenario.duration_s": 1.0})
    opts = LaunchOptions(scenario_args(sc), 0, record=True, record_path=str(tmp_path / "r.rrd"),
                         credentials=str(folder))  # fmt: skip
    with pytest.raises(LaunchError) as err:
        Launcher(sc, opts)
    assert str(err.value) == (
        f"--credentials {folder}: no recorder role (the run records: --no-record, or "
        "credentials made with --recorder)"
    )
    few = RunCredentials.create(tmp_path / "few", "few", ["launcher", "plant", "agent/0"]).folder
    with pytest.raises(LaunchError, match=r"no agent/1, agent/2 role$"):
        Launcher(sc, LaunchOptions(scenario_args(sc), 0, credentials=str(few)))


def test_a_fault_asked_for_a_process_the_launcher_did_not_start_is_one_line():
    sc = load("paper", {"scenario.duration_s": 1.0})
    launcher = Launcher(sc, LaunchOptions(scenario_args(sc), 0, spawn=False))
    ask = json.dumps({"action": "kill", "agent": 1, "incarnation": 0, "tick": 200, "peers": []})
    with pytest.raises(LaunchError, match=r"^the plant asked to kill agent/1, a process this "):
        launcher._process_fault(Control(ControlKind.FAULT, -1, 200, ask))
    with pytest.raises(LaunchError, match=r"did not spell out"):
        launcher._process_fault(Control(ControlKind.FAULT, -1, 200, "{not json"))


def test_the_recorder_waits_out_a_launcher_that_drops_out_and_comes_back():
    """A recorder starved past its link lease loses its links and sees the launcher's token go
    and come back; it once stopped at the first sight of it gone, with an empty recording."""
    now = [0.0]
    watch = StopWatch(10.0, grace_s=3.0, clock=lambda: now[0])
    launcher = keys.LAUNCHER
    watch.on_alive(AliveEvent(launcher, False, 0.0))  # gone before it was seen: not ours
    assert watch.check() is None
    watch.on_alive(AliveEvent(launcher, True, 0.0))
    now[0] = 1.0
    watch.on_alive(AliveEvent(launcher, False, 1.0))
    now[0] = 3.9
    assert watch.check() is None  # missing for 2.9 s: within the grace
    watch.on_alive(AliveEvent(launcher, True, 3.9))
    now[0] = 100.0
    assert watch.check() is None  # back: the run goes on
    watch.on_alive(AliveEvent(launcher, False, 100.0))
    now[0] = 103.0
    assert watch.check() == "launcher gone"
    assert watch.wait() == "launcher gone"


def test_a_killed_childs_exit_is_one_line_with_the_signals_name_and_its_last_words():
    """A SIGKILLed plant said "plant exited (code -9) before it finished: " and nothing."""
    from types import SimpleNamespace

    from bus.procs import Child

    def account(code, output):
        child = SimpleNamespace(proc=SimpleNamespace(returncode=code), output=output)
        child.last_lines = lambda n=3: Child.last_lines(child, n)
        return Child.exit_account(child)

    assert account(-9, []) == "(code -9, SIGKILL) and said nothing"
    said = account(1, ["Traceback", "", "  ValueError: bad\n", "exiting\n"])
    assert said == "(code 1): ValueError: bad | exiting" and "\n" not in said
    assert account(-15, ["bye"]) == "(code -15, SIGTERM): bye"
