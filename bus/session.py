"""The one place that opens Zenoh sessions.

Topology (peer mode, the default): one process, normally the plant or the
launcher, listens on a fixed loopback endpoint ``tcp/127.0.0.1:PORT`` and
every other process connects to it. Each process also listens on
``tcp/127.0.0.1:0`` (an ephemeral loopback port); gossip scouting tells every
peer the others' endpoints and they connect directly, one link per pair,
so the run becomes a full mesh (hub + 4 agents: ~10 ms). This matters: a
Zenoh *peer* does not forward between two peers connected to it, so an
agent without its own listener receives the plant's data but never another
agent's shares (measured: nothing arrived in 3 s).

``open_session`` returns before the mesh is complete: a sender waits with
:func:`wait_matched` (or :func:`wait_for_peers`) before its first message.

Client mode needs a router (:func:`bus.router.run_router`), which does forward; every
process connects to it and nothing else listens.

Secure mode (``secure=True`` with the run's ``credentials``, see
:mod:`bus.security`): every link is mutual TLS (``tls/`` endpoints only,
also for the gossip mesh's ephemeral listeners) with per-role certificates
of the run's CA, and Zenoh's access control allows each role only its own
keys; a session without the run's credentials cannot connect.

Always: multicast scouting off (nothing leaves loopback, no surprise
joins), explicit listen endpoints (zenoh's default listens on all
interfaces), a short link lease (see :class:`BusConfig`), and fast connect
retries (100 ms doubling to 500 ms) so a process started before the
listener joins within ~0.5 s of it appearing.

Known traps with eclipse-zenoh 1.10, handled or documented here:

* a process with callback subscribers never exits unless its session is
  closed: use ``with open_session(cfg) as s:`` or close in ``finally``;
* a process forked after ``zenoh.open`` hangs in its own ``zenoh.open``:
  start children with :mod:`subprocess` (or multiprocessing "spawn");
* a slow callback first delays only its own subscriber (1.10 runs each
  callback subscriber on its own thread), but once a few hundred samples
  back up behind it Zenoh's receive path blocks and every subscriber of the
  session stalls (measured: 1000 queued 2 ms callbacks held another key's
  sample back 1.6 s). Callbacks must only decode and enqueue;
* ``session.close()`` does not flush: closing right after a burst of 20000
  puts lost the last ~5%. Keep the session open until the receiver has
  acknowledged (e.g. the DONE/STOP handshake).
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any

import zenoh

from bus.keys import BusKeyError, Channel, parse
from bus.runtime import MAX_THREADS, claim_runtime
from bus.security import CredentialsError, RunCredentials, SecureConfig
from bus.sources import name_sources

MODES = ("peer", "client", "router")
ENV_PREFIX = "FORMATION_ZENOH_"
EPHEMERAL_LISTEN = "tcp/127.0.0.1:0"
EPHEMERAL_LISTEN_TLS = "tls/127.0.0.1:0"

# An agent frozen (SIGSTOP, debugger) is noticed after one lease; 10 s default
# would stall a BLOCK publisher that long. 1 s measured: token gone in 1.00 s.
DEFAULT_LEASE_MS = 1000
_BOOL_FIELDS = ("lowlatency", "shared_memory", "secure")  # BusConfig's switches
# How a process uses its links wherever it sits in a run (not its mode, endpoints, credentials):
# what bus.topology.tuning_of takes from a run's base, the environment winning.
TUNING = ("lease_ms", "lowlatency", "shared_memory", "threads")

_UNSPECIFIED_HOSTS = ("0.0.0.0", "[::]", "::", "[0:0:0:0:0:0:0:0]", "")


class BusConfigError(ValueError):
    """A bus configuration value that cannot be used; the text names it."""


@dataclass(frozen=True)
class BusConfig:
    """How a process joins the bus.

    ``listen``/``connect`` are Zenoh endpoints such as ``tcp/127.0.0.1:7447``.
    ``listen=None`` means the mode's default: an ephemeral loopback listener
    for peers (needed for the gossip mesh), none for clients. Listening on
    an unspecified address (``0.0.0.0``, ``[::]``) is refused.

    ``lease_ms`` is the link lease this process announces: a peer that hears
    nothing from it for that long closes the link and drops its liveliness
    tokens. Shorter detects frozen processes sooner but a process whose
    Zenoh threads starve longer than the lease gets disconnected.

    ``lowlatency`` switches Zenoh's unicast transport to its low-latency
    pipeline; it requires QoS off, so priorities are then ignored. Off by
    default: on this 2-core machine it gave no consistent gain for small
    ping-pongs (see benchmarks/bench_bus.py), and priorities are what keep
    telemetry behind control traffic.

    ``shared_memory`` turns on Zenoh's shared-memory transport: between processes
    of one host, messages over 3 KB go through a 16 MiB pool that each process
    maps at its first such message. Off by default: the run's messages are a
    few KB, it gave no measurable gain in lock-step, and the pool is 17.7 MB of
    every process's resident memory (issue 10; docs/speed.md).

    ``threads`` is how many threads Zenoh's async work runs on in this process, besides the
    one that transmits: its receive, accept, application and network runtimes handed over
    to one with that many workers (:func:`bus.runtime.zenoh_runtime`). 1 by default: a
    lock-step tick passes a message through several of Zenoh's threads in each process,
    and on 2 cores shared by 4-51 processes every hand-over is a wake-up on a busy core
    (the paper as processes: 1641 -> 1465 us of CPU a tick, 923 -> 1087 ticks/s;
    docs/speed.md). 0 keeps Zenoh's own runtimes (or what the ``ZENOH_RUNTIME``
    environment variable sets). Zenoh reads it once per process, when its first session
    opens: :func:`open_session` refuses a later session that asks for another count, and a
    ``ZENOH_RUNTIME`` the user set that disagrees.

    ``secure`` turns on secure mode: mutual TLS and the run's access
    control (:mod:`bus.security`). Endpoints must then be ``tls/...``. A
    scenario can ask for it (``[bus] secure = true``) but the credentials
    are per run: ``credentials`` (a :class:`bus.security.SecureConfig`, see
    :meth:`with_credentials`) must be set before :meth:`to_zenoh`, which
    refuses a secure config without them rather than open an unprotected bus.

    ``extra`` holds raw Zenoh config entries (``{"path": json value}``)
    applied last: an escape hatch, not checked.
    """

    mode: str = "peer"
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] = ()
    lease_ms: int = DEFAULT_LEASE_MS
    keep_alive: int = 4
    lowlatency: bool = False
    shared_memory: bool = False
    threads: int = 1
    retry_max_ms: int = 500
    secure: bool = False
    credentials: SecureConfig | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "connect", tuple(self.connect))
        if self.listen is not None:
            object.__setattr__(self, "listen", tuple(self.listen))
        _validate(self)

    @property
    def listen_endpoints(self) -> tuple[str, ...]:
        """The listen endpoints actually used (mode default resolved)."""
        if self.listen is not None:
            return self.listen
        if self.mode != "peer":
            return ()
        return (EPHEMERAL_LISTEN_TLS if self.secure else EPHEMERAL_LISTEN,)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None, where: str = "bus") -> BusConfig:
        """Build from a scenario section such as ``[bus]``; unknown keys are errors."""
        return cls().merged(d or {}, where)

    @classmethod
    def from_env(
        cls, env: Mapping[str, str] | None = None, base: BusConfig | None = None
    ) -> BusConfig:
        """Apply ``FORMATION_ZENOH_*`` variables over ``base`` (defaults if None).

        MODE, LISTEN and CONNECT (comma-separated endpoints; LISTEN="" means no listener),
        LEASE_MS, LOWLATENCY (0/1), SHARED_MEMORY (0/1), THREADS, SECURE (0/1), and
        CREDENTIALS (a credentials folder) with ROLE (this process's role in it), which imply
        SECURE=1.
        """
        env = os.environ if env is None else env
        return (base or cls())._replaced(_env_section(env), env_labels(env))

    @classmethod
    def resolve(
        cls, section: Mapping[str, Any] | None = None, env: Mapping[str, str] | None = None
    ) -> BusConfig:
        """Defaults, then ``section`` (the scenario's ``[bus]`` table), then the environment."""
        return cls.from_env(env, cls.from_dict(section))

    def with_env_tuning(
        self, env: Mapping[str, str] | None = None, names: Sequence[str] = TUNING
    ) -> BusConfig:
        """A copy with the fields among ``names`` (of :data:`TUNING`) whose ``FORMATION_ZENOH_*``
        variable is set in ``env`` (``os.environ`` if None) taken from it, parsed as in
        :meth:`from_env`: the environment wins, as in :meth:`resolve`; errors name the variable."""
        if not set(names) <= set(TUNING):
            raise ValueError(f"with_env_tuning: {sorted(set(names) - set(TUNING))} not tuning")
        env = os.environ if env is None else env
        return self._replaced(env_values(env, names), env_labels(env))

    def _replaced(self, changes: Mapping[str, Any], labels: Mapping[str, str]) -> BusConfig:
        """A copy with ``changes`` (values already parsed); a failed check names where the
        values came from (``labels``, :func:`name_sources`)."""
        try:
            return replace(self, **changes)
        except BusConfigError as exc:
            raise BusConfigError(name_sources(str(exc), labels)) from None

    def with_credentials(
        self, folder: str | os.PathLike[str], role: str, run_id: str | None = None
    ) -> BusConfig:
        """A secure copy using ``role``'s credentials from ``folder`` (made by
        :meth:`bus.security.RunCredentials.create`); errors name the file. With ``run_id``,
        credentials made for another run raise :class:`bus.security.CredentialsError`."""
        try:
            creds = RunCredentials.load(folder).for_role(role)
        except CredentialsError as exc:
            raise BusConfigError(str(exc)) from None
        cfg = replace(self, secure=True, credentials=creds)
        if run_id is not None:
            creds.require_run(run_id)
        return cfg

    def for_role(self, role: str) -> BusConfig:
        """The same run's credentials for another role (what a launcher hands a child)."""
        if self.credentials is None:
            raise BusConfigError("for_role: this configuration has no credentials")
        return self.with_credentials(self.credentials.ca.parent, role)

    def merged(self, d: Mapping[str, Any], where: str) -> BusConfig:
        """A copy with the fields named in ``d`` replaced (values checked)."""
        known = {f.name for f in fields(self)} - {"extra"}
        changes: dict[str, Any] = {}
        for name, value in d.items():
            if name not in known:
                raise BusConfigError(f"{where}.{name}: unknown key (known: {sorted(known)})")
            changes[name] = _coerce(name, value, f"{where}.{name}")
        try:
            return replace(self, **changes)
        except BusConfigError as exc:
            raise BusConfigError(f"{where}: {exc}") from None

    def to_env(self) -> dict[str, str]:
        """Environment variables that make a child's :meth:`from_env` equal this."""
        env = {
            "MODE": self.mode,
            "CONNECT": ",".join(self.connect),
            "LEASE_MS": str(self.lease_ms),
            "LOWLATENCY": "1" if self.lowlatency else "0",
            "SHARED_MEMORY": "1" if self.shared_memory else "0",
            "THREADS": str(self.threads),
        }
        if self.listen is not None:
            env["LISTEN"] = ",".join(self.listen)
        env["SECURE"] = "1" if self.secure else "0"
        if self.credentials is not None:
            env["CREDENTIALS"] = str(self.credentials.ca.parent)
            env["ROLE"] = self.credentials.role
        return {ENV_PREFIX + k: v for k, v in env.items()}

    def to_zenoh(self) -> zenoh.Config:
        """The :class:`zenoh.Config` for this bus configuration."""
        conf = zenoh.Config()
        for key, value in self.zenoh_items().items():
            conf.insert_json5(key, json.dumps(value))
        return conf

    def zenoh_items(self) -> dict[str, Any]:
        """The Zenoh config entries this sets, as ``{path: json value}``."""
        items: dict[str, Any] = {
            "mode": self.mode,
            "listen/endpoints": list(self.listen_endpoints),
            "connect/endpoints": list(self.connect),
            "scouting/multicast/enabled": False,
            "scouting/gossip/enabled": True,
            # Only the peer with the greater id dials: otherwise both dial and
            # each pair ends up with two links (measured: 26-28 instead of 16).
            "scouting/gossip/autoconnect_strategy": {"peer": {"to_peer": "greater-zid"}},
            # open() would otherwise wait 500 ms for scouting; readiness is
            # checked explicitly instead (wait_matched / wait_for_peers).
            "scouting/delay": 0,
            "transport/shared_memory/enabled": self.shared_memory,
            "transport/link/tx/lease": self.lease_ms,
            "transport/link/tx/keep_alive": self.keep_alive,
            "connect/retry": {
                "period_init_ms": min(100, self.retry_max_ms),
                "period_max_ms": self.retry_max_ms,
                "period_increase_factor": 2,
            },
        }
        if self.lowlatency:
            items["transport/unicast/lowlatency"] = True
            items["transport/unicast/qos/enabled"] = False
        if self.secure:
            if self.credentials is None:
                raise BusConfigError(
                    "secure: secure mode needs the run's credentials "
                    "(BusConfig.with_credentials, or FORMATION_ZENOH_CREDENTIALS and _ROLE)"
                )
            items.update(self.credentials.zenoh_items())
        items.update(self.extra)
        return items


def _env_section(env: Mapping[str, str]) -> dict[str, Any]:
    """Every ``FORMATION_ZENOH_*`` variable set in ``env``, as :meth:`BusConfig.merged` takes it."""
    return {**env_values(env, tuple(_ENV_PARSERS)), **_env_credentials(env)}


def env_values(env: Mapping[str, str], names: Sequence[str]) -> dict[str, Any]:
    """The fields among ``names`` whose ``FORMATION_ZENOH_*`` variable is set in ``env``,
    parsed by the one parser of each (errors name the variable). A ``FORMATION_ZENOH_*``
    variable that is none of :data:`ENV_NAMES` is refused: a misspelt one would do nothing."""
    unknown = sorted(k for k in env if k.startswith(ENV_PREFIX) and k not in ENV_NAMES)
    if unknown:
        raise BusConfigError(f"{unknown[0]}: unknown variable (known: {', '.join(ENV_NAMES)})")
    where = {name: ENV_PREFIX + name.upper() for name in names}
    return {name: _ENV_PARSERS[name](env[var], var) for name, var in where.items() if var in env}


def env_labels(env: Mapping[str, str]) -> dict[str, str]:
    """Field -> the ``FORMATION_ZENOH_*`` variable set in ``env`` it comes from (secure: what
    asks for it, SECURE=1 or CREDENTIALS), for :func:`bus.sources.name_sources`."""
    labels = {name: ENV_PREFIX + name.upper() for name in _ENV_PARSERS
              if ENV_PREFIX + name.upper() in env and name != "secure"}  # fmt: skip
    if env.get(ENV_PREFIX + "SECURE", "").strip().lower() in _TRUE:
        labels["secure"] = ENV_PREFIX + "SECURE=1"
    elif ENV_PREFIX + "CREDENTIALS" in env:
        labels["secure"] = ENV_PREFIX + "CREDENTIALS"
    return labels


def _env_credentials(env: Mapping[str, str]) -> dict[str, Any]:
    """CREDENTIALS + ROLE: load that role's credentials (and so imply SECURE)."""
    folder, role = (_not_empty(env, ENV_PREFIX + name) for name in ("CREDENTIALS", "ROLE"))
    if not folder and not role:
        return {}
    if not folder or not role:
        have, need = ("CREDENTIALS", "ROLE") if folder else ("ROLE", "CREDENTIALS")
        raise BusConfigError(f"{ENV_PREFIX}{have} is set but {ENV_PREFIX}{need} is not")
    if _bool_text(env.get(ENV_PREFIX + "SECURE", "1"), ENV_PREFIX + "SECURE") is False:
        raise BusConfigError(f"{ENV_PREFIX}CREDENTIALS is set but {ENV_PREFIX}SECURE=0")
    try:
        creds = RunCredentials.load(folder).for_role(role)
    except CredentialsError as exc:
        raise BusConfigError(f"{ENV_PREFIX}CREDENTIALS: {exc}") from None
    return {"secure": True, "credentials": creds}


def _not_empty(env: Mapping[str, str], var: str) -> str:
    """``env[var]`` stripped ("" if unset); set but empty is refused: unset it instead."""
    value = env.get(var, "").strip()
    if var in env and not value:
        raise BusConfigError(f"{var} is set but empty: give it a value, or unset it")
    return value


def _int_text(raw: str, where: str) -> int:
    try:
        return int(raw)
    except ValueError:
        raise BusConfigError(f"{where}: must be an integer, got {raw!r}") from None


_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")  # a switch's spellings


def _bool_text(raw: str, where: str) -> bool:
    low = raw.strip().lower()
    if low in _TRUE:
        return True
    if low in _FALSE:
        return False
    empty = " (empty: unset it instead)" if not low else ""
    raise BusConfigError(f"{where}: must be 0/1 or true/false, got {raw!r}{empty}")


def _endpoints_text(raw: str, where: str) -> list[str]:
    return [e.strip() for e in raw.split(",") if e.strip()]


def _checked_mode(mode: object, where: str) -> str:
    if mode not in MODES:
        raise BusConfigError(f"{where}: must be one of {MODES}, got {mode!r}")
    return str(mode)


# BusConfig field -> the parser of FORMATION_ZENOH_<FIELD> (CREDENTIALS + ROLE: _env_credentials)
_ENV_PARSERS: dict[str, Callable[[str, str], Any]] = {
    "mode": lambda raw, where: _checked_mode(raw.strip(), where),
    "listen": _endpoints_text,
    "connect": _endpoints_text,
    "lease_ms": _int_text,
    "lowlatency": _bool_text,
    "secure": _bool_text,
    "shared_memory": _bool_text,
    "threads": _int_text,
}
# Every FORMATION_ZENOH_* variable a process reads: the fields', and the credentials' two.
ENV_NAMES = tuple(sorted([ENV_PREFIX + name.upper() for name in _ENV_PARSERS]
                         + [ENV_PREFIX + "CREDENTIALS", ENV_PREFIX + "ROLE"]))  # fmt: skip


def _coerce(name: str, value: Any, where: str) -> Any:
    """Check the type of one scenario/env value; messages name ``where``."""
    if name in ("listen", "connect"):
        if isinstance(value, str):
            value = [value]
        if not isinstance(value, Sequence) or not all(isinstance(v, str) for v in value):
            raise BusConfigError(f"{where}: must be a list of endpoint strings, got {value!r}")
        return tuple(value)
    if name in ("lease_ms", "keep_alive", "retry_max_ms", "threads"):
        if isinstance(value, bool) or not isinstance(value, int):
            raise BusConfigError(f"{where}: must be an integer, got {value!r}")
        return value
    if name in _BOOL_FIELDS:
        if not isinstance(value, bool):
            raise BusConfigError(f"{where}: must be true or false, got {value!r}")
        return value
    if name == "credentials" and not isinstance(value, SecureConfig):
        raise BusConfigError(
            f"{where}: credentials are made per run by the launcher (--credentials DIR), "
            "not set in a scenario"
        )
    if name == "mode" and not isinstance(value, str):
        _checked_mode(value, where)  # never one of MODES: refused, named here
    return value


def _validate(cfg: BusConfig) -> None:
    _checked_mode(cfg.mode, "mode")
    if cfg.lease_ms < 100:
        raise BusConfigError(f"lease_ms: must be >= 100, got {cfg.lease_ms}")
    if cfg.keep_alive < 1:
        raise BusConfigError(f"keep_alive: must be >= 1, got {cfg.keep_alive}")
    if cfg.retry_max_ms < 10:
        raise BusConfigError(f"retry_max_ms: must be >= 10, got {cfg.retry_max_ms}")
    if not 0 <= cfg.threads <= MAX_THREADS:
        raise BusConfigError(f"threads: must be 0 (Zenoh's default) to {MAX_THREADS}, "
                             f"got {cfg.threads}")  # fmt: skip
    for ep in cfg.connect:
        _check_endpoint(ep, "connect")
    for ep in cfg.listen or ():
        if _host(_check_endpoint(ep, "listen")) in _UNSPECIFIED_HOSTS:
            raise BusConfigError(f"listen: {ep!r} listens on all interfaces; name an address")
    _validate_secure(cfg)
    if cfg.mode == "client" and cfg.listen:
        raise BusConfigError("listen: a client cannot listen; use peer or router mode")
    if cfg.mode == "client" and not cfg.connect:
        raise BusConfigError("connect: client mode needs a router endpoint to connect to")
    if cfg.mode == "router" and not cfg.listen:
        raise BusConfigError("listen: router mode needs an explicit listen endpoint")


def _validate_secure(cfg: BusConfig) -> None:
    if cfg.credentials is not None and not isinstance(cfg.credentials, SecureConfig):
        raise BusConfigError(f"credentials: must be a SecureConfig, got {cfg.credentials!r}")
    if cfg.credentials is not None and not cfg.secure:
        raise BusConfigError("credentials: given but secure is false")
    for where, eps in (("connect", cfg.connect), ("listen", cfg.listen or ())):
        for ep in eps:
            is_tls = ep.startswith("tls/")
            if cfg.secure and not is_tls:
                raise BusConfigError(
                    f"{where}: secure mode accepts only tls/ endpoints, got {ep!r}"
                )
            if is_tls and not cfg.secure:
                raise BusConfigError(f"{where}: {ep!r} is a TLS endpoint; set secure = true")


def _check_endpoint(ep: str, where: str) -> str:
    """Return the address part of ``proto/address``; raise if malformed."""
    proto, sep, addr = ep.partition("/")
    if not sep or not proto or not addr:
        raise BusConfigError(f"{where}: endpoint must look like tcp/127.0.0.1:7447, got {ep!r}")
    return addr.split("#", 1)[0].split("?", 1)[0]


def _host(addr: str) -> str:
    host, _, _port = addr.rpartition(":")
    return host


def open_session(cfg: BusConfig | None = None, *, exact_threads: bool = True) -> zenoh.Session:
    """Open a Zenoh session for ``cfg`` (defaults + environment if None).

    Use it as a context manager so the session is closed on every path;
    an unclosed session with callback subscribers keeps the process alive.
    ``exact_threads=False``: a process whose Zenoh already runs on another thread count
    (``cfg.threads`` is read once per process, :mod:`bus.runtime`) opens the session all the
    same; a launcher that starts several runs does, its children get the run's count.
    """
    cfg = BusConfig.from_env() if cfg is None else cfg
    conf = cfg.to_zenoh()
    refused = claim_runtime(cfg.threads)
    if refused and exact_threads:
        raise BusConfigError(refused)
    return zenoh.open(conf)


def publisher(
    session: zenoh.Session,
    key: str,
    reliable: bool | None = None,
    *,
    priority: zenoh.Priority | None = None,
    express: bool | None = None,
) -> zenoh.Publisher:
    """Declare a publisher on ``key`` with the QoS its traffic needs.

    ``reliable=True`` (sensor, command, share, control): reliable transport
    and CongestionControl.BLOCK. A lock-step run waits for every message of
    a tick, so a message dropped on a full queue (DROP lost 10-27% of a
    flood here; BLOCK none) would stall or desynchronise the run; BLOCK
    instead slows the sender to the receiver's pace. ``express`` skips
    batching: these are small, latency-bound messages.

    ``reliable=False`` (telemetry): best effort, DROP, low priority, batched,
    so a slow dashboard can never hold back the control loop.

    ``reliable=None`` picks by the key's channel: telemetry is unreliable,
    everything else reliable. All reliable traffic shares one priority so
    messages between two processes stay in publication order (different
    priorities use different queues and could overtake each other).
    """
    if reliable is None:
        reliable = _channel_of(key) is not Channel.TELEMETRY
    if reliable:
        return session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
            priority=priority or zenoh.Priority.DATA_HIGH,
            express=True if express is None else express,
        )
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.DROP,
        reliability=zenoh.Reliability.BEST_EFFORT,
        priority=priority or zenoh.Priority.DATA_LOW,
        express=False if express is None else express,
    )


