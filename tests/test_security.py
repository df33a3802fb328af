"""bus.security: per-run credentials, the ACL, and secure sessions that keep outsiders out.

The network tests use real Zenoh sessions on 127.0.0.1 (multicast off, fresh
ports, everything closed at the end). Absence ("a forged message never
arrives") is shown with a marker: after the forged puts, the same session
sends a legitimate message on the same link with the same QoS; Zenoh keeps
one link's messages of one priority in order, so once the marker has
arrived, a forged message that had passed would have arrived before it.
"""

from __future__ import annotations

import contextlib
import json
import socket
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from bus import keys
from bus.liveliness import AliveWatcher, declare_alive
from bus.procs import module_child
from bus.security import (
    CredentialsError,
    RunCredentials,
    acl_rules,
    common_name,
    role_rights,
    team_roles,
)
from bus.session import ENV_PREFIX, BusConfig, BusConfigError, open_session, wait_for_peers
from bus.topology import client_config, hub_config, loopback_endpoint, member_config

WAIT = 10.0  # generous: the 2-core machine may be busy
ABSENT = 1.5  # how long an outsider gets to (fail to) join
RUN = "sec-run"
ROLES = team_roles(3, recorder=True, router=True)


@pytest.fixture(scope="module")
def creds(tmp_path_factory) -> RunCredentials:
    return RunCredentials.create(tmp_path_factory.mktemp("run") / "credentials", RUN, ROLES)


@pytest.fixture(scope="module")
def foreign(tmp_path_factory) -> RunCredentials:
    """An impostor's credentials: the same run id and common names, another CA."""
    return RunCredentials.create(tmp_path_factory.mktemp("evil") / "credentials", RUN, ROLES)


# --------------------------------------------------------------------------- credentials


def test_create_writes_one_private_certificate_per_role_and_no_ca_key(creds) -> None:
    folder = creds.folder
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    names = sorted(p.name for p in folder.iterdir())
    stems = ["agent-0", "agent-1", "agent-2", "launcher", "plant", "recorder", "router"]
    want = sorted(["ca.pem", "credentials.json", *(f"{s}.pem" for s in stems)])
    assert names == sorted(want + [f"{s}.key" for s in stems])  # no ca.key anywhere
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in folder.iterdir())
    ca = x509.load_pem_x509_certificate((folder / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for role in ROLES:
        cfg = creds.for_role(role)
        cert = x509.load_pem_x509_certificate(cfg.cert.read_bytes())
        cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
        assert cn == common_name(RUN, role) == f"{role}@{RUN}"
        cert.verify_directly_issued_by(ca)
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH} <= set(eku)
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    manifest = json.loads((folder / "credentials.json").read_text())
    assert manifest["run_id"] == RUN and manifest["roles"] == ROLES


def test_extra_hosts_go_into_every_certificate(tmp_path) -> None:
    made = RunCredentials.create(tmp_path / "c", RUN, ["plant"], hosts=["router", "10.0.0.7"])
    cert = x509.load_pem_x509_certificate(made.for_role("plant").cert.read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {"localhost", "router"} <= set(san.get_values_for_type(x509.DNSName))
    assert {str(ip) for ip in san.get_values_for_type(x509.IPAddress)} >= {
        "127.0.0.1",
        "10.0.0.7",
    }


def test_load_round_trips(creds) -> None:
    again = RunCredentials.load(creds.folder)
    assert again == creds and again.for_role("agent/1") == creds.for_role("agent/1")


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"run_id": "a/b"}, "run id must match"),
        ({"roles": ["pilot"]}, "role must be one of"),
        ({"roles": ["agent/x"]}, "role must be one of"),
        ({"roles": []}, "no roles"),
        ({"validity_days": 0}, "validity_days must be"),
        ({"hosts": ["bad host"]}, "host 'bad host' is neither"),
    ],
)
def test_create_refuses_bad_arguments(tmp_path, kw, message) -> None:
    args = {"run_id": RUN, "roles": ["plant"], **kw}
    with pytest.raises((CredentialsError, keys.BusKeyError), match=message):
        RunCredentials.create(tmp_path / "c", args.pop("run_id"), args.pop("roles"), **args)


