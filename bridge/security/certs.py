"""``fjr certs``: a certificate authority and one certificate per role, for a lab without a PKI.

A convenience, not a PKI: one CA key on disk (``ca.key``, keep it off the robot's machines), no
revocation list, no OCSP. What it makes is what Zenoh's mutual TLS needs (docs/security.md): an
ECDSA P-256 key per role, its certificate signed by the CA with the role as common name (the
subject the access control names), subject alternative names for 127.0.0.1, localhost and the
given hosts (Zenoh checks the SAN, never the CN, against the endpoint's host), and both TLS
client and server use (a peer both listens and connects). Written with ``cryptography``.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

ROLES = ("controller", "drive", "gateway", "router", "viewer")
CA_NAME = "fjr-hil lab CA"
DEFAULT_DAYS = 365
DEFAULT_HOSTS = ("127.0.0.1", "localhost")


class CertificateError(ValueError):
    """A certificate set that cannot be written or read (one line naming the file and the cause)."""


@dataclass(frozen=True, slots=True)
class Written:
    """What ``init`` / ``issue`` wrote."""

    directory: Path
    files: tuple[Path, ...]
    hosts: tuple[str, ...]
    not_after: datetime.datetime


def _now() -> datetime.datetime:
    return datetime.datetime.now(datetime.UTC)


def _private_key() -> object:
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _write_key(path: Path, key: object) -> None:
    from cryptography.hazmat.primitives import serialization

    data = key.private_bytes(  # type: ignore[attr-defined]
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    # Readable by its owner only, from the first byte on (no window with the umask's mode).
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(descriptor, "wb") as out:
        out.write(data)


def _write_certificate(path: Path, certificate: object) -> None:
    from cryptography.hazmat.primitives import serialization

    path.write_bytes(certificate.public_bytes(serialization.Encoding.PEM))  # type: ignore[attr-defined]


def _alternative_names(hosts: Iterable[str]) -> list[object]:
    from cryptography import x509

    names: list[object] = []
    for host in dict.fromkeys(hosts):  # in order, once each
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            if not host or any(c.isspace() for c in host) or "/" in host:
                raise CertificateError(
                    f"--hosts: {host!r} is neither an IP address nor a host name"
                ) from None
            names.append(x509.DNSName(host))
    return names


def _ca(days: int) -> tuple[object, object]:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import NameOID

    key = _private_key()
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, CA_NAME)])
    now = _now()
    public = key.public_key()  # type: ignore[attr-defined]
    certificate = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(public)
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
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
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(public), critical=False)
        .sign(key, hashes.SHA256())  # type: ignore[arg-type]
    )
    return key, certificate


def sign(
    ca_key: object,
    ca_certificate: object,
    common_name: str,
    hosts: Sequence[str],
    days: int = DEFAULT_DAYS,
    not_before: datetime.datetime | None = None,
) -> tuple[object, object]:
    """(key, certificate) of ``common_name`` signed by the CA: SANs for ``hosts``, TLS server and
    client use, valid from ``not_before`` (default now, less 5 min of clock skew) for ``days``."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key = _private_key()
    start = not_before or _now() - datetime.timedelta(minutes=5)
    public = key.public_key()  # type: ignore[attr-defined]
    ca_public = ca_key.public_key()  # type: ignore[attr-defined]
    builder = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
        .issuer_name(ca_certificate.subject)  # type: ignore[attr-defined]
        .public_key(public)
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(start + datetime.timedelta(days=days))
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
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
            critical=False,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(public), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_public), critical=False)
    )
    names = _alternative_names(hosts)
    if names:
        builder = builder.add_extension(x509.SubjectAlternativeName(names), critical=False)  # type: ignore[arg-type]
    return key, builder.sign(ca_key, hashes.SHA256())  # type: ignore[arg-type]


def _hosts(extra: Sequence[str]) -> tuple[str, ...]:
    return tuple(dict.fromkeys([*DEFAULT_HOSTS, *(h.strip() for h in extra if h.strip())]))


def init(
    directory: Path, hosts: Sequence[str] = (), days: int = DEFAULT_DAYS, force: bool = False
) -> Written:
    """A new CA (``ca.pem``, ``ca.key``) and ``<role>.pem`` + ``<role>.key`` for every role of
    :data:`ROLES`. Refuses to overwrite an existing set unless ``force`` (its keys would be lost)."""
    if days < 1:
        raise CertificateError(f"--days: expected >= 1, found {days}")
    names = _hosts(hosts)
    _alternative_names(names)  # bad host names fail before anything is written
    directory.mkdir(parents=True, exist_ok=True)
    targets = [directory / "ca.pem", directory / "ca.key"]
    targets += [directory / f"{role}.{ext}" for role in ROLES for ext in ("pem", "key")]
    existing = [path.name for path in targets if path.exists()]
    if existing and not force:
        raise CertificateError(
            f"{directory}: already holds {', '.join(existing[:3])}{' …' if len(existing) > 3 else ''}; "
            "--force replaces the whole set (every host then needs the new files)"
        )
    ca_key, ca_certificate = _ca(days)
    _write_key(directory / "ca.key", ca_key)
    _write_certificate(directory / "ca.pem", ca_certificate)
    not_after = ca_certificate.not_valid_after_utc  # type: ignore[attr-defined]
    for role in ROLES:
        key, certificate = sign(ca_key, ca_certificate, role, names, days)
        _write_key(directory / f"{role}.key", key)
        _write_certificate(directory / f"{role}.pem", certificate)
    return Written(directory, tuple(targets), names, not_after)


def load_ca(directory: Path) -> tuple[object, object]:
    """(key, certificate) of the CA in ``directory`` (``ca.key``, ``ca.pem``)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    try:
        certificate = x509.load_pem_x509_certificate((directory / "ca.pem").read_bytes())
        key = serialization.load_pem_private_key((directory / "ca.key").read_bytes(), password=None)
    except FileNotFoundError as error:
        raise CertificateError(f"{error.filename}: not found (fjr certs init makes it)") from None
    except ValueError as error:
        raise CertificateError(f"{directory}: the CA's files cannot be read: {error}") from None
    return key, certificate


def issue(directory: Path, name: str, hosts: Sequence[str] = (), days: int = DEFAULT_DAYS) -> Written:
    """A new ``<name>.pem`` + ``<name>.key`` signed by the CA in ``directory``: a new role, another
    machine's own name, or a role's certificate renewed (rotation: docs/security.md)."""
    if not name or not all(c.isalnum() or c in "-_." for c in name):
        raise CertificateError(f"certificate name {name!r}: letters, digits, '-', '_' and '.' only")
    if days < 1:
        raise CertificateError(f"--days: expected >= 1, found {days}")
    names = _hosts(hosts)
    ca_key, ca_certificate = load_ca(directory)
    key, certificate = sign(ca_key, ca_certificate, name, names, days)
    _write_key(directory / f"{name}.key", key)
    _write_certificate(directory / f"{name}.pem", certificate)
    return Written(
        directory,
        (directory / f"{name}.pem", directory / f"{name}.key"),
        names,
        certificate.not_valid_after_utc,  # type: ignore[attr-defined]
    )
