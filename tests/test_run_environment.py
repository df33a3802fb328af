"""``formation run`` and the ``FORMATION_ZENOH_*`` environment: secure mode, credentials, placement.

``FORMATION_ZENOH_SECURE=1`` once ran the team unprotected (the launcher was secure only by
``--secure``, ``--credentials`` or ``[bus] secure``), and ``_MODE``, ``_LISTEN``, ``_CONNECT``
were ignored. Now each is honoured as its flag or ``[bus]`` key, or refused in one line naming
it (formation.placement, bus.topology.security_of). Credentials given without ``--run-id`` were
refused ("credentials are for run X, not Y"): their run is the run now, for ``formation run``
and a hand-started plant, agent or recorder. Most tests check the launcher's decision
without starting anything; one short run checks that the children really run secure (their
links to the launcher carry their roles' certificates), on 127.0.0.1 with fresh ports.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from bus import keys
from bus.security import RunCredentials, common_name, team_roles
from bus.session import ENV_PREFIX, BusConfig, BusConfigError
from bus.topology import loopback_endpoint, process_config
from dashboards.recording import RecorderReport
from formation import summary as summary_mod
from formation.cli import main
from formation.launcher import Launcher, LaunchOptions, scenario_args
from formation.scenario import load

RUN = "env-run"
SECURE_BUS = BusConfig(secure=True)


@pytest.fixture(autouse=True)
def clean_env(monkeypatch):
    """Only what a test sets: none of the shell's FORMATION_ZENOH_* variables."""
    for name in ("MODE", "LISTEN", "CONNECT", "SECURE", "CREDENTIALS", "ROLE", "THREADS"):
        monkeypatch.delenv(ENV_PREFIX + name, raising=False)


@pytest.fixture(scope="module")
def creds(tmp_path_factory) -> RunCredentials:
    return RunCredentials.create(
        tmp_path_factory.mktemp("run") / "credentials", RUN, team_roles(3, recorder=True)
    )


def launcher(tmp_path: Path, duration: float = 0.5, overrides: dict | None = None,
             **kw) -> Launcher:  # fmt: skip
    """The launcher of a short paper run, as ``formation run`` makes it (nothing started)."""
    sc = load("paper", {"scenario.duration_s": duration, **(overrides or {})})
    opts = LaunchOptions(scenario_args(sc), 0, work_dir=str(tmp_path),
                         credentials_dir=str(tmp_path), **kw)  # fmt: skip
    return Launcher(sc, opts)


def env_of(monkeypatch, **variables: str) -> None:
    for name, value in variables.items():
        monkeypatch.setenv(ENV_PREFIX + name, value)


# --------------------------------------------------------------------------- secure mode


@pytest.mark.parametrize("value", ["1", "true"])
def test_the_environments_secure_makes_the_run_secure_as_the_flag_does(tmp_path, monkeypatch,
                                                                       value):  # fmt: skip
    by_flag = launcher(tmp_path / "flag", secure=True)
    env_of(monkeypatch, SECURE=value)
    by_env = launcher(tmp_path / "env")
    for la in (by_flag, by_env):
        assert la.secure and la.own_cfg.secure and la.own_cfg.credentials is not None
        assert la.own_cfg.credentials.role == keys.LAUNCHER
        assert la.bus_args[0] == "--connect" and la.bus_args[1].startswith("tls/")
        assert la.bus_args[2:] == ["--credentials", la.credentials]  # every child secure
        made = RunCredentials.load(la.credentials)  # made for the run, every role in it
        assert made.run_id == la.run_id and set(made.roles) >= set(la.roles())
    assert by_env.credentials.startswith(str(tmp_path / "env"))
    assert by_env.place.asked_by == (f"{ENV_PREFIX}SECURE=1",)


def test_the_environments_credentials_are_the_runs_as_the_flag_gives_them(tmp_path, monkeypatch,
                                                                          creds):  # fmt: skip
    env_of(monkeypatch, CREDENTIALS=str(creds.folder), ROLE="launcher")
    la = launcher(tmp_path, run_id=RUN)
    assert la.secure and la.credentials == str(creds.folder.resolve())
    assert la.bus_args[2:] == ["--credentials", str(creds.folder.resolve())]
    assert la.own_cfg.credentials is not None and la.own_cfg.credentials.role == "launcher"
    assert not (tmp_path / "credentials").exists()  # none made: the given ones are used
    # the same folder by flag and by variable: one run, no conflict
    assert launcher(tmp_path, run_id=RUN, credentials=str(creds.folder)).secure