def test_create_refuses_a_folder_in_use(tmp_path) -> None:
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "old.pem").write_text("x")
    with pytest.raises(CredentialsError, match="is not empty"):
        RunCredentials.create(tmp_path / "c", RUN, ["plant"])


def _copy(src: RunCredentials, dst: Path) -> RunCredentials:
    dst.mkdir(mode=0o700)
    for p in src.folder.iterdir():
        (dst / p.name).write_bytes(p.read_bytes())
        (dst / p.name).chmod(0o600)
    return RunCredentials.load(dst)


def test_bad_credential_files_are_refused_with_the_file_named(creds, foreign, tmp_path) -> None:
    with pytest.raises(CredentialsError, match="have no role 'agent/7'"):
        creds.for_role("agent/7")
    with pytest.raises(CredentialsError, match="no credentials.json in"):
        RunCredentials.load(tmp_path)

    loose = _copy(creds, tmp_path / "loose")
    (loose.folder / "plant.key").chmod(0o644)
    with pytest.raises(CredentialsError, match="plant.key is readable by others"):
        loose.for_role("plant")

    mixed = _copy(creds, tmp_path / "mixed")
    (mixed.folder / "plant.pem").write_bytes((foreign.folder / "plant.pem").read_bytes())
    with pytest.raises(CredentialsError, match="plant.pem is not signed by the run's CA"):
        mixed.for_role("plant")

    swapped = _copy(creds, tmp_path / "swapped")
    (swapped.folder / "plant.key").write_bytes((creds.folder / "agent-0.key").read_bytes())
    with pytest.raises(CredentialsError, match="plant.key does not match"):
        swapped.for_role("plant")

    renamed = _copy(creds, tmp_path / "renamed")
    (renamed.folder / "plant.pem").write_bytes((creds.folder / "agent-0.pem").read_bytes())
    with pytest.raises(CredentialsError, match="CN .* is not 'plant@sec-run'"):
        renamed.for_role("plant")

    with pytest.raises(CredentialsError, match="credentials are for run 'sec-run', not 'other'"):
        creds.for_role("plant").require_run("other")


def run_module(*argv: str) -> subprocess.CompletedProcess:
    root = Path(__file__).resolve().parent.parent
    return subprocess.run(
        [sys.executable, "-m", *argv], cwd=root, capture_output=True, text=True, timeout=60
    )


def test_command_line_creates_and_checks_credentials(tmp_path) -> None:
    folder = tmp_path / "compose-creds"
    made = run_module(
        "formation.cli", "credentials", "create", str(folder), "--run-id", "compose", "--agents", "2",
        "--router", "--host", "router",
    )  # fmt: skip
    assert made.returncode == 0, made.stderr
    assert json.loads(made.stdout)["roles"] == ["plant", "launcher", "agent/0", "agent/1", "router"]
    assert RunCredentials.load(folder).for_role("router").role == "router"
    again = run_module("formation.cli", "credentials", "create", str(folder), "--run-id", "x",
                       "--agents", "1")  # fmt: skip
    assert again.returncode == 2 and again.stderr.count("\n") == 1 and "not empty" in again.stderr
    reuse = [
        "formation.cli",
        "credentials",
        "create",
        str(folder),
        "--reuse",
        "--run-id",
        "compose",
    ]
    kept = run_module(*reuse, "--agents", "2")
    assert kept.returncode == 0 and json.loads(kept.stdout) == json.loads(made.stdout)
    other_run = run_module(*reuse[:-1], "other", "--agents", "2")
    assert other_run.returncode == 2 and "for run 'compose', not 'other'" in other_run.stderr
    more = run_module(*reuse, "--agents", "3")
    assert more.returncode == 2 and "no credentials for ['agent/2']" in more.stderr
    (folder / "agent-1.key").chmod(0o640)
    shown = run_module("formation.cli", "credentials", "show", str(folder))
    assert shown.returncode == 2 and "agent-1.key is readable by others" in shown.stderr
    router = run_module(
        "formation.cli", "router", "tls/127.0.0.1:1", "--credentials", str(tmp_path)
    )
    assert router.returncode == 2 and router.stderr.startswith("formation router: credentials: no ")
    assert "Traceback" not in router.stderr + shown.stderr + again.stderr


