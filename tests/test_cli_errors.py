"""Bad input: one clear line on stderr and exit code 2, never a traceback (issue: hardening)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from formation.cli import main


@pytest.fixture
def files(tmp_path):
    (tmp_path / "bin.toml").write_bytes(b"\xff\xfe\x00\x01binary")
    (tmp_path / "bad.toml").write_text("[scenario\n")
    (tmp_path / "folder").mkdir()
    return tmp_path


SHORT = ["run", "paper", "--mode", "inprocess", "--duration", "0.2"]  # fast if not refused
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
        ["run", "paper", "--attach", "--run-id", "R1", "--crash", "1@1+1", "--duration", "2"],
        "scheduled crashes and pauses need the launcher",
    ),
    # once accepted and ignored (a 0.35 s "realtime" run, "clock": null in its summary)
    ([*SHORT, "--clock", "realtime"], "--clock realtime: an in-process run is lock-step by "),
    ([*SHORT, "--set", "runtime.clock=realtime"], "--set runtime.clock=realtime: an in-process"),
    # once ignored --record / --view without a word
    (
        [*SHORT, "--no-record", "--record", "{tmp}/x.rrd"],
        "--no-record and --record: --record names the recording --no-record skips",
    ),
    ([*SHORT, "--view"], "--no-record and --view: there is no recording to view"),
    # once refused only after the run, its summary and history lost (IsADirectoryError,
    # FileExistsError), or with the folder's OS error
    ([*SHORT, "--summary", "{tmp}/folder"], "--summary {tmp}/folder: is a folder, not a file"),
    ([*SHORT, "--plots", "{tmp}/bad.toml"], "--plots {tmp}/bad.toml: is a file, not a folder"),
    ([*SHORT, "--out", "{tmp}/bad.toml"], "--out {tmp}/bad.toml: is a file, not a folder"),
    (
        [*SHORT, "--plots", "{tmp}", "--out", "{tmp}/r", "--summary", "{tmp}/trajectories.png"],
        "--summary and --plots: both would write {tmp}/trajectories.png",
    ),
    (
        [*SHORT, "--out", "{tmp}/r", "--record", "{tmp}/r/history.npz"],
        "--out and --record: both would write {tmp}/r/history.npz",
    ),
]


@pytest.mark.parametrize(
    ("argv", "message"), CASES, ids=lambda v: " ".join(v) if isinstance(v, list) else None
)
def test_bad_input_is_one_line(files, capsys, argv, message):
    argv = [a.replace("{tmp}", str(files)) for a in argv]
    message = message.replace("{tmp}", str(files.resolve()))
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
    assert not (files / "r").exists()  # a run that failed before writing leaves no folder


def test_a_bad_environment_variable_is_refused(files, capsys, monkeypatch):
    monkeypatch.setenv("FORMATION_ZENOH_MODE", "hyper")
    assert main(["run", "paper", "--out", str(files / "e"), "--no-record"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["formation run: FORMATION_ZENOH_MODE: must be one of ('peer', 'client', "
                   "'router'), got 'hyper'"]  # fmt: skip


def test_formation_check_refuses_the_bad_environment_formation_run_would(capsys, monkeypatch):
    monkeypatch.setenv("FORMATION_ZENOH_MODE", "client")  # nothing to connect to
    assert main(["check", "paper"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["formation check: FORMATION_ZENOH_MODE: client mode needs a router endpoint "
                   "to connect to"]  # fmt: skip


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


def _router(variables: dict[str, str], *flags: str) -> subprocess.CompletedProcess:
    """``formation router`` on a fresh loopback port with only ``variables`` of the
    FORMATION_ZENOH_* family; a router that starts is ended (rc None, READY on stdout)."""
    from bus.topology import loopback_endpoint

    env = {k: v for k, v in os.environ.items() if not k.startswith("FORMATION_ZENOH_")}
    env.update({"FORMATION_ZENOH_" + k: v for k, v in variables.items()})
    argv = [sys.executable, "-m", "formation.cli", "router", loopback_endpoint(), *flags]
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip
    try:
        out, err = proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:  # it runs: READY printed, the variable taken
        proc.terminate()
        out, err = proc.communicate()
        return subprocess.CompletedProcess(argv, None, out, err)  # type: ignore[arg-type]
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


ROUTER_CASES = [
    ({"LEASE_MS": "soon"}, "FORMATION_ZENOH_LEASE_MS: must be an integer, got 'soon'"),
    ({"LOWLATENCY": "maybe"}, "FORMATION_ZENOH_LOWLATENCY: must be 0/1 or true/false, got 'maybe'"),
    (
        {"MODE": "bogus"},
        "FORMATION_ZENOH_MODE: must be one of ('peer', 'client', 'router'), got 'bogus'",
    ),
    (
        {"MODE": "client"},
        "FORMATION_ZENOH_MODE=client: formation router is a router; unset it for this command",
    ),
    (
        {"LISTEN": "tcp/127.0.0.1:7"},
        "FORMATION_ZENOH_LISTEN: formation router listens on its argument (e.g. "
        "tcp/127.0.0.1:7447); unset it for this command",
    ),
    (
        {"CONNECT": "tcp/127.0.0.1:7"},
        "FORMATION_ZENOH_CONNECT: formation router connects to no one (its clients connect to "
        "it); unset it for this command",
    ),
]


@pytest.mark.parametrize(("variables", "message"), ROUTER_CASES,
                         ids=["lease", "lowlatency", "mode-bogus", "mode-client", "listen",
                              "connect"])  # fmt: skip
def test_a_router_refuses_a_variable_it_cannot_take_in_one_line(variables, message):
    """``formation router`` read only _THREADS and secure mode's variables: a bad _LEASE_MS,
    _LOWLATENCY or _MODE, or a _LISTEN/_CONNECT it does not use, printed READY all the same."""
    proc = _router(variables)
    assert proc.returncode == 2 and "READY" not in proc.stdout, (proc.returncode, proc.stderr)
    assert proc.stderr.strip().splitlines() == [f"formation router: {message}"]


def test_a_router_takes_the_environments_tuning_and_its_flag_wins():
    """_LEASE_MS (unless --lease-ms), _LOWLATENCY and _SHARED_MEMORY reach the router's
    configuration as every process's (its lease was --lease-ms's default, 1000 ms)."""
    from bus.router import router_bus
    from bus.topology import loopback_endpoint

    ep = loopback_endpoint()
    env = {"FORMATION_ZENOH_LEASE_MS": "2500", "FORMATION_ZENOH_LOWLATENCY": "1",
           "FORMATION_ZENOH_SHARED_MEMORY": "1", "FORMATION_ZENOH_MODE": "router"}  # fmt: skip
    cfg = router_bus(ep, env=env)
    assert (cfg.mode, cfg.listen, cfg.lease_ms, cfg.lowlatency, cfg.shared_memory) == (
        "router", (ep,), 2500, True, True)  # fmt: skip
    assert router_bus(ep, lease_ms=1500, env=env).lease_ms == 1500  # the flag wins
    assert router_bus(ep, env={}).lease_ms == 1000
    assert _router({"LEASE_MS": "2500"}).stdout.strip() == "READY"  # and it runs


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ([], "formation record: --run-id is required (or the run's credentials, which name it: "
             "--credentials DIR, or FORMATION_ZENOH_CREDENTIALS with FORMATION_ZENOH_ROLE)"),
        (["--run-id", "a/b*"], "formation record: run id must match"),
        (["--credentials", "{tmp}/folder"], "formation record: "),
    ],
    ids=["no-run-id", "bad-run-id", "not-credentials"],
)  # fmt: skip
def test_the_recorder_as_a_module_refuses_in_one_line(files, capsys, monkeypatch, extra,
                                                      message):  # fmt: skip
    """``python -m dashboards.recorder_process`` without --run-id nor credentials raised
    BusConfigError out of main (a traceback): it is one line and exit code 2, as
    ``formation record``."""
    from bus.topology import loopback_endpoint
    from dashboards import recorder_process

    for name in ("SECURE", "CREDENTIALS", "ROLE"):
        monkeypatch.delenv("FORMATION_ZENOH_" + name, raising=False)
    hub = loopback_endpoint()
    argv = ["paper", "--connect", hub, "--out", str(files / "r.rrd"),
            *(a.replace("{tmp}", str(files)) for a in extra)]  # fmt: skip
    assert recorder_process.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(message), err


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--secure"], "--secure: an in-process run has no bus to secure; use --mode processes"),
        (["--credentials", "{tmp}"], "--credentials: an in-process run has no bus to secure"),
        (["--router", "tcp/127.0.0.1:7447"], "--router: an in-process run has no bus to place"),
        (["--attach"], "--attach: an in-process run has no bus to place"),
        (["--run-id", "r1", "--no-record"], "--run-id: an in-process run without a recording"),
    ],
    ids=["secure", "credentials", "router", "attach", "run-id"],
)
def test_bus_flags_of_an_in_process_run_are_refused(files, capsys, monkeypatch, flags, message):
    """``--mode inprocess --secure`` (or --credentials, --router, --attach) ran unprotected
    and said nothing; even FORMATION_ZENOH_SECURE=0 with --secure ran, which processes mode
    refuses. Refused before the run folder is made."""
    from formation import cli

    monkeypatch.setenv("FORMATION_ZENOH_SECURE", "0")
    monkeypatch.setattr(cli, "_run_drawing", lambda *a: 0)  # the decision only
    out = files / "never"
    flags = [f.replace("{tmp}", str(files)) for f in flags]
    assert main(["run", "paper", "--mode", "inprocess", "--out", str(out), *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"formation run: {message}"), err
    assert not out.exists()


def test_an_in_process_run_says_the_bus_variables_are_not_used(files, capsys, monkeypatch):
    """A shell-wide FORMATION_ZENOH_SECURE=1 (or any of the family) is not refused for an
    in-process run, which has no bus: it says once that they are not used (it said nothing).
    A bad value is still refused (main checks every variable)."""
    from formation import cli

    monkeypatch.setattr(cli, "_run_drawing", lambda *a: 0)
    for name in [k for k in os.environ if k.startswith("FORMATION_ZENOH_")]:
        monkeypatch.delenv(name)
    monkeypatch.setenv("FORMATION_ZENOH_SECURE", "1")
    monkeypatch.setenv("FORMATION_ZENOH_LEASE_MS", "2500")
    assert main(["run", "paper", "--mode", "inprocess", "--out", str(files / "i")]) == 0
    assert capsys.readouterr().err.strip().splitlines() == [
        "formation run: FORMATION_ZENOH_LEASE_MS, FORMATION_ZENOH_SECURE: not used, an "
        "in-process run has no bus (--mode processes uses them)"
    ]
    bus = files / "bus.toml"  # a [bus] table does nothing either (it said nothing)
    paper = (Path(__file__).resolve().parent.parent / "scenarios" / "paper.toml").read_text()
    bus.write_text(paper + "\n[bus]\nthreads = 2\n")
    monkeypatch.delenv("FORMATION_ZENOH_SECURE")
    assert main(["run", str(bus), "--mode", "inprocess", "--out", str(files / "b")]) == 0
    assert capsys.readouterr().err.strip().splitlines() == [
        "formation run: FORMATION_ZENOH_LEASE_MS, the scenario's [bus] table: not used, an "
        "in-process run has no bus (--mode processes uses them)"
    ]
    monkeypatch.setenv("FORMATION_ZENOH_SECURE", "")
    assert main(["run", "paper", "--mode", "inprocess", "--out", str(files / "i")]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "formation run: FORMATION_ZENOH_SECURE: must be 0/1 or true/false, got '' (empty: unset "
        "it instead)"
    ]


@pytest.mark.parametrize(
    ("variables", "flags", "message"),
    [
        ({"CONNECT": "tcp/127.0.0.1:7447"}, [], "FORMATION_ZENOH_CONNECT is set but"),
        ({"LEASE_MS": "soon"}, [], "FORMATION_ZENOH_LEASE_MS: must be an integer"),
        ({}, ["--credentials", "{tmp}/folder"], ""),
        ({"SECURE": "1", "MODE": "client", "CONNECT": "tls/127.0.0.1:7447"}, [],
         "a secure run through a router needs --credentials"),
    ],
    ids=["placement", "tuning", "not-credentials", "secure-router"],
)  # fmt: skip
def test_a_run_refused_for_its_bus_leaves_no_run_folder(files, capsys, monkeypatch, variables,
                                                        flags, message):  # fmt: skip
    """The environment's placement and security were decided by the launcher, after the run
    folder was made and the figure worker started: a refusal left an empty folder."""
    from dashboards import figure_worker

    for name in [k for k in os.environ if k.startswith("FORMATION_ZENOH_")]:
        monkeypatch.delenv(name)
    for name, value in variables.items():
        monkeypatch.setenv("FORMATION_ZENOH_" + name, value)

    def no_figures():
        raise AssertionError("the figure worker started before the bus was decided")

    monkeypatch.setattr(figure_worker, "figure_drawer", no_figures)
    out = files / "run"
    flags = [f.replace("{tmp}", str(files)) for f in flags]
    assert main(["run", "paper", "--out", str(out), "--no-record", *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"formation run: {message}"), err
    assert not out.exists()


def test_an_in_process_recording_is_of_the_run_id_given(files, capsys):
    """``--mode inprocess --run-id R`` recorded under a new run id (the flag did nothing)."""
    import json

    out = files / "rec"
    args = ["run", "paper", "--mode", "inprocess", "--duration", "0.2", "--run-id", "given-1",
            "--out", str(out), "--quiet"]  # fmt: skip
    assert main(args) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["recording"]["run_id"] == "given-1"
    assert summary["recording"]["complete"] is True


@pytest.mark.parametrize("flag", [["--record", "x.rrd"], ["--view"]])
def test_attach_refuses_a_recording_it_would_not_make(files, capsys, flag):
    """An attached run starts no process, the recorder neither: --record was accepted and
    no recording was written, without a word."""
    out = files / "attached"
    argv = ["run", "paper", "--attach", "--run-id", "R9", "--duration", "1", "--out", str(out)]
    assert main([*argv, *flag]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"formation run: {flag[0]} and --attach: ")
    assert "formation record --run-id ID" in err[0] and not out.exists()


def test_attach_without_a_run_id_is_refused_before_it_waits(files, capsys, monkeypatch):
    """``--attach`` without --run-id made a new run id that no process started by hand can
    have, then waited out the start-up timeout: "not ready: ... (agent/0: ; agent/1: ; ...)"."""
    from formation import launcher

    def no_launch(*args, **kwargs):
        raise AssertionError("the launcher was called")

    monkeypatch.setattr(launcher, "run_processes", no_launch)
    for name in ("SECURE", "CREDENTIALS", "ROLE"):
        monkeypatch.delenv("FORMATION_ZENOH_" + name, raising=False)
    out = files / "attach"
    assert main(["run", "paper", "--attach", "--duration", "2", "--no-record", "--out",
                 str(out)]) == 2  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["formation run: --attach: give the --run-id the plant and agents were "
                   "started with (or the run's --credentials, which name it)"], err  # fmt: skip
    assert not out.exists()


SWEEP_RUN_FLAGS = [["--no-report"], ["--out", "{tmp}/else"], ["--seeds", "0"],
                   ["--duration", "2"], ["--workers", "2"], ["--scheduler", "tcp://h:8786"],
                   ["--retry-failed"]]  # fmt: skip


@pytest.mark.parametrize("flags", SWEEP_RUN_FLAGS, ids=lambda f: f[0])
def test_sweep_report_refuses_the_flags_of_a_sweep_run(files, capsys, flags):
    """``formation sweep --report DIR`` took every run flag and ignored it (with --no-report
    it still wrote report.md)."""
    flags = [f.replace("{tmp}", str(files)) for f in flags]
    assert main(["sweep", "--report", str(files / "folder"), *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"formation sweep: --report DIR only rebuilds DIR's report from its table: "
        f"{flags[0]} is for running a sweep; give no experiment flags with it"
    ], err
    assert not (files / "folder" / "report.md").exists()
    assert main(["sweep", "--report", str(files / "folder"), "--no-report", "--seeds", "2"]) == 2
    assert "--seeds, --no-report are for running a sweep" in capsys.readouterr().err