@pytest.mark.parametrize(
    ("variables", "kw", "message"),
    [
        (
            {"SECURE": "0"},
            {"secure": True},
            "FORMATION_ZENOH_SECURE=0 but --secure asks for secure mode: unset one",
        ),
        ({"SECURE": "0"}, {"credentials": "CREDS"}, "FORMATION_ZENOH_SECURE=0 but --credentials"),
        (
            {"SECURE": "off"},
            {"overrides": {"bus.secure": True}},
            "FORMATION_ZENOH_SECURE=0 but [bus] secure = true asks for secure mode",
        ),
        (
            {"CREDENTIALS": "CREDS", "ROLE": "agent/1"},
            {},
            "FORMATION_ZENOH_ROLE=agent/1 but this process's role is launcher",
        ),
        (
            {"CREDENTIALS": "CREDS", "ROLE": "launcher"},
            {"credentials": "OTHER"},
            "but --credentials",
        ),
    ],
    ids=["secure-0-flag", "secure-0-credentials", "secure-0-scenario", "role", "two-folders"],
)
def test_secure_mode_asked_and_refused_at_once_is_a_conflict(tmp_path, monkeypatch, creds,
                                                             variables, kw, message):  # fmt: skip
    other = RunCredentials.create(tmp_path / "other", RUN, team_roles(3))
    where = {"CREDS": str(creds.folder), "OTHER": str(other.folder)}
    env_of(monkeypatch, **{k: where.get(v, v) for k, v in variables.items()})
    kw = {k: where.get(v, v) if isinstance(v, str) else v for k, v in kw.items()}
    with pytest.raises(BusConfigError) as err:
        launcher(tmp_path, run_id=RUN, **kw)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_a_hand_started_process_asked_for_secure_mode_never_joins_unprotected(monkeypatch,
                                                                              creds):  # fmt: skip
    """The plant, an agent or the recorder placed by --connect/--router/--listen: secure mode
    from FORMATION_ZENOH_SECURE or [bus] without credentials is refused (it joined plain), and
    FORMATION_ZENOH_CREDENTIALS with its own role makes it secure (it was ignored)."""
    hub = loopback_endpoint(secure=True)
    plain = loopback_endpoint()
    env_of(monkeypatch, SECURE="1")
    with pytest.raises(BusConfigError, match="^FORMATION_ZENOH_SECURE=1 asks for secure mode but "
                                             "this process has no credentials"):  # fmt: skip
        process_config(plain, None, None, None, role="plant")
    monkeypatch.delenv(ENV_PREFIX + "SECURE")
    with pytest.raises(BusConfigError, match=r"^\[bus\] secure = true asks for secure mode"):
        process_config(None, plain, None, SECURE_BUS, role="agent/1")
    env_of(monkeypatch, CREDENTIALS=str(creds.folder), ROLE="agent/1")
    cfg = process_config(hub, None, None, None, role="agent/1", run_id=RUN)
    assert cfg.secure and cfg.credentials is not None and cfg.credentials.role == "agent/1"
    with pytest.raises(BusConfigError, match="^FORMATION_ZENOH_ROLE=agent/1 but this process's "
                                             "role is agent/2"):  # fmt: skip
        process_config(hub, None, None, None, role="agent/2")


# --------------------------------------------------------------------------- the run id