# --------------------------------------------------------------------------- ACL (pure)


def _rule_keys(acl: dict, rule_id: str) -> list[str]:
    return next(r["key_exprs"] for r in acl["rules"] if r["id"] == rule_id)


def test_acl_denies_by_default_and_names_each_role_by_its_certificate() -> None:
    acl = acl_rules(RUN, ["plant", "agent/1", "launcher"])
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert {s["id"]: s["cert_common_names"] for s in acl["subjects"]} == {
        "role:plant": ["plant@sec-run"],
        "role:agent/1": ["agent/1@sec-run"],
        "role:launcher": ["launcher@sec-run"],
    }
    assert all(r["permission"] == "allow" for r in acl["rules"])
    rule_ids = {r["id"] for r in acl["rules"]}
    assert len(rule_ids) == len(acl["rules"])
    for policy in acl["policies"]:
        assert set(policy["rules"]) <= rule_ids and len(policy["subjects"]) == 1
    base = f"formation/{RUN}"
    assert _rule_keys(acl, "agent-1:publish-in") == [
        f"{base}/command/1",
        f"{base}/share/1",
        f"{base}/control/1",
        f"{base}/telemetry/1",
    ]
    assert _rule_keys(acl, "plant:publish-in") == [
        f"{base}/sensor/*",
        f"{base}/control/plant",
        f"{base}/telemetry/plant",
    ]
    assert _rule_keys(acl, "launcher:publish-in") == [f"{base}/control/launcher"]
    assert _rule_keys(acl, "agent-1:token-in") == [f"{base}/alive/agent/1"]
    assert _rule_keys(acl, "agent-1:deliver-out") == [
        f"{base}/sensor/1",
        f"{base}/share/*",
        f"{base}/control/launcher",
        f"{base}/alive/**",
    ]
    # Zenoh accepts the section as it is.
    zenoh.Config().insert_json5("access_control", json.dumps(acl))


def test_recorder_reads_only_its_declared_sources() -> None:
    rights = role_rights(RUN, "recorder")
    base = f"formation/{RUN}"
    assert rights.publish == (f"{base}/control/recorder",)
    assert rights.subscribe == (
        f"{base}/telemetry/*",
        f"{base}/control/launcher",
        f"{base}/alive/**",
    )


def test_acl_refuses_unknown_roles() -> None:
    with pytest.raises(CredentialsError, match="role must be one of"):
        acl_rules(RUN, ["plant", "spy"])


# --------------------------------------------------------------------------- BusConfig


def test_scenario_can_ask_for_secure_mode_but_not_carry_credentials() -> None:
    cfg = BusConfig.from_dict({"secure": True, "connect": ["tls/127.0.0.1:7447"]})
    assert cfg.secure and cfg.credentials is None
    assert cfg.listen_endpoints == ("tls/127.0.0.1:0",)  # the mesh's listener is TLS too
    with pytest.raises(BusConfigError, match="^secure: secure mode needs the run's credentials"):
        cfg.to_zenoh()  # never an unprotected bus while secure is asked for
    with pytest.raises(BusConfigError, match="^bus.secure: must be true or false"):
        BusConfig.from_dict({"secure": "yes"})
    with pytest.raises(BusConfigError, match="^bus.credentials: credentials are made per run"):
        BusConfig.from_dict({"credentials": "/tmp/x"})


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        (
            {"secure": True, "connect": ("tcp/127.0.0.1:1",)},
            "connect: secure mode accepts only tls/",
        ),
        ({"secure": True, "listen": ("tcp/127.0.0.1:1",)}, "listen: secure mode accepts only tls/"),
        ({"connect": ("tls/127.0.0.1:1",)}, "connect: 'tls/127.0.0.1:1' is a TLS endpoint"),
    ],
)
def test_secure_and_tls_endpoints_go_together(kw, message) -> None:
    with pytest.raises(BusConfigError, match="^" + message):
        BusConfig(**kw)


def test_credentials_without_secure_are_refused(creds) -> None:
    with pytest.raises(BusConfigError, match="^credentials: given but secure is false"):
        BusConfig(credentials=creds.for_role("plant"))


