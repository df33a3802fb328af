"""bus.keys and bus.session configuration (no network)."""

from __future__ import annotations

import json
import socket

import pytest

from bus import keys
from bus.router import router_config
from bus.runtime import zenoh_runtime
from bus.session import ENV_PREFIX, BusConfig, BusConfigError
from bus.topology import (
    client_config,
    free_tcp_port,
    hub_config,
    member_config,
    process_config,
    tuning_of,
)


def test_keys_are_namespaced_by_run() -> None:
    assert keys.sensor("r1", 3) == "formation/r1/sensor/3"
    assert keys.command("r1", 0) == "formation/r1/command/0"
    assert keys.share("r1", 12) == "formation/r1/share/12"
    assert keys.control("r1", "plant") == "formation/r1/control/plant"
    assert keys.telemetry("r1", 2) == "formation/r1/telemetry/2"
    assert keys.alive("r1", "agent/4") == "formation/r1/alive/agent/4"
    assert keys.alive("r1", keys.agent_role(4)) == "formation/r1/alive/agent/4"
    assert keys.any_share("r1") == "formation/r1/share/*"
    assert keys.any_alive("r1") == "formation/r1/alive/**"
    assert keys.everything("r1") == "formation/r1/**"


def test_parse_gets_the_sender_back() -> None:
    assert keys.parse(keys.share("run-7", 12)) == keys.KeyInfo("run-7", keys.Channel.SHARE, 12)
    assert keys.sender_of(keys.control("x", "launcher")) == "launcher"
    assert keys.sender_of(keys.command("x", 0)) == 0
    assert keys.parse(keys.alive("x", "agent/2")).sender == "agent/2"
    assert keys.parse(keys.alive("x", "recorder")).sender == "recorder"


@pytest.mark.parametrize(
    "bad",
    [
        "other/r/share/1",
        "formation/r/share",
        "formation/r/radio/1",
        "formation/r/share/1/2",
        "formation/r/share/Bob",
        "formation/r*/share/1",
        "formation/r/alive/agent/x",
    ],
)
def test_parse_rejects_foreign_keys(bad: str) -> None:
    with pytest.raises(keys.BusKeyError):
        keys.parse(bad)


@pytest.mark.parametrize("run", ["", "a/b", "a*", "$x", "a b", "-lead", "x" * 65])
def test_bad_run_ids_are_refused(run: str) -> None:
    with pytest.raises(keys.BusKeyError):
        keys.share(run, 0)


@pytest.mark.parametrize("who", [-1, True, "Plant", "a/b", "", 1.5])
def test_bad_ids_are_refused(who) -> None:
    with pytest.raises(keys.BusKeyError):
        keys.control("r", who)


def test_new_run_ids_are_valid_and_distinct() -> None:
    a, b = keys.new_run_id(), keys.new_run_id()
    assert a != b and keys.check_run(a) == a


def test_control_sender_numbers_match_messages() -> None:
    assert keys.control_sender_id("plant") == -1
    assert keys.control_sender_id("launcher") == -2
    assert keys.control_sender_id(3) == 3


def zenoh_json(cfg: BusConfig, key: str):
    return json.loads(cfg.to_zenoh().get_json(key))