@pytest.mark.parametrize("by", ["--credentials", "FORMATION_ZENOH_CREDENTIALS"])
def test_given_credentials_name_the_run_when_no_run_id_is_given(tmp_path, monkeypatch, creds,
                                                                by):  # fmt: skip
    """``formation run --credentials DIR`` (or the variable) without ``--run-id`` once made a
    new run id and then refused the credentials ("credentials are for run X, not Y"): the run
    is the one they are for (their credentials.json), for the launcher and every child."""
    if by == "--credentials":
        la = launcher(tmp_path, credentials=str(creds.folder))
    else:
        env_of(monkeypatch, CREDENTIALS=str(creds.folder), ROLE="launcher")
        la = launcher(tmp_path)
    assert la.run_id == RUN and la.credentials == str(creds.folder.resolve())
    assert la.own_cfg.credentials is not None and la.own_cfg.credentials.run_id == RUN
    for role in la.roles():
        argv = la._argv(role)
        assert argv[argv.index("--run-id") + 1] == RUN, role
    assert not (tmp_path / "credentials").exists()  # none made: the given ones are used


@pytest.mark.parametrize("command", ["plant", "agent", "record"])
def test_a_hand_started_process_without_run_id_is_in_its_credentials_run(tmp_path, monkeypatch,
                                                                         capsys, creds,
                                                                         command):  # fmt: skip
    """``formation plant|agent|record --credentials DIR`` needed ``--run-id`` as well (argparse
    refused it without): the run is the credentials' run, as for ``formation run``; without
    credentials ``--run-id`` is still needed, in one line."""
    from dashboards import recorder_process
    from formation import agent_node, plant_node

    seen: list[str] = []

    def node(scenario, *args):
        seen.append(args[-1].run_id)  # (scenario, opts) or (scenario, id, opts)
        return 0

    def recorder(scenario, run_id, out, **kw):
        seen.append(run_id)
        return RecorderReport(run_id, str(out), "stop", {})

    monkeypatch.setattr(plant_node, "run_plant", node)
    monkeypatch.setattr(agent_node, "run_agent", node)
    monkeypatch.setattr(recorder_process, "run_recorder_process", recorder)
    hub = loopback_endpoint(secure=True)
    argv = {
        "plant": ["plant", "paper", "--connect", hub],
        "agent": ["agent", "paper", "--id", "1", "--connect", hub],
        "record": ["record", "paper", "--connect", hub, "--out", str(tmp_path / "r.rrd")],
    }[command]
    assert main([*argv, "--credentials", str(creds.folder)]) == 0
    role = {"plant": "plant", "agent": "agent/1", "record": "recorder"}[command]
    env_of(monkeypatch, CREDENTIALS=str(creds.folder), ROLE=role)
    assert main(argv) == 0
    assert seen == [RUN, RUN]
    capsys.readouterr()
    monkeypatch.delenv(ENV_PREFIX + "CREDENTIALS")
    monkeypatch.delenv(ENV_PREFIX + "ROLE")
    plain = [loopback_endpoint() if a == hub else a for a in argv]
    assert main(plain) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"formation {command}: --run-id is required (or the run's credentials, which "
                   "name it: --credentials DIR, or FORMATION_ZENOH_CREDENTIALS with "
                   "FORMATION_ZENOH_ROLE)"]  # fmt: skip