def test_secure_zenoh_config_is_tls_only_with_mtls_and_the_acl(creds) -> None:
    cfg = member_config("tls/127.0.0.1:7447", secure=True).with_credentials(creds.folder, "plant")
    conf = cfg.to_zenoh()

    def get(key):
        return json.loads(conf.get_json(key))

    assert get("transport/link/protocols") == ["tls"]
    assert get("transport/link/tls/enable_mtls") is True
    assert get("transport/link/tls/listen_certificate") == str(creds.folder / "plant.pem")
    assert get("transport/link/tls/connect_private_key") == str(creds.folder / "plant.key")
    assert get("transport/link/tls/root_ca_certificate") == str(creds.folder / "ca.pem")
    assert get("access_control/enabled") is True
    assert get("access_control/default_permission") == "deny"
    assert get("listen/endpoints") == ["tls/127.0.0.1:0"]


def test_credentials_pass_to_a_child_through_the_environment(creds) -> None:
    cfg = hub_config("tls/127.0.0.1:7447", secure=True).with_credentials(creds.folder, "launcher")
    child = cfg.for_role("agent/2")
    assert child.credentials.role == "agent/2" and child.credentials.cert.name == "agent-2.pem"
    env = child.to_env()
    assert env[ENV_PREFIX + "CREDENTIALS"] == str(creds.folder)
    assert env[ENV_PREFIX + "ROLE"] == "agent/2"
    assert BusConfig.from_env(env) == child
    with pytest.raises(BusConfigError, match="CREDENTIALS is set but FORMATION_ZENOH_ROLE"):
        BusConfig.from_env({ENV_PREFIX + "CREDENTIALS": str(creds.folder)})
    with pytest.raises(BusConfigError, match="have no role 'agent/9'"):
        BusConfig.from_env({**env, ENV_PREFIX + "ROLE": "agent/9"})


# --------------------------------------------------------------------------- network helpers


class Inbox:
    """Every (key, payload) a session received on some key expressions; waits for one key."""

    def __init__(self, session: zenoh.Session, *key_exprs: str) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._cond = threading.Condition()
        self._subs = [session.declare_subscriber(k, self._on) for k in key_exprs]

    def _on(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))
            self._cond.notify_all()

    def wait_key(self, key: str, timeout: float = WAIT) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: key in self.keys(), timeout)

    def keys(self) -> list[str]:
        return [k for k, _ in self.items]

    def clear(self) -> None:
        with self._cond:
            self.items.clear()


def put(session: zenoh.Session, key: str, payload: bytes = b"x") -> None:
    """One QoS for every put of a test, so one link keeps them in order (see module doc)."""
    session.put(
        key,
        payload,
        congestion_control=zenoh.CongestionControl.BLOCK,
        priority=zenoh.Priority.DATA_HIGH,
        express=True,
    )


def bypassing_acl(cfg: BusConfig) -> BusConfig:
    """A run member that switched its own ACL off: what the receivers must still stop."""
    return BusConfig(**{**cfg.__dict__, "extra": {"access_control/enabled": False}})


def raw_config(cfg: BusConfig, **items) -> BusConfig:
    """An outsider's hand-made Zenoh config, Zenoh entries that BusConfig's fields would
    refuse set through ``extra`` (applied last, unchecked): opened with open_session, as
    every session of the test process is (its Zenoh threads claimed, bus.runtime)."""
    return replace(cfg, extra={**cfg.extra, **items})


def wait_mesh(sessions: list[zenoh.Session]) -> None:
    """Every session linked to every other (the gossip mesh is complete)."""
    for s in sessions:
        assert wait_for_peers(s, len(sessions) - 1, WAIT), "mesh incomplete"


