"""Bad input: one clear line on stderr and exit code 2, never a traceback (issue: hardening)."""

import os
import subprocess
import sys

import pytest

from formation.cli import main


@pytest.fixture
def files(tmp_path):
    (tmp_path / "bin.toml").write_bytes(b"\xff\xfe\x00\x01binary")
    (tmp_path / "bad.toml").write_text("[scenario\n")
    (tmp_path / "folder").mkdir()
    return tmp_path


CASES = [
    (["run", "{tmp}/folder"], "is a folder, not a scenario file"),
    (["run", "{tmp}/bin.toml"], "not a text file"),
    (["run", "{tmp}/bad.toml"], "not valid TOML"),
    (["run", "x.toml"], "x.toml: no such scenario file"),
    (["check", "x"], "x: no such scenario file (nor scenarios/x.toml)"),
    (["run", "paper", "--seed", "-1"], "--seed: must be in [0, 2^32), got -1"),
    (["run", "paper", "--run-id", "a/b*"], "run id must match"),
    (["run", "paper", "--out", "/proc/forbidden/x"], "--out /proc/forbidden/x: cannot create"),
    (["run", "paper", "--record", "/proc/x/y.rrd"], "--record /proc/x: cannot create"),
    (["run", "paper", "--delay-ms", "inf"], "--delay-ms: must be a finite number"),
    (["run", "paper", "--jitter-ms", "nan"], "--jitter-ms: must be a finite number"),
    (["run", "paper", "--loss", "1.5"], "--loss: must be a finite number in [0, 1]"),
    (["run", "paper", "--duration", "0"], "--duration: must be a finite number"),
    (
        ["run", "paper", "--set", "scenario.duration_s=1e18"],
        "scenario.duration_s: must be <= 1e+06",
    ),
    (["run", "paper", "--set", "scenario.duration_s=inf"], "scenario.duration_s: must be finite"),
    (["run", "paper", "--set", "bus.mode=hyper"], "bus.mode: must be one of"),
    (["run", "paper", "--set", "bus.speed=1"], "bus.speed: unknown key"),
    (["run", "paper", "--set", "oops"], "--set 'oops': expected KEY=VALUE"),
    (["run", "paper", "--set", "faults.sensor.loss=2"], "faults.sensor.loss: must be in [0, 1]"),
    (["run", "paper", "--crash", "banana"], "--crash 'banana': expected AGENT@AT[+DOWN]"),
    (["run", "paper", "--crash", "9@1+1"], "faults.crashes[0].agent: must be in [0, 2]"),
    (["run", "paper", "--pause", "1@2"], "--pause '1@2': a pause needs its length"),
    (["run", "paper", "--channels", "radio"], "faults.channels: must be distinct names"),
    (["agent", "paper", "--id", "7", "--run-id", "R1"], "--id: "),
    (
        ["run", "paper", "--attach", "--crash", "1@1+1", "--duration", "2"],
        "scheduled crashes and pauses need the launcher",
    ),
]


@pytest.mark.parametrize(
    ("argv", "message"), CASES, ids=lambda v: " ".join(v) if isinstance(v, list) else None
)
def test_bad_input_is_one_line(files, capsys, argv, message):
    argv = [a.replace("{tmp}", str(files)) for a in argv]
    if argv[0] == "run":
        argv += [] if "--out" in argv else ["--out", str(files / "run")]
        argv += [] if "--record" in argv else ["--no-record"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert message in err[0], err[0]


def test_an_unreachable_router_is_one_line(files, capsys):
    assert main(["run", "paper", "--router", "tcp/127.0.0.1:1", "--out", str(files / "r"),
                 "--no-record"]) == 2  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the bus refused" in err[0] and " at /" not in err[0]


def test_a_bad_environment_variable_is_refused(files, capsys, monkeypatch):
    monkeypatch.setenv("FORMATION_ZENOH_MODE", "hyper")
    assert main(["run", "paper", "--out", str(files / "e"), "--no-record"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "mode: must be one of" in err[0]


ENV_CASES = [
    (
        {"SECURE": "0"},
        ["run", "paper", "--secure"],
        "formation run: FORMATION_ZENOH_SECURE=0 but --secure asks for secure mode: unset one",
    ),
    (
        {"CONNECT": "{ep}"},
        ["run", "paper"],
        "formation run: FORMATION_ZENOH_CONNECT is set but formation run places its processes "
        "itself (in peer mode it is the hub they connect to): use --router, or "
        "FORMATION_ZENOH_MODE=client",
    ),
    (
        {"MODE": "router", "LISTEN": "{ep}"},
        ["run", "paper"],
        "formation run: FORMATION_ZENOH_MODE=router is for `formation router`",
    ),
    (
        {"SECURE": "1"},
        ["plant", "paper", "--run-id", "R1", "--connect", "{ep}"],
        "formation plant: FORMATION_ZENOH_SECURE=1 asks for secure mode but this process has "
        "no credentials: --credentials DIR, or FORMATION_ZENOH_CREDENTIALS with "
        "FORMATION_ZENOH_ROLE",
    ),
]


@pytest.mark.parametrize(("variables", "argv", "message"), ENV_CASES,
                         ids=["secure-0", "connect", "mode-router", "plant-secure"])  # fmt: skip
def test_an_environment_the_command_cannot_honour_is_one_line(files, capsys, monkeypatch,
                                                              variables, argv, message):  # fmt: skip
    """Once ignored (formation run placed its processes and chose secure mode by its flags
    and [bus] only; a plant placed by --connect joined plain): refused, the variable named."""
    from bus.topology import loopback_endpoint

    ep = loopback_endpoint()
    for name, value in variables.items():
        monkeypatch.setenv("FORMATION_ZENOH_" + name, value.replace("{ep}", ep))
    argv = [a.replace("{ep}", ep) for a in argv]
    if argv[0] == "run":
        argv += ["--out", str(files / "run"), "--no-record"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(message), err[0]


def test_a_router_asked_for_secure_mode_by_the_environment_does_not_listen_plain():
    """``FORMATION_ZENOH_SECURE=1 formation router tcp/...`` once ran a plain router."""
    from bus.topology import loopback_endpoint

    env = {k: v for k, v in os.environ.items() if not k.startswith("FORMATION_ZENOH_")}
    env["FORMATION_ZENOH_SECURE"] = "1"
    proc = subprocess.run(
        [sys.executable, "-m", "formation.cli", "router", loopback_endpoint()],
        capture_output=True, text=True, timeout=30, env=env,
    )  # fmt: skip
    assert proc.returncode == 2 and "READY" not in proc.stdout
    err = proc.stderr.strip().splitlines()
    assert err == ["formation router: FORMATION_ZENOH_SECURE=1 asks for secure mode but this "
                   "process has no credentials: --credentials DIR, or FORMATION_ZENOH_CREDENTIALS "
                   "with FORMATION_ZENOH_ROLE"], err  # fmt: skip


def test_no_traceback_from_the_process_either(files):
    proc = subprocess.run(
        [sys.executable, "-m", "formation.cli", "run", str(files / "bin.toml")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_every_command_has_its_help(capsys) -> None:
    """``formation credentials -h`` once failed with "unrecognized arguments: -h"."""
    for command in ("run", "check", "sweep", "credentials", "router", "record", "report"):
        with pytest.raises(SystemExit) as exit_:
            main([command, "-h"])
        assert exit_.value.code == 0, command
        assert capsys.readouterr().out.startswith(f"usage: formation {command}"), command