@pytest.mark.parametrize("command", ["run", "plant", "agent", "record"])
def test_a_run_id_the_credentials_are_not_for_is_one_line_naming_both(tmp_path, capsys, creds,
                                                                     command):  # fmt: skip
    """A ``--run-id`` that is not the credentials' run is refused before anything joins."""
    hub = loopback_endpoint(secure=True)
    argv = {
        "run": ["run", "paper", "--out", str(tmp_path / "run"), "--no-record"],
        "plant": ["plant", "paper", "--connect", hub],
        "agent": ["agent", "paper", "--id", "1", "--connect", hub],
        "record": ["record", "paper", "--connect", hub, "--out", str(tmp_path / "r.rrd")],
    }[command]
    assert main([*argv, "--credentials", str(creds.folder), "--run-id", "other"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"formation {command}: credentials are for run {RUN!r}, not 'other'"]


# --------------------------------------------------------------------------- placement


def test_the_environments_placement_is_honoured_and_a_flag_wins(tmp_path, monkeypatch):
    router = loopback_endpoint()
    env_of(monkeypatch, MODE="client", CONNECT=router)
    la = launcher(tmp_path / "client")
    assert (la.router, la.bus_args) == (router, ["--router", router])
    assert la.own_cfg.mode == "client" and la.own_cfg.connect == (router,)
    flag = loopback_endpoint()
    assert launcher(tmp_path / "flag", router=flag).bus_args == ["--router", flag]
    monkeypatch.delenv(ENV_PREFIX + "MODE")
    monkeypatch.delenv(ENV_PREFIX + "CONNECT")
    hub = loopback_endpoint()
    env_of(monkeypatch, LISTEN=hub)
    la = launcher(tmp_path / "hub")
    assert (la.router, la.bus_args, la.own_cfg.listen) == (None, ["--connect", hub], (hub,))


@pytest.mark.parametrize(
    ("variables", "message"),
    [
        (
            {"CONNECT": "HUB"},
            "FORMATION_ZENOH_CONNECT is set but formation run places its "
            "processes itself (in peer mode it is the hub they connect to): "
            "use --router, or FORMATION_ZENOH_MODE=client",
        ),
        (
            {"MODE": "router", "LISTEN": "HUB"},
            "FORMATION_ZENOH_MODE=router is for `formation router`",
        ),
        (
            {"LISTEN": ""},
            "FORMATION_ZENOH_LISTEN: formation run's hub listens on one endpoint, got []",
        ),
        (
            {"MODE": "client", "CONNECT": "HUB,HUB2"},
            "FORMATION_ZENOH_CONNECT: formation run goes through one router",
        ),
    ],
    ids=["connect-peer", "mode-router", "listen-none", "two-routers"],
)
def test_a_placement_formation_run_cannot_take_is_refused_naming_it(tmp_path, monkeypatch,
                                                                    variables, message):  # fmt: skip
    where = {"HUB": loopback_endpoint(), "HUB2": loopback_endpoint()}
    env_of(monkeypatch, **{k: ",".join(where.get(p, p) for p in v.split(",")) if v else v
                           for k, v in variables.items()})  # fmt: skip
    with pytest.raises(BusConfigError) as err:
        launcher(tmp_path)
    assert str(err.value).startswith(message) and "\n" not in str(err.value)


BUS_CASES = [
    (
        {"bus.connect": ["HUB"]},
        "[bus] connect is set but formation run places its processes itself (in peer mode it is "
        'the hub they connect to): use --router, or [bus] mode = "client"',
    ),
    (
        {"bus.listen": ["HUB", "HUB2"]},
        "[bus] listen: formation run's hub listens on one endpoint, got ['HUB', 'HUB2']",
    ),
    ({"bus.listen": []}, "[bus] listen: formation run's hub listens on one endpoint, got []"),
    (
        {"bus.mode": "client", "bus.connect": ["HUB", "HUB2"]},
        "[bus] connect: formation run goes through one router, got ['HUB', 'HUB2']",
    ),
]


@pytest.mark.parametrize(("overrides", "message"), BUS_CASES,
                         ids=["connect-peer", "two-listens", "no-listen", "two-routers"])  # fmt: skip
def test_a_bus_table_formation_run_cannot_take_is_refused_naming_its_key(tmp_path, overrides,
                                                                         message):  # fmt: skip
    """The same placements the environment is refused for were silently taken from a
    scenario's [bus]: connect ignored in peer mode, the first of several listen endpoints or
    routers used. A process started by hand without flags still takes [bus] as it is."""
    where = {"HUB": loopback_endpoint(), "HUB2": loopback_endpoint()}
    overrides = {k: [where[e] for e in v] if isinstance(v, list) else v
                 for k, v in overrides.items()}  # fmt: skip
    for name, ep in where.items():
        message = message.replace(f"'{name}'", repr(ep))
    with pytest.raises(BusConfigError) as err:
        launcher(tmp_path, overrides=overrides)
    assert str(err.value) == message
    by_hand = process_config(None, None, None, load("paper", overrides).bus)
    listen = overrides.get("bus.listen")
    assert (by_hand.listen, by_hand.connect) == (
        None if listen is None else tuple(listen), tuple(overrides.get("bus.connect", ())))  # fmt: skip


@pytest.mark.parametrize("mode", ["processes", "inprocess"])
def test_a_misspelt_variable_is_refused_in_one_line_not_ignored(tmp_path, monkeypatch, capsys,
                                                                mode):  # fmt: skip
    env_of(monkeypatch, THREAD="1")  # FORMATION_ZENOH_THREADS was meant: it would do nothing
    with pytest.raises(BusConfigError, match="^FORMATION_ZENOH_THREAD: unknown variable "
                                             r"\(known: FORMATION_ZENOH_CONNECT, "):  # fmt: skip
        BusConfig.from_env()
    args = ["run", "paper", "--mode", mode, "--out", str(tmp_path / "run"), "--no-record"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "FORMATION_ZENOH_THREAD: unknown variable" in err[0], err
    assert "FORMATION_ZENOH_THREADS" in err[0] and not (tmp_path / "run").exists()


def test_a_bus_table_refused_by_formation_run_is_one_line_naming_the_key(tmp_path, capsys):
    scenario = tmp_path / "s.toml"
    paper = (Path(__file__).resolve().parent.parent / "scenarios" / "paper.toml").read_text()
    scenario.write_text(paper + f'\n[bus]\nconnect = ["{loopback_endpoint()}"]\n')
    assert main(["run", str(scenario), "--out", str(tmp_path / "run"), "--no-record"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("formation run: [bus] connect is set but"), err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    ("overrides", "variables", "kw", "message"),
    [
        (
            {"bus.listen": ["TCP"]}, {}, {"secure": True},
            "[bus] listen: secure mode accepts only tls/ endpoints, got 'TCP' (--secure asks "
            "for secure mode)",
        ),
        (
            {"bus.listen": ["TCP"]}, {"SECURE": "1"}, {},
            "[bus] listen: secure mode accepts only tls/ endpoints, got 'TCP' "
            "(FORMATION_ZENOH_SECURE=1 asks for secure mode)",
        ),
        (
            {}, {"LISTEN": "TCP"}, {"secure": True},
            "FORMATION_ZENOH_LISTEN: secure mode accepts only tls/ endpoints, got 'TCP' "
            "(--secure asks for secure mode)",
        ),
        (
            {"bus.secure": True}, {"LISTEN": "TCP"}, {},
            "FORMATION_ZENOH_LISTEN: secure mode accepts only tls/ endpoints, got 'TCP' "
            "([bus] secure = true asks for secure mode)",
        ),
        (
            {}, {"MODE": "client"}, {},
            "FORMATION_ZENOH_MODE: client mode needs a router endpoint to connect to",
        ),
        (
            {"bus.listen": ["TCP"]}, {"MODE": "client", "CONNECT": "TCP2"}, {},
            "[bus] listen: a client cannot listen; use peer or router mode (with "
            "FORMATION_ZENOH_MODE)",
        ),
        (
            {}, {}, {"secure": True, "router": "TCP"},
            "--router: secure mode accepts only tls/ endpoints, got 'TCP' (--secure asks for "
            "secure mode)",
        ),
        (
            {}, {"SECURE": "", "LISTEN": "TCP"}, {"secure": True},
            "FORMATION_ZENOH_SECURE: must be 0/1 or true/false, got '' (empty: unset it instead)",
        ),
    ],
    ids=["bus-listen-flag", "bus-listen-env", "env-listen-flag", "env-listen-bus",
         "client-no-router", "client-bus-listen", "router-flag", "secure-empty"],
)  # fmt: skip
def test_a_bus_value_refused_is_named_with_what_asked_for_it(tmp_path, monkeypatch, overrides,
                                                             variables, kw, message):  # fmt: skip
    """Such refusals once named the field only ("listen: secure mode accepts only tls/
    endpoints"; "env FORMATION_ZENOH_: connect: ..."), and an empty SECURE was read as 0 and
    reported as "FORMATION_ZENOH_SECURE=0 but --secure asks for secure mode"."""
    where = {"TCP": loopback_endpoint(), "TCP2": loopback_endpoint()}

    def put(v):
        return [where.get(e, e) for e in v] if isinstance(v, list) else where.get(v, v)

    env_of(monkeypatch, **{k: put(v) for k, v in variables.items()})
    kw = {k: put(v) for k, v in kw.items()}
    with pytest.raises(BusConfigError) as err:
        launcher(tmp_path, overrides={k: put(v) for k, v in overrides.items()}, **kw)
    assert str(err.value) == message.replace("'TCP'", repr(where["TCP"]))


# --------------------------------------------------------------------------- a real run


@pytest.mark.parametrize("by", ["SECURE", "CREDENTIALS", "--credentials"])
def test_a_run_made_secure_by_the_environment_is_secure_in_every_child(tmp_path, monkeypatch,
                                                                       creds, by):  # fmt: skip
    """Every child's link to the launcher authenticates with its role's certificate of the
    run's CA; the environment's tls/ LISTEN is the hub; the children, placed by flags, do not
    inherit the variables (ROLE=launcher would be refused by each); the summary says the run
    was secure and what asked for it. ``--credentials`` without ``--run-id``: the run is the
    one the credentials are for (it was refused before it started)."""
    hub = loopback_endpoint(secure=True)
    if by == "SECURE":
        env_of(monkeypatch, SECURE="1", LISTEN=hub)
        la, asked = launcher(tmp_path, duration=0.2), f"{ENV_PREFIX}SECURE=1"
    elif by == "CREDENTIALS":
        env_of(monkeypatch, CREDENTIALS=str(creds.folder), ROLE="launcher", LISTEN=hub)
        la, asked = launcher(tmp_path, duration=0.2, run_id=RUN), f"{ENV_PREFIX}CREDENTIALS"
    else:
        env_of(monkeypatch, LISTEN=hub)
        la, asked = launcher(tmp_path, duration=0.3, credentials=str(creds.folder)), by
        assert la.run_id == RUN
    seen: dict[str, set[str]] = {}

    def on_started(session, run_id):
        seen["links"] = {link.auth_identifier for link in session.info.links()}

    result = la.run(on_started=on_started)
    assert la.bus_args[:2] == ["--connect", hub]
    assert seen["links"] == {common_name(la.run_id, r) for r in la.roles()}
    procs = result.extra["processes"]
    assert all(code == 0 for code in procs["exit_codes"].values()), procs["exit_codes"]
    assert procs["run_id"] == la.run_id
    assert procs["secure"] is True and procs["credentials"] == la.credentials
    assert procs["secure_by"] == [asked]
    text = summary_mod.text(summary_mod.build(la.scenario, result, "processes", 0, "lockstep"))
    header, *rest = text.splitlines()
    assert "processes/lockstep, secure, seed 0" in header
    line = f"  secure: mutual TLS + access control (asked by {asked}); credentials {la.credentials}"
    assert line in rest


def test_credentials_made_in_a_temporary_folder_are_not_named_once_removed(monkeypatch):
    """A secure run without a work folder (formation.api.run, a sweep's runs) makes its
    credentials in a temporary folder removed at the end: the summary named that folder."""
    env_of(monkeypatch, SECURE="1", LISTEN=loopback_endpoint(secure=True))
    sc = load("paper", {"scenario.duration_s": 0.2})
    la = Launcher(sc, LaunchOptions(scenario_args(sc), 0))
    result = la.run()
    procs = result.extra["processes"]
    assert procs["secure"] is True and procs["credentials"] is None
    assert not Path(la.credentials).exists()  # removed with the run's temporary folder
    text = summary_mod.text(summary_mod.build(sc, result, "processes", 0, "lockstep"))
    assert "; credentials made for the run, removed with it" in text


@pytest.mark.parametrize("flag", ["--connect", "--router", "--listen"])
def test_a_hand_started_processs_plain_endpoint_in_secure_mode_names_its_flag(creds, flag):
    """The refusal was "connect: secure mode accepts only tls/ endpoints", naming neither the
    flag nor what asked for secure mode."""
    plain = loopback_endpoint()
    ends = [plain if f == flag else None for f in ("--connect", "--router", "--listen")]
    with pytest.raises(BusConfigError) as err:
        process_config(*ends, None, str(creds.folder), role="plant", run_id=RUN)
    assert str(err.value) == (f"{flag}: secure mode accepts only tls/ endpoints, got "
                              f"{plain!r} (--credentials asks for secure mode)")  # fmt: skip