class PeerTeam:
    """A secure run in peer mode: the launcher is the hub, the others join it."""

    def __init__(self, creds: RunCredentials, stack: ExitStack, roles: list[str]) -> None:
        self.hub = loopback_endpoint(secure=True)
        self.stack = stack
        self.creds = creds
        self.s: dict[str, zenoh.Session] = {}
        hub_cfg = hub_config(self.hub, secure=True).with_credentials(creds.folder, "launcher")
        self.s["launcher"] = stack.enter_context(open_session(hub_cfg))
        for role in roles:
            self.s[role] = self.join(role)

    def member(self, role: str, **kw) -> BusConfig:
        return member_config(self.hub, secure=True, **kw).with_credentials(self.creds.folder, role)

    def join(self, role: str, cfg: BusConfig | None = None) -> zenoh.Session:
        return self.stack.enter_context(open_session(cfg or self.member(role)))


@pytest.fixture
def stack() -> Iterator[ExitStack]:
    with ExitStack() as st:
        yield st


def close_later(stack: ExitStack, session: zenoh.Session) -> zenoh.Session:
    stack.callback(session.close)
    return session


# --------------------------------------------------------------------------- outsiders


def test_outsiders_cannot_join_a_secure_peer_hub_nor_a_member(creds, foreign, stack) -> None:
    member_ep = loopback_endpoint(secure=True)
    team = PeerTeam(creds, stack, ["plant"])
    agent = team.join("agent/0", team.member("agent/0", listen=(member_ep,)))
    wait_mesh([team.s["launcher"], team.s["plant"], agent])
    hub_port = team.hub.rsplit(":", 1)[1]

    plain = member_config(f"tcp/127.0.0.1:{hub_port}")
    no_cert = raw_config(
        plain,
        **{
            "connect/endpoints": [team.hub, member_ep],
            "transport/link/tls/root_ca_certificate": str(creds.folder / "ca.pem"),
            "transport/link/tls/verify_name_on_connect": False,
        },
    )
    impostor = member_config(team.hub, secure=True).with_credentials(foreign.folder, "agent/1")
    outsiders = {
        "plain tcp to the hub": open_session(plain),
        "plain tcp to a member's listener": open_session(
            member_config("tcp/127.0.0.1:" + member_ep.rsplit(":", 1)[1])
        ),
        "TLS without a client certificate": open_session(no_cert),
        "another CA's certificate, same CN": open_session(bypassing_acl(impostor)),
    }
    for s in outsiders.values():
        close_later(stack, s)
    spies = {name: Inbox(s, keys.everything(RUN)) for name, s in outsiders.items()}
    deadline = time.monotonic() + ABSENT  # they all try at once
    for name, s in outsiders.items():
        assert not wait_for_peers(s, 1, max(0.05, deadline - time.monotonic())), name
        put(s, keys.command(RUN, 0), b"forged")
        put(s, keys.control(RUN, "launcher"), b"forged")

    # The run itself still works, and nothing reached or left it through an outsider.
    commands = Inbox(team.s["plant"], keys.any_command(RUN))
    readings = Inbox(agent, keys.sensor(RUN, 0))
    wait_matched_put(agent, keys.command(RUN, 0), commands)
    wait_matched_put(team.s["plant"], keys.sensor(RUN, 0), readings)
    assert commands.items == [(keys.command(RUN, 0), b"legit")]
    for name, spy in spies.items():  # an outsider hears only itself
        # Its own puts reach it through its own routing, not always by the time put returns
        # on a busy machine (CI saw an empty inbox once): wait for them, then check.
        assert spy.wait_key(keys.control(RUN, "launcher")), f"{name}: its own put never came"
        assert {payload for _, payload in spy.items} == {b"forged"}, name
    assert len(team.s["launcher"].info.peers_zid()) == 2  # plant and agent/0 only
    auth = sorted(link.auth_identifier for link in team.s["launcher"].info.links())
    assert auth == ["agent/0@sec-run", "plant@sec-run"]


def wait_matched_put(session: zenoh.Session, key: str, inbox: Inbox) -> None:
    """Put ``key`` once a subscriber matches, and wait for ``inbox`` to get it."""
    from bus.session import publisher, wait_matched

    pub = publisher(session, key)
    assert wait_matched(pub, WAIT), f"no subscriber for {key}"
    pub.put(b"legit")
    assert inbox.wait_key(key), f"{key} did not arrive"
    pub.undeclare()


# --------------------------------------------------------------------------- forged publications