def test_default_peer_listens_on_loopback_only_and_never_multicasts() -> None:
    cfg = BusConfig()
    assert cfg.mode == "peer" and cfg.listen_endpoints == ("tcp/127.0.0.1:0",)
    assert zenoh_json(cfg, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert zenoh_json(cfg, "scouting/multicast/enabled") is False
    assert zenoh_json(cfg, "scouting/gossip/enabled") is True
    assert zenoh_json(cfg, "transport/link/tx/lease") == 1000
    assert zenoh_json(cfg, "transport/unicast/lowlatency") is False
    assert zenoh_json(cfg, "transport/shared_memory/enabled") is False  # 17.7 MB RSS each


def test_shared_memory_is_asked_for_by_scenario_or_environment() -> None:
    assert zenoh_json(BusConfig(shared_memory=True), "transport/shared_memory/enabled") is True
    assert BusConfig.resolve({"shared_memory": True}).shared_memory
    assert BusConfig.from_env({ENV_PREFIX + "SHARED_MEMORY": "1"}).shared_memory
    with pytest.raises(BusConfigError, match="bus.shared_memory: must be true or false"):
        BusConfig.resolve({"shared_memory": "yes"})
    from formation.scenario import load  # the [bus] table of a scenario file

    bus = load("paper", {"bus.shared_memory": True}).bus
    assert bus is not None and bus.shared_memory


def test_threads_set_zenohs_runtime_and_are_checked() -> None:
    """BusConfig.threads: Zenoh's receive, accept, application and network work on that many
    threads (the ZENOH_RUNTIME it sets), transmit on its own; 0 leaves Zenoh's runtimes."""
    assert BusConfig().threads == 1
    one = zenoh_runtime(1)
    assert one is not None and one.startswith("(rx: (worker_threads: 1)")
    assert all(f"{name}: (handover: rx)" in one for name in ("app", "acc", "net"))
    assert "tx" not in one  # a receive blocked on a full transmit queue must not wait on itself
    assert zenoh_runtime(0) is None and "worker_threads: 3" in str(zenoh_runtime(3))
    assert BusConfig.resolve({"threads": 2}).threads == 2
    assert BusConfig.from_env({ENV_PREFIX + "THREADS": "0"}).threads == 0
    assert BusConfig.from_env(BusConfig(threads=4).to_env()).threads == 4
    with pytest.raises(BusConfigError, match="bus.threads: must be an integer"):
        BusConfig.resolve({"threads": "many"})
    with pytest.raises(BusConfigError, match=ENV_PREFIX + "THREADS: must be an integer"):
        BusConfig.from_env({ENV_PREFIX + "THREADS": "many"})
    with pytest.raises(BusConfigError, match="threads: must be 0"):
        BusConfig(threads=65)
    from formation.scenario import ScenarioError, load

    bus = load("paper", {"bus.threads": 3}).bus
    assert bus is not None and bus.threads == 3
    with pytest.raises(ScenarioError, match=r"paper.toml: bus.threads"):
        load("paper", {"bus.threads": -1})


def test_the_environments_threads_reach_every_process_of_a_run(monkeypatch) -> None:
    """FORMATION_ZENOH_THREADS wins over a scenario's [bus] threads, and applies without one:
    the launcher, the plant, the agents and the recorder all take it (tuning_of)."""
    hub = "tcp/127.0.0.1:7000"
    monkeypatch.setenv(ENV_PREFIX + "THREADS", "0")
    for base in (None, BusConfig(threads=3)):
        kinds = ((hub, None, None), (None, hub, None), (None, None, hub))
        assert {process_config(*ends, base).threads for ends in kinds} == {0}
    monkeypatch.setenv(ENV_PREFIX + "THREADS", "several")
    with pytest.raises(BusConfigError, match=ENV_PREFIX + "THREADS: must be an integer"):
        process_config(hub, None, None, None)


FLAG_KINDS = (  # (connect, router, listen): a member, a router's client, the hub
    ("tcp/127.0.0.1:7000", None, None),
    (None, "tcp/127.0.0.1:7000", None),
    (None, None, "tcp/127.0.0.1:7000"),
)


@pytest.mark.parametrize(
    "base", [None, BusConfig(lease_ms=3000, lowlatency=False, shared_memory=True)]
)
def test_the_environments_tuning_reaches_every_process_of_a_run(monkeypatch, base) -> None:
    """FORMATION_ZENOH_LEASE_MS and the switches (LOWLATENCY, SHARED_MEMORY) win over a
    scenario's [bus] and apply without one, whatever a process's flags: the lease and the
    transports were the base's (or the defaults) although BusConfig.resolve let them win."""
    monkeypatch.delenv(ENV_PREFIX + "THREADS", raising=False)
    monkeypatch.setenv(ENV_PREFIX + "LEASE_MS", "2500")
    monkeypatch.setenv(ENV_PREFIX + "LOWLATENCY", "1")
    monkeypatch.setenv(ENV_PREFIX + "SHARED_MEMORY", "0")
    for ends in FLAG_KINDS:
        cfg = process_config(*ends, base)
        assert (cfg.lease_ms, cfg.lowlatency, cfg.shared_memory) == (2500, True, False), ends
        assert zenoh_json(cfg, "transport/link/tx/lease") == 2500
        assert zenoh_json(cfg, "transport/unicast/lowlatency") is True
    assert tuning_of(base) == {"lease_ms": 2500, "lowlatency": True, "shared_memory": False,
                               "threads": 1}  # fmt: skip
    # what the environment leaves unset is still the base's (or the default)
    monkeypatch.delenv(ENV_PREFIX + "SHARED_MEMORY")
    want = base.shared_memory if base is not None else BusConfig.shared_memory
    assert {process_config(*ends, base).shared_memory for ends in FLAG_KINDS} == {want}


@pytest.mark.parametrize(
    ("name", "value", "message"),
    [
        ("LEASE_MS", "soon", "LEASE_MS: must be an integer, got 'soon'"),
        ("LEASE_MS", "50", "LEASE_MS: must be >= 100, got 50"),
        ("LOWLATENCY", "maybe", "LOWLATENCY: must be 0/1 or true/false, got 'maybe'"),
        ("SHARED_MEMORY", "2", "SHARED_MEMORY: must be 0/1 or true/false, got '2'"),
        ("THREADS", "99", "THREADS: must be 0 (Zenoh's default) to 64, got 99"),
    ],
)
@pytest.mark.parametrize("base", [None, BusConfig(lease_ms=3000)])
def test_a_bad_tuning_variable_is_refused_naming_it(monkeypatch, base, name, value,
                                                    message) -> None:  # fmt: skip
    """Once ignored without a [bus] table (and overridden by one), a bad value is now an
    error for every process, the variable named, one line."""
    monkeypatch.setenv(ENV_PREFIX + name, value)
    for ends in FLAG_KINDS:
        with pytest.raises(BusConfigError) as err:
            process_config(*ends, base)
        assert str(err.value) == ENV_PREFIX + message, ends


def test_lowlatency_turns_qos_off() -> None:
    cfg = BusConfig(lowlatency=True)
    assert zenoh_json(cfg, "transport/unicast/lowlatency") is True
    assert zenoh_json(cfg, "transport/unicast/qos/enabled") is False


def test_topology_helpers() -> None:
    ep = "tcp/127.0.0.1:7447"
    assert hub_config(ep).listen_endpoints == (ep,)
    assert member_config(ep).connect == (ep,)
    assert member_config(ep).listen_endpoints == ("tcp/127.0.0.1:0",)
    assert client_config(ep).listen_endpoints == ()
    assert zenoh_json(router_config(ep), "mode") == "router"


@pytest.mark.parametrize("listen", ["tcp/0.0.0.0:7447", "tcp/[::]:7447", "udp/0.0.0.0:1"])
def test_listening_on_all_interfaces_is_refused(listen: str) -> None:
    with pytest.raises(BusConfigError, match="all interfaces"):
        BusConfig(listen=(listen,))


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"mode": "mesh"}, "mode: must be one of"),
        ({"lease_ms": 10}, "lease_ms: must be >= 100"),
        ({"connect": ("127.0.0.1:7447",)}, "connect: endpoint must look like"),
        ({"mode": "client"}, "connect: client mode needs a router"),
        (
            {"mode": "client", "connect": ("tcp/127.0.0.1:1",), "listen": ("tcp/127.0.0.1:2",)},
            "listen: a client cannot listen",
        ),
        ({"mode": "router"}, "listen: router mode needs"),
    ],
)
def test_bad_config_is_refused_with_the_field_named(kw: dict, message: str) -> None:
    with pytest.raises(BusConfigError, match="^" + message):
        BusConfig(**kw)


