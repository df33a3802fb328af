"""Secure mode: per-run credentials (mutual TLS) and the run's access control.

Only the run's own processes can join the bus, and each can publish only what
its role may (see ``docs/security.md`` for the threat model):

* **Joining.** The launcher creates a certificate authority for the run and
  one certificate per role (:meth:`RunCredentials.create`); the CA's private
  key is never written, so nobody can issue another certificate for the run.
  Every Zenoh link is TLS with client authentication both ways (mutual TLS)
  and only TLS links are accepted, so a session without a certificate of the
  run's CA cannot open a link at all.
* **Publishing.** Each certificate's common name (CN) names its role;
  Zenoh's access control (:func:`acl_rules`) matches the peer at the other
  end of a link by that CN, denies by default, and allows each role only its
  own keys. Every process enforces the rules on what it *receives*
  (ingress) and on what it forwards (egress), so a forged message is dropped
  by its receiver whatever the sender's configuration says.

Roles and their rights (keys under ``formation/<run>/``; ``bus.keys``):

=========== ========================================== ==========================================
role        publishes                                  subscribes to
=========== ========================================== ==========================================
plant       ``sensor/*``, ``control/plant``,           ``command/*``, ``control/launcher``
            ``telemetry/plant``
agent/i     ``command/i``, ``share/i``, ``control/i``, ``sensor/i``, ``share/*``,
            ``telemetry/i``                            ``control/launcher``
launcher    ``control/launcher``                       the whole run (in-process monitors)
recorder    ``control/recorder``                       ``telemetry/*``, ``control/launcher``
router      forwards what it has already checked       the whole run
=========== ========================================== ==========================================

Every role also holds the liveliness token ``alive/<role>`` and watches
``alive/**``. The certificates themselves (``cryptography``) are made and
checked in :mod:`bus.certificates`, imported only when needed, so a process
that does not run secure never loads it.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bus import keys

PLANT, LAUNCHER, RECORDER, ROUTER = keys.PLANT, keys.LAUNCHER, keys.RECORDER, "router"
NAMED_ROLES = (PLANT, LAUNCHER, RECORDER, ROUTER)
MANIFEST = "credentials.json"
CA_CERT = "ca.pem"

# Runs last minutes to days; a stolen certificate of a finished run is useless
# anyway (nobody else uses its CA), so the bound matters little. 30 days keeps
# a long compose deployment alive.
DEFAULT_VALIDITY_DAYS = 30
# Names every certificate answers to (subjectAltName): loopback, plus any
# hosts the caller adds (compose service names).
DEFAULT_HOSTS = ("localhost", "127.0.0.1", "::1")

_AGENT_RE = re.compile(r"agent/(0|[1-9][0-9]{0,5})")


class CredentialsError(ValueError):
    """Credentials that are missing, unreadable or do not fit; the text says which."""


# --------------------------------------------------------------------------- roles


def check_security_role(role: str) -> str:
    """Return ``role`` if secure mode knows it (plant, launcher, recorder, router, agent/<n>)."""
    if role in NAMED_ROLES or (isinstance(role, str) and _AGENT_RE.fullmatch(role)):
        return role
    raise CredentialsError(f"role must be one of {list(NAMED_ROLES)} or 'agent/<n>', got {role!r}")


def team_roles(n_agents: int, *, recorder: bool = False, router: bool = False) -> list[str]:
    """The roles of a run: plant, launcher, agent/0..n-1, optionally recorder and router."""
    if isinstance(n_agents, bool) or not isinstance(n_agents, int) or n_agents < 0:
        raise CredentialsError(f"n_agents must be an int >= 0, got {n_agents!r}")
    roles = [PLANT, LAUNCHER, *(keys.agent_role(i) for i in range(n_agents))]
    if recorder:
        roles.append(RECORDER)
    if router:
        roles.append(ROUTER)
    return roles


def common_name(run_id: str, role: str) -> str:
    """The certificate CN of ``role`` in ``run_id``: ``"<role>@<run>"`` (what the ACL matches)."""
    return f"{check_security_role(role)}@{keys.check_run(run_id)}"


def role_file_stem(role: str) -> str:
    """File name stem for ``role`` (``agent/1`` -> ``agent-1``): no slash in file names."""
    return check_security_role(role).replace("/", "-")


@dataclass(frozen=True)
class RoleRights:
    """Key expressions a role may publish and subscribe to (full keys)."""

    publish: tuple[str, ...]
    subscribe: tuple[str, ...]
    token: str  # its liveliness token


def role_rights(run_id: str, role: str) -> RoleRights:
    """What ``role`` may do in ``run_id`` (the table in the module docstring)."""
    role = check_security_role(role)
    run = keys.check_run(run_id)
    from_launcher = keys.control(run, LAUNCHER)
    pub: tuple[str, ...]
    sub: tuple[str, ...]
    if role == PLANT:
        pub = (keys.any_sensor(run), keys.control(run, PLANT), keys.telemetry(run, PLANT))
        sub = (keys.any_command(run), from_launcher)
    elif role == LAUNCHER:
        pub = (from_launcher,)
        sub = (keys.everything(run),)
    elif role == RECORDER:
        pub = (keys.control(run, RECORDER),)
        sub = (keys.any_telemetry(run), from_launcher)
    elif role == ROUTER:
        pub = (keys.everything(run),)
        sub = (keys.everything(run),)
    else:
        i = int(role.split("/")[1])
        pub = (
            keys.command(run, i),
            keys.share(run, i),
            keys.control(run, i),
            keys.telemetry(run, i),
        )
        sub = (keys.sensor(run, i), keys.any_share(run), from_launcher)
    token = keys.any_alive(run) if role == ROUTER else keys.alive(run, role)
    return RoleRights(publish=pub, subscribe=(*sub, keys.any_alive(run)), token=token)


# --------------------------------------------------------------------------- ACL

_PUT = ["put"]
_DECLARE_SUB = ["declare_subscriber"]
_TOKEN = ["liveliness_token"]
_WATCH = ["declare_liveliness_subscriber", "liveliness_query"]


def _rule(rule_id: str, messages: list[str], flow: str, key_exprs: Iterable[str]) -> dict:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": [flow],
        "messages": list(messages),
        "key_exprs": list(dict.fromkeys(key_exprs)),
    }


def acl_rules(run_id: str, roles: Sequence[str]) -> dict[str, Any]:
    """Zenoh's ``access_control`` section for a run with ``roles``. Pure.

    Default deny; for each role (a subject matched by its certificate CN,
    :func:`common_name`) it allows, on links to a process of that role:

    * ingress (what it sends us): puts on its own keys, subscriptions on what
      it may read, its own liveliness token, and watching ``alive/**``;
    * egress (what we send it): puts on what it may read, and our own
      subscriptions, tokens and liveliness interest (on the run's keys only).

    Everything else (deletes, queries, queryables, other runs' keys, any
    peer without a run certificate) is denied. Decision order in Zenoh:
    explicit deny > explicit allow > default.
    """
    run = keys.check_run(run_id)
    roles = list(dict.fromkeys(check_security_role(r) for r in roles))
    if not roles:
        raise CredentialsError("acl_rules: no roles")
    # Two rules are the same for every role: shared, so the section (which
    # Zenoh parses slowly: ~20 ms for 300 rules) stays small for big teams.
    watch_in = _rule("run:watch-in", _WATCH, "ingress", [keys.any_alive(run)])
    declare_out = _rule(
        "run:declare-out", _DECLARE_SUB + _TOKEN + _WATCH, "egress", [keys.everything(run)]
    )
    rules: list[dict] = [watch_in, declare_out]
    subjects: list[dict] = []
    policies: list[dict] = []
    for role in roles:
        rights = role_rights(run, role)
        rid = role_file_stem(role)
        own = [
            _rule(f"{rid}:publish-in", _PUT, "ingress", rights.publish),
            _rule(f"{rid}:subscribe-in", _DECLARE_SUB, "ingress", rights.subscribe),
            _rule(f"{rid}:token-in", _TOKEN, "ingress", [rights.token]),
            _rule(f"{rid}:deliver-out", _PUT, "egress", rights.subscribe),
        ]
        rules += own
        subject = f"role:{role}"
        subjects.append({"id": subject, "cert_common_names": [common_name(run, role)]})
        policies.append(
            {
                "id": f"policy:{role}",
                "rules": [r["id"] for r in own] + [watch_in["id"], declare_out["id"]],
                "subjects": [subject],
            }
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


# --------------------------------------------------------------------------- certificates


@dataclass(frozen=True)
class SecureConfig:
    """One process's credentials: file paths, its role and the run's roster.

    ``roles`` is every role of the run (the ACL names them all).
    """

    ca: Path
    cert: Path
    key: Path
    role: str
    run_id: str
    roles: tuple[str, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "roles", tuple(self.roles))
        for name in ("ca", "cert", "key"):
            object.__setattr__(self, name, Path(getattr(self, name)))
        check_security_role(self.role)
        keys.check_run(self.run_id)
        if self.role not in self.roles:
            raise CredentialsError(f"role {self.role!r} is not one of the run's {list(self.roles)}")

    def check_files(self) -> None:
        """Raise :class:`CredentialsError` naming the first file that is missing or wrong.

        Checked here so that a bad file fails with one clear line instead of a
        bus on which every message is silently denied: the files exist, the
        key is private (no group/other bits), the certificate is this role's
        (its CN), signed by the CA, in its validity period, and matches the key.
        """
        for what, path in (("CA certificate", self.ca), ("certificate", self.cert)):
            if not path.is_file():
                raise CredentialsError(f"{what} for {self.role}: no file {path}")
        if not self.key.is_file():
            raise CredentialsError(f"private key for {self.role}: no file {self.key}")
        mode = self.key.stat().st_mode & 0o777
        if mode & 0o077:
            raise CredentialsError(
                f"private key {self.key} is readable by others (mode {mode:o}); chmod 600 it"
            )
        from bus import certificates  # cryptography is imported only when it is needed

        try:
            certificates.check(self.ca, self.cert, self.key, common_name(self.run_id, self.role))
        except certificates.CertificateError as exc:
            raise CredentialsError(str(exc)) from None

    def require_run(self, run_id: str) -> None:
        """Raise unless these credentials are for ``run_id`` (else every key is denied)."""
        if run_id != self.run_id:
            raise CredentialsError(f"credentials are for run {self.run_id!r}, not {run_id!r}")

    def zenoh_items(self) -> dict[str, Any]:
        """Zenoh config entries: TLS only, mutual authentication, the run's ACL."""
        tls = "transport/link/tls/"
        return {
            # Only TLS links, in and out: a plain tcp/ endpoint can neither be
            # listened on nor dialled, and gossip can only offer TLS locators.
            "transport/link/protocols": ["tls"],
            tls + "root_ca_certificate": str(self.ca),
            tls + "listen_certificate": str(self.cert),
            tls + "listen_private_key": str(self.key),
            tls + "connect_certificate": str(self.cert),
            tls + "connect_private_key": str(self.key),
            tls + "enable_mtls": True,
            # Identity is the certificate (signed by the run's CA) and its CN
            # (checked by the ACL), not the host name: gossip dials peers by IP
            # and a compose service by its name, so names are not checked.
            tls + "verify_name_on_connect": False,
            "access_control": acl_rules(self.run_id, self.roles),
        }


@dataclass(frozen=True)
class RunCredentials:
    """The credentials of one run, in ``folder`` (mode 0700, files 0600).

    Layout: ``ca.pem`` (the run's CA certificate), ``<role>.pem`` and
    ``<role>.key`` per role (``agent/1`` -> ``agent-1.pem``), and
    ``credentials.json`` (run id, roles, common names). No CA key: it is
    discarded once the role certificates are signed.
    """

    folder: Path
    run_id: str
    roles: tuple[str, ...]

    @classmethod
    def create(
        cls,
        folder: str | os.PathLike,
        run_id: str,
        roles: Sequence[str],
        *,
        hosts: Sequence[str] = (),
        validity_days: int = DEFAULT_VALIDITY_DAYS,
    ) -> RunCredentials:
        """Make a CA and one certificate + key per role in ``folder`` (new or empty).

        ``hosts`` are extra names/addresses put in every certificate's
        subjectAltName (e.g. compose service names); loopback is always there.
        """
        run_id = keys.check_run(run_id)
        roles = tuple(dict.fromkeys(check_security_role(r) for r in roles))
        if not roles:
            raise CredentialsError("credentials: no roles given")
        if (
            isinstance(validity_days, bool)
            or not isinstance(validity_days, int)
            or not (1 <= validity_days <= 3650)
        ):
            raise CredentialsError(f"validity_days must be 1..3650, got {validity_days!r}")
        from bus import certificates  # cryptography is imported only when it is needed

        hosts = (*DEFAULT_HOSTS, *hosts)
        try:
            certificates.san(hosts)  # refuse a bad name before anything is written
        except certificates.CertificateError as exc:
            raise CredentialsError(str(exc)) from None
        folder = Path(folder)
        _make_private_dir(folder)
        try:
            entries = [(r, common_name(run_id, r), role_file_stem(r)) for r in roles]
            certificates.write_credentials(folder, run_id, entries, hosts, validity_days, CA_CERT,
                                           MANIFEST)  # fmt: skip
        except OSError as exc:
            raise CredentialsError(f"credentials: cannot write in {folder}: {exc}") from None
        return cls(folder, run_id, roles)

    @classmethod
    def load(cls, folder: str | os.PathLike) -> RunCredentials:
        """Read the manifest of a credentials folder made by :meth:`create`."""
        folder = Path(folder)
        path = folder / MANIFEST
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            run_id, roles = data["run_id"], data["roles"]
        except FileNotFoundError:
            raise CredentialsError(f"credentials: no {MANIFEST} in {folder}") from None
        except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as exc:
            raise CredentialsError(f"credentials: cannot read {path}: {exc}") from None
        if not isinstance(roles, list) or not all(isinstance(r, str) for r in roles):
            raise CredentialsError(f"credentials: {path}: 'roles' must be a list of names")
        try:
            keys.check_run(run_id)
            roles = tuple(check_security_role(r) for r in roles)
        except (keys.BusKeyError, CredentialsError) as exc:
            raise CredentialsError(f"credentials: {path}: {exc}") from None
        return cls(folder, run_id, roles)

    def for_role(self, role: str) -> SecureConfig:
        """The :class:`SecureConfig` of ``role`` (its files checked)."""
        if role not in self.roles:
            raise CredentialsError(
                f"credentials in {self.folder} have no role {role!r} (roles: {list(self.roles)})"
            )
        stem = role_file_stem(role)
        cfg = SecureConfig(
            ca=self.folder / CA_CERT,
            cert=self.folder / f"{stem}.pem",
            key=self.folder / f"{stem}.key",
            role=role,
            run_id=self.run_id,
            roles=self.roles,
        )
        cfg.check_files()
        return cfg


def _make_private_dir(folder: Path) -> None:
    """Create ``folder`` (mode 0700) or accept an existing empty one; tighten its mode."""
    try:
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as exc:
        raise CredentialsError(f"credentials: cannot create {folder}: {exc}") from None
    if not folder.is_dir():
        raise CredentialsError(f"credentials: {folder} is not a directory")
    if any(folder.iterdir()):
        raise CredentialsError(f"credentials: {folder} is not empty; use a fresh folder per run")
    folder.chmod(0o700)


# --------------------------------------------------------------------------- CLI


def main(argv: Sequence[str] | None = None) -> int:
    """``formation credentials create|show``: credentials for runs started by hand (compose)."""
    import argparse

    parser = argparse.ArgumentParser(
        prog="formation credentials", description=__doc__.split("\n")[0]
    )
    sub = parser.add_subparsers(dest="cmd", required=True)
    mk = sub.add_parser("create", help="a CA and one certificate per role, in a new folder")
    mk.add_argument("folder", help="new or empty folder (created with mode 0700)")
    mk.add_argument("--run-id", required=True, help="the run the credentials are for")
    mk.add_argument("--agents", type=int, required=True, help="number of agents (agent/0..n-1)")
    mk.add_argument("--recorder", action="store_true", help="also a recorder certificate")
    mk.add_argument("--router", action="store_true", help="also a router certificate")
    mk.add_argument(
        "--host", action="append", default=[], help="extra name/address in every certificate"
    )
    mk.add_argument("--validity-days", type=int, default=DEFAULT_VALIDITY_DAYS)
    mk.add_argument(
        "--reuse",
        action="store_true",
        help="keep an existing folder if it is for this run and has these roles (compose restarts)",
    )
    show = sub.add_parser("show", help="check a credentials folder and print its roles")
    show.add_argument("folder")
    args = parser.parse_args(argv)
    try:
        if args.cmd == "create":
            roles = team_roles(args.agents, recorder=args.recorder, router=args.router)
            if args.reuse and (Path(args.folder) / MANIFEST).exists():
                creds = _reusable(args.folder, args.run_id, roles)
            else:
                creds = RunCredentials.create(
                    args.folder,
                    args.run_id,
                    roles,
                    hosts=args.host,
                    validity_days=args.validity_days,
                )
        else:
            creds = RunCredentials.load(args.folder)
        for role in creds.roles:
            creds.for_role(role)  # every file checked
    except (CredentialsError, keys.BusKeyError) as exc:
        parser.exit(2, f"{parser.prog}: {exc}\n")
    print(json.dumps({"folder": str(creds.folder), "run_id": creds.run_id, "roles": creds.roles}))
    return 0


def _reusable(folder: str, run_id: str, roles: Sequence[str]) -> RunCredentials:
    """Existing credentials in ``folder`` if they are for ``run_id`` and hold ``roles``."""
    creds = RunCredentials.load(folder)
    if creds.run_id != run_id:
        raise CredentialsError(
            f"{folder} holds credentials for run {creds.run_id!r}, not {run_id!r}"
        )
    missing = [r for r in roles if r not in creds.roles]
    if missing:
        raise CredentialsError(f"{folder} has no credentials for {missing}")
    return creds


if __name__ == "__main__":
    raise SystemExit(main())
