"""Certificates of secure mode (``cryptography``): made per run, checked per role.

Imported by :mod:`bus.security` only when a run is secure, so other processes do not pay
for loading ``cryptography``. It knows files and names only as it is given them (no import of
:mod:`bus.security`); its problems are :class:`CertificateError`, which bus.security reports as
its own ``CertificateError``.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import re
from collections.abc import Iterable, Sequence
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.asymmetric.types import PrivateKeyTypes
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID


class CertificateError(ValueError):
    """A certificate or key that cannot be read or does not fit; the text names the file."""


def check(ca_path: Path, cert_path: Path, key_path: Path, want: str) -> None:
    """The certificate's CN is ``want``, it is signed by the CA, valid now, and matches the
    key; else :class:`CertificateError` naming the file."""

    ca, cert = _read_cert(ca_path), _read_cert(cert_path)
    key = _read_key(key_path)
    cns = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
    if cns != [want]:
        raise CertificateError(f"certificate {cert_path}: CN {cns} is not {want!r}")
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        raise CertificateError(
            f"certificate {cert_path} is not signed by the run's CA {ca_path}"
        ) from None
    now = dt.datetime.now(dt.UTC)
    if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
        raise CertificateError(
            f"certificate {cert_path} is valid only from {cert.not_valid_before_utc} "
            f"to {cert.not_valid_after_utc}"
        )
    # Public keys compare by value (cryptography >= 41), whatever their algorithm.
    if key.public_key() != cert.public_key():
        raise CertificateError(f"private key {key_path} does not match {cert_path}")


def _read_cert(path: Path) -> x509.Certificate:
    try:
        return x509.load_pem_x509_certificate(path.read_bytes())
    except (OSError, ValueError) as exc:
        raise CertificateError(f"cannot read certificate {path}: {exc}") from None


def _read_key(path: Path) -> PrivateKeyTypes:
    try:
        return serialization.load_pem_private_key(path.read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as exc:
        raise CertificateError(f"cannot read private key {path}: {exc}") from None


def _new_key() -> ec.EllipticCurvePrivateKey:
    # P-256: fast TLS handshakes, supported by rustls (Zenoh's TLS).
    return ec.generate_private_key(ec.SECP256R1())


_HOST_RE = re.compile(r"[A-Za-z0-9]([A-Za-z0-9-]{0,62})(\.[A-Za-z0-9]([A-Za-z0-9-]{0,62}))*")


def san(hosts: Iterable[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for host in dict.fromkeys(hosts):
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            if not (isinstance(host, str) and _HOST_RE.fullmatch(host)):
                raise CertificateError(
                    f"host {host!r} is neither an IP address nor a host name"
                ) from None
            names.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(names)


def _name(cn: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "formation"),
            x509.NameAttribute(NameOID.COMMON_NAME, cn),
        ]
    )


_KeyAndCert = tuple[ec.EllipticCurvePrivateKey, x509.Certificate]


def _issue_ca(run_id: str, now: dt.datetime, days: int) -> _KeyAndCert:
    key = _new_key()
    name = _name(f"formation run CA {run_id}")
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))  # tolerate small clock skew
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=False,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def _issue_leaf(
    ca_key: ec.EllipticCurvePrivateKey,
    ca_cert: x509.Certificate,
    cn: str,
    hosts: Iterable[str],
    now: dt.datetime,
    days: int,
) -> _KeyAndCert:
    key = _new_key()
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=False,
                crl_sign=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        # Every process is both a TLS server (it listens) and a client (it dials).
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .add_extension(san(hosts), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


def _write_private(path: Path, data: bytes) -> None:
    """Write ``data`` to a new file created with mode 0600 (never briefly wider)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def write_credentials(
    folder: Path,
    run_id: str,
    roles: Sequence[tuple[str, str, str]],
    hosts: Sequence[str],
    validity_days: int,
    ca_file: str,
    manifest_file: str,
) -> None:
    """The CA (its key kept in memory only), each role's certificate and key, the manifest.

    ``roles`` are (role, common name, file stem) triples.
    """
    now = dt.datetime.now(dt.UTC)
    ca_key, ca_cert = _issue_ca(run_id, now, validity_days)
    pem = serialization.Encoding.PEM
    _write_private(folder / ca_file, ca_cert.public_bytes(pem))
    for _role, cn, stem in roles:
        key, cert = _issue_leaf(ca_key, ca_cert, cn, hosts, now, validity_days)
        _write_private(folder / f"{stem}.pem", cert.public_bytes(pem))
        _write_private(
            folder / f"{stem}.key",
            key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()),
        )
    manifest = {
        "run_id": run_id,
        "roles": [r for r, _, _ in roles],
        "common_names": {r: cn for r, cn, _ in roles},
        "not_after": (now + dt.timedelta(days=validity_days)).isoformat(),
    }
    _write_private(folder / manifest_file, (json.dumps(manifest, indent=2) + "\n").encode())