def test_from_dict_reads_a_scenario_section() -> None:
    cfg = BusConfig.from_dict(
        {"mode": "client", "connect": "tcp/127.0.0.1:7000", "lease_ms": 2000, "lowlatency": True}
    )
    assert cfg.mode == "client" and cfg.connect == ("tcp/127.0.0.1:7000",)
    assert cfg.lease_ms == 2000 and cfg.lowlatency


@pytest.mark.parametrize(
    ("section", "message"),
    [
        ({"lease": 5}, "bus.lease: unknown key"),
        ({"lease_ms": "5"}, "bus.lease_ms: must be an integer"),
        ({"lowlatency": 1}, "bus.lowlatency: must be true or false"),
        ({"connect": [7447]}, "bus.connect: must be a list of endpoint strings"),
        ({"listen": ["tcp/0.0.0.0:7447"]}, "bus: listen: 'tcp/0.0.0.0:7447' listens on all"),
    ],
)
def test_from_dict_errors_name_the_key(section: dict, message: str) -> None:
    with pytest.raises(BusConfigError) as err:
        BusConfig.from_dict(section)
    assert str(err.value).startswith(message), str(err.value)


def test_env_overrides_scenario_and_round_trips() -> None:
    env = {
        ENV_PREFIX + "CONNECT": "tcp/127.0.0.1:9001, tcp/127.0.0.1:9002",
        ENV_PREFIX + "LEASE_MS": "750",
        ENV_PREFIX + "LISTEN": "",
    }
    cfg = BusConfig.resolve({"lease_ms": 3000, "lowlatency": True}, env)
    assert cfg.connect == ("tcp/127.0.0.1:9001", "tcp/127.0.0.1:9002")
    assert cfg.lease_ms == 750 and cfg.lowlatency and cfg.listen == ()
    assert BusConfig.from_env(cfg.to_env()) == cfg
    with pytest.raises(BusConfigError, match=ENV_PREFIX + "LEASE_MS: must be an integer"):
        BusConfig.from_env({ENV_PREFIX + "LEASE_MS": "soon"})
    assert BusConfig.from_env({}) == BusConfig()