FORGED_BY_AGENT_1 = [
    keys.command(RUN, 2),
    keys.share(RUN, 2),
    keys.sensor(RUN, 2),
    keys.control(RUN, "launcher"),
    keys.control(RUN, "plant"),
    keys.control(RUN, 2),
    keys.control(RUN, "recorder"),
    keys.telemetry(RUN, "plant"),
    keys.telemetry(RUN, 2),
]
FORGED_TOKENS = ["plant", "agent/2", "agent/9"]


def subscribe_like_the_run(sessions: dict[str, zenoh.Session]) -> dict[str, Inbox]:
    """Each role's subscriptions (bus.security.role_rights), one inbox per role."""
    inboxes = {}
    for role, session in sessions.items():
        wanted = [k for k in role_rights(RUN, role).subscribe if "/alive/" not in k]
        inboxes[role] = Inbox(session, *wanted)
    return inboxes


def forge_then_mark(rogue: zenoh.Session, markers: dict[str, str]) -> list:
    """Forged tokens and puts from ``rogue``, then one legitimate marker per receiver.

    Each forged key is first matched by a subscriber, so its put is really
    sent: if it does not arrive, a receiver's ACL dropped it.
    """
    from bus.session import publisher, wait_matched

    for key in FORGED_BY_AGENT_1 + list(markers.values()):
        pub = publisher(rogue, key)
        assert wait_matched(pub, WAIT), f"nobody subscribes to {key}"
        pub.undeclare()
    # A token lives as long as its Python object: the caller keeps them.
    tokens = [declare_alive(rogue, RUN, role) for role in FORGED_TOKENS]
    tokens.append(declare_alive(rogue, RUN, "agent/1"))  # its own: the liveliness marker
    for key in FORGED_BY_AGENT_1:
        put(rogue, key, b"forged")
    rogue.delete(keys.command(RUN, 2))
    rogue.delete(keys.command(RUN, 1))  # its own key, but deleting is nobody's right
    for key in markers.values():
        put(rogue, key, b"marker")
    return tokens


def assert_only_markers(inboxes: dict[str, Inbox], markers: dict[str, str]) -> None:
    for role, key in markers.items():
        assert inboxes[role].wait_key(key), f"{role}: marker {key} lost"
    for role, box in inboxes.items():
        forged = [(k, p) for k, p in box.items if p != b"marker"]  # a delete has b""
        assert not forged, f"{role} received forged {forged}"
        assert set(box.keys()) <= set(markers.values()), f"{role} received {box.keys()}"


MARKERS = {  # a key agent/1 may publish, per receiver
    "plant": keys.command(RUN, 1),
    "agent/2": keys.share(RUN, 1),
    "launcher": keys.control(RUN, 1),
    "recorder": keys.telemetry(RUN, 1),
}


def test_agent_1_cannot_publish_for_anyone_else_in_peer_mode(creds, stack) -> None:
    team = PeerTeam(creds, stack, ["plant", "agent/2", "recorder"])
    # agent/1 with its own ACL switched off: only the receivers' ACL stands in its way.
    rogue = team.join("agent/1", bypassing_acl(team.member("agent/1")))
    wait_mesh([*team.s.values(), rogue])
    inboxes = subscribe_like_the_run(team.s)
    watcher = AliveWatcher(team.s["launcher"], RUN)
    stack.callback(watcher.close)

    tokens = forge_then_mark(rogue, MARKERS)

    assert_only_markers(inboxes, MARKERS)
    assert watcher.wait_alive(["agent/1"], WAIT)
    assert [(e.role, e.joined) for e in watcher.events()] == [("agent/1", True)]
    assert len(tokens) == len(FORGED_TOKENS) + 1


# --------------------------------------------------------------------------- eavesdropping