def _channel_of(key: str) -> Channel | None:
    try:
        return parse(key).channel
    except BusKeyError:
        return None


def wait_matched(pub: zenoh.Publisher, timeout: float) -> bool:
    """Wait until some subscriber matches ``pub``; False on timeout.

    Subscriptions propagate asynchronously: a put made before the match is
    silently lost even with BLOCK, so lock-step senders wait here first.
    """
    matched = threading.Event()

    def on_status(status: Any) -> None:
        if getattr(status, "matching", status):
            matched.set()

    listener = pub.declare_matching_listener(on_status)
    try:
        on_status(pub.matching_status)
        return matched.wait(timeout)
    finally:
        listener.undeclare()


def wait_for_peers(session: zenoh.Session, count: int, timeout: float) -> bool:
    """Wait until ``session`` has at least ``count`` transports; False on timeout.

    Peers connect in the background, so a publisher that must not lose its
    first messages waits here (or on a matching listener) before it starts.
    The transport listener only wakes this thread, which does the counting:
    with ``history=True`` Zenoh calls it while the declaration still holds
    the session, and touching ``session.info`` there raises "Already mutably
    borrowed" (measured with 1.10.2).
    """
    changed = threading.Event()
    deadline = time.monotonic() + timeout

    def enough() -> bool:
        info = session.info
        return len(info.peers_zid()) + len(info.routers_zid()) >= count

    listener = session.info.declare_transport_events_listener(
        lambda _event: changed.set(), history=True
    )
    try:
        while not enough():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            changed.wait(remaining)
            changed.clear()
        return True
    finally:
        listener.undeclare()