def test_free_tcp_port_is_bindable_on_loopback() -> None:
    port = free_tcp_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))
    assert len({free_tcp_port() for _ in range(5)}) > 1


def test_every_process_of_a_run_takes_the_bases_tuning_whatever_its_flags() -> None:
    """The plant, the agents and the recorder resolve their configuration the same way
    (the recorder once dropped the scenario's lease and low-latency transport)."""
    base = BusConfig(lease_ms=2500, lowlatency=True, shared_memory=True)
    hub = "tcp/127.0.0.1:7000"
    member = process_config(hub, None, None, base)
    client = process_config(None, hub, None, base)
    owner = process_config(None, None, hub, base)
    assert (member.mode, member.connect) == ("peer", (hub,))
    assert (client.mode, client.connect) == ("client", (hub,))
    assert owner.listen == (hub,)
    for cfg in (member, client, owner):
        assert (cfg.lease_ms, cfg.lowlatency, cfg.shared_memory) == (2500, True, True)
    threads = BusConfig(threads=3)
    assert {process_config(*ends, threads).threads for ends in
            ((hub, None, None), (None, hub, None), (None, None, hub))} == {3}  # fmt: skip
    assert process_config(hub, None, None, None).lease_ms == BusConfig().lease_ms
    with pytest.raises(BusConfigError, match="role"):
        process_config(hub, None, None, base, credentials="/nowhere")


@pytest.mark.parametrize(
    ("variables", "message"),
    [
        ({"MODE": "client"}, "MODE: client mode needs a router endpoint to connect to"),
        (
            {"MODE": "client", "CONNECT": "tcp/127.0.0.1:7000", "LISTEN": "tcp/127.0.0.1:7001"},
            "LISTEN: a client cannot listen; use peer or router mode (with "
            "FORMATION_ZENOH_MODE)",
        ),
        ({"LISTEN": "tls/127.0.0.1:7001"}, "LISTEN: 'tls/127.0.0.1:7001' is a TLS endpoint"),
        ({"CONNECT": "7000"}, "CONNECT: endpoint must look like tcp/127.0.0.1:7447"),
        ({"MODE": "mesh"}, "MODE: must be one of ('peer', 'client', 'router'), got 'mesh'"),
        ({"SECURE": ""}, "SECURE: must be 0/1 or true/false, got '' (empty: unset it instead)"),
        ({"LOWLATENCY": " "}, "LOWLATENCY: must be 0/1 or true/false, got ' ' (empty: unset it"),
        ({"CREDENTIALS": ""}, "CREDENTIALS is set but empty: give it a value, or unset it"),
        ({"ROLE": ""}, "ROLE is set but empty: give it a value, or unset it"),
    ],
    ids=["client-no-router", "client-listens", "tls-plain", "connect", "mode", "secure-empty",
         "lowlatency-empty", "credentials-empty", "role-empty"],
)  # fmt: skip
def test_the_environments_refusals_name_the_variables(variables, message) -> None:
    """They said "env FORMATION_ZENOH_: connect: ..." (which variable?), and an empty SECURE,
    LOWLATENCY or SHARED_MEMORY was read as 0, an empty CREDENTIALS and ROLE as unset."""
    env = {ENV_PREFIX + k: v for k, v in variables.items()}
    with pytest.raises(BusConfigError) as err:
        BusConfig.from_env(env)
    assert str(err.value).startswith(ENV_PREFIX + message), str(err.value)
    with pytest.raises(BusConfigError) as again:  # a plant or agent started without flags
        BusConfig.from_env(env, BusConfig(lease_ms=3000))
    assert str(again.value) == str(err.value)


def test_a_scenario_bus_table_that_cannot_be_a_config_names_the_key() -> None:
    from formation.scenario import load
    from formation.scenario.sections import ScenarioError

    with pytest.raises(ScenarioError, match=r"bus\.connect: client mode needs a router"):
        load("paper", {"bus.mode": "client"})