class RecordingRelay:
    """A TCP relay on loopback that forwards one connection and keeps every byte:
    what someone watching the wire (or the loopback interface) would see."""

    def __init__(self, target_port: int) -> None:
        self.seen = bytearray()
        self._lock = threading.Lock()
        self._server = socket.create_server(("127.0.0.1", 0))
        self.port = self._server.getsockname()[1]
        self._target = target_port
        self._socks: list[socket.socket] = [self._server]
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        with contextlib.suppress(OSError):
            conn, _ = self._server.accept()
            upstream = socket.create_connection(("127.0.0.1", self._target))
            self._socks += [conn, upstream]
            for a, b in ((conn, upstream), (upstream, conn)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        with contextlib.suppress(OSError):
            while data := src.recv(65536):
                with self._lock:
                    self.seen += data
                dst.sendall(data)

    def saw(self, needle: bytes) -> bool:
        with self._lock:
            return needle in self.seen

    def close(self) -> None:
        for sock in self._socks:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            sock.close()


SECRET = b"formation-secret-reading-" * 4


@pytest.mark.parametrize("secure", [False, True], ids=["plain-tcp-control", "secure"])
def test_an_eavesdropper_on_the_wire_sees_no_payload(creds, stack, secure) -> None:
    hub = loopback_endpoint(secure=secure)
    hub_port = int(hub.rsplit(":", 1)[1])
    relay = RecordingRelay(hub_port)
    stack.callback(relay.close)
    via = loopback_endpoint(relay.port, secure=secure)
    hub_cfg, member_cfg = hub_config(hub, secure=secure), member_config(via, secure=secure)
    if secure:
        hub_cfg = hub_cfg.with_credentials(creds.folder, "plant")
        member_cfg = member_cfg.with_credentials(creds.folder, "agent/0")
    plant = stack.enter_context(open_session(hub_cfg))
    agent = stack.enter_context(open_session(member_cfg))
    readings = Inbox(agent, keys.sensor(RUN, 0))
    deliver(plant, keys.sensor(RUN, 0), [readings], payload=SECRET)
    assert [str(link.dst) for link in agent.info.links()] == [via]  # no way around the relay
    assert relay.seen, "nothing went through the relay"
    assert relay.saw(SECRET) is not secure  # plain TCP shows it; TLS does not
    assert relay.saw(keys.sensor(RUN, 0).encode()) is not secure  # nor the key


# --------------------------------------------------------------------------- legitimate flows


def deliver(
    session: zenoh.Session, key: str, receivers: list[Inbox], payload: bytes = b"legit"
) -> None:
    """Publish ``key`` until every receiver has it (each one's subscription may still
    be on its way to the sender); fail if one does not within WAIT."""
    from bus.session import publisher, wait_matched

    pub = publisher(session, key)
    assert wait_matched(pub, WAIT), f"nobody subscribes to {key}"
    deadline = time.monotonic() + WAIT
    pending = list(receivers)
    while pending and time.monotonic() < deadline:
        pub.put(payload)
        pending = [box for box in pending if not box.wait_key(key, 0.05)]
    pub.undeclare()
    assert not pending, f"{key} did not reach {len(pending)} of {len(receivers)} receivers"


def flows(n_agents: int) -> list[tuple[str, str, list[str]]]:
    """(publisher role, key, receiver roles) for every kind of traffic of a run."""
    agents = [keys.agent_role(i) for i in range(n_agents)]
    out = [
        ("plant", keys.control(RUN, "plant"), ["launcher"]),
        ("plant", keys.telemetry(RUN, "plant"), ["recorder", "launcher"]),
        ("launcher", keys.control(RUN, "launcher"), ["plant", "recorder", *agents]),
        ("recorder", keys.control(RUN, "recorder"), ["launcher"]),
    ]
    for i, me in enumerate(agents):
        others = [a for a in agents if a != me]
        out += [
            ("plant", keys.sensor(RUN, i), [me]),
            (me, keys.command(RUN, i), ["plant"]),
            (me, keys.share(RUN, i), [*others, "launcher"]),
            (me, keys.control(RUN, i), ["launcher"]),
            (me, keys.telemetry(RUN, i), ["recorder", "launcher"]),
        ]
    return out


def check_legitimate_flows(sessions: dict[str, zenoh.Session], n_agents: int) -> None:
    watcher_before = AliveWatcher(sessions["agent/0"], RUN)  # sees the joins live
    tokens = [declare_alive(s, RUN, role) for role, s in sessions.items()]
    inboxes = subscribe_like_the_run(sessions)
    try:
        for sender, key, receivers in flows(n_agents):
            deliver(sessions[sender], key, [inboxes[r] for r in receivers])
        roles = set(sessions)
        assert watcher_before.wait_alive(roles, WAIT)
        with AliveWatcher(sessions["launcher"], RUN) as watcher_after:  # sees them as history
            assert watcher_after.wait_alive(roles, WAIT)
            assert watcher_after.alive() == roles
    finally:
        watcher_before.close()
        for token in tokens:
            token.undeclare()


def test_every_role_can_do_its_job_in_peer_mode(creds, stack) -> None:
    roles = ["plant", "agent/0", "agent/1", "agent/2", "recorder"]
    team = PeerTeam(creds, stack, roles)
    wait_mesh(list(team.s.values()))
    check_legitimate_flows(team.s, 3)


def test_the_recorder_cannot_read_what_it_does_not_record(creds, stack) -> None:
    team = PeerTeam(creds, stack, ["plant", "agent/0", "recorder"])
    wait_mesh(list(team.s.values()))
    snoop = Inbox(team.s["recorder"], keys.any_sensor(RUN), keys.any_command(RUN))
    recorded = Inbox(team.s["recorder"], keys.any_telemetry(RUN))
    deliver(team.s["plant"], keys.sensor(RUN, 0), [Inbox(team.s["agent/0"], keys.sensor(RUN, 0))])
    deliver(team.s["agent/0"], keys.command(RUN, 0), [Inbox(team.s["plant"], keys.command(RUN, 0))])
    # Markers on the same links, after the readings and commands it must not see.
    deliver(team.s["plant"], keys.telemetry(RUN, "plant"), [recorded])
    deliver(team.s["agent/0"], keys.telemetry(RUN, 0), [recorded])
    assert snoop.items == []


# --------------------------------------------------------------------------- router mode


@pytest.fixture
def secure_router(creds) -> Iterator[str]:
    """``formation router tls/... --credentials DIR``, as compose runs it."""
    endpoint = loopback_endpoint(secure=True)
    child = module_child("formation.cli", "router", endpoint, "--credentials", str(creds.folder))
    with child:
        child.wait_line("READY", WAIT)
        yield endpoint


def test_router_mode_keeps_outsiders_and_forgers_out(creds, foreign, secure_router, stack):
    def client(role: str, folder: Path = creds.folder) -> BusConfig:
        return client_config(secure_router, secure=True).with_credentials(folder, role)

    port = secure_router.rsplit(":", 1)[1]
    with pytest.raises(zenoh.ZError):  # a client that cannot connect cannot open at all
        open_session(client_config(f"tcp/127.0.0.1:{port}"))
    with pytest.raises(zenoh.ZError):
        open_session(bypassing_acl(client("agent/2", foreign.folder)))
    lurker = close_later(stack, open_session(member_config(f"tcp/127.0.0.1:{port}")))
    spy = Inbox(lurker, keys.everything(RUN))

    sessions = {r: stack.enter_context(open_session(client(r))) for r in MARKERS}
    rogue = stack.enter_context(open_session(bypassing_acl(client("agent/1"))))
    inboxes = subscribe_like_the_run(sessions)
    watcher = AliveWatcher(sessions["launcher"], RUN)
    stack.callback(watcher.close)
    tokens = forge_then_mark(rogue, MARKERS)
    assert_only_markers(inboxes, MARKERS)
    assert watcher.wait_alive(["agent/1"], WAIT)
    assert [(e.role, e.joined) for e in watcher.events()] == [("agent/1", True)]
    assert len(tokens) == len(FORGED_TOKENS) + 1
    assert not lurker.info.peers_zid() and not lurker.info.routers_zid() and not spy.items


def test_every_role_can_do_its_job_through_a_secure_router(creds, secure_router, stack):
    roles = ["launcher", "plant", "agent/0", "agent/1", "recorder"]
    sessions = {
        r: stack.enter_context(
            open_session(
                client_config(secure_router, secure=True).with_credentials(creds.folder, r)
            )
        )
        for r in roles
    }
    auth = {link.auth_identifier for link in sessions["plant"].info.links()}
    assert auth == {f"router@{RUN}"}
    check_legitimate_flows(sessions, 2)
