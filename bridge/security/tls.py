"""Mutual TLS for a host's Zenoh session: its files, checked before the session opens, the Zenoh
configuration they make, and a probe of the endpoints it connects to.

Why a check and a probe of our own: Zenoh refuses a bad certificate, but a peer-mode session says
nothing and retries for ever, and the reason is only in Zenoh's log (../shared/notes/zenoh-security.md).
A host must instead fail at start-up with one line naming the endpoint and the cause. So this
module reads the host's own files with ``cryptography`` (missing, unreadable, expired, not signed by
the CA, key not matching) and, before Zenoh connects, makes one TLS handshake with Python's ``ssl``
to each endpoint, with the same CA and certificate: the peer's refusal, or its certificate's fault,
comes back as an exception with a reason.
"""

from __future__ import annotations

import contextlib
import datetime
import socket
import ssl
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: How long the probe waits after its handshake for the listener to refuse our certificate: a TLS
#: 1.3 server's refusal comes after the client has finished (measured: 10-100 ms here).
REFUSAL_WAIT_S = 0.3
RETRY_S = 0.05


class TlsSetupError(ValueError):
    """A TLS set-up that cannot work: one line naming the file or endpoint and the cause."""


@dataclass(frozen=True, slots=True)
class TlsFiles:
    """The three PEM files of one host."""

    ca: Path
    cert: Path
    key: Path
    role: str


def tls_files(tls: Any, role: str) -> TlsFiles:
    """The files ``role`` uses under ``[transport.zenoh.tls]``: ``dir``'s ``ca.pem`` and
    ``<role>.pem`` / ``<role>.key``, each overridden by an explicit ``ca`` / ``cert`` / ``key``."""
    folder = Path(tls.dir) if tls.dir else None

    def pick(explicit: str | None, name: str) -> Path:
        if explicit:
            return Path(explicit)
        assert folder is not None  # (the scenario's model requires dir or all three)
        return folder / name

    return TlsFiles(pick(tls.ca, "ca.pem"), pick(tls.cert, f"{role}.pem"), pick(tls.key, f"{role}.key"), role)


def _read(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise TlsSetupError(f"{path}: {what} not found (`fjr certs init DIR` writes a set)") from None
    except OSError as error:
        raise TlsSetupError(f"{path}: {what} cannot be read: {error.strerror}") from None


def check_files(files: TlsFiles, now: datetime.datetime | None = None) -> str:
    """The common name of this host's certificate, once its files can work: each readable PEM,
    the certificate signed by the CA, valid now, for TLS client and server, and the key its own.
    Raises :class:`TlsSetupError` naming the file and the cause."""
    from cryptography import x509
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives import serialization
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    try:
        ca = x509.load_pem_x509_certificate(_read(files.ca, "CA certificate"))
    except ValueError as error:
        raise TlsSetupError(f"{files.ca}: not a PEM certificate ({error})") from None
    try:
        certificate = x509.load_pem_x509_certificate(_read(files.cert, "certificate"))
    except ValueError as error:
        raise TlsSetupError(f"{files.cert}: not a PEM certificate ({error})") from None
    try:
        key = serialization.load_pem_private_key(_read(files.key, "private key"), password=None)
    except (ValueError, TypeError) as error:
        raise TlsSetupError(f"{files.key}: not an unencrypted PEM private key ({error})") from None
    now = now or datetime.datetime.now(datetime.UTC)
    for path, which in ((files.ca, ca), (files.cert, certificate)):
        if now > which.not_valid_after_utc:
            raise TlsSetupError(
                f"{path}: certificate expired on {which.not_valid_after_utc:%Y-%m-%d %H:%M} UTC"
            )
        if now < which.not_valid_before_utc:
            raise TlsSetupError(
                f"{path}: certificate not valid before {which.not_valid_before_utc:%Y-%m-%d %H:%M} UTC"
            )
    try:
        certificate.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        raise TlsSetupError(f"{files.cert}: not signed by the CA of {files.ca}") from None
    if key.public_key().public_bytes(  # type: ignore[union-attr]
        serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    ) != certificate.public_key().public_bytes(
        serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    ):
        raise TlsSetupError(f"{files.key}: not the private key of {files.cert}")
    try:
        usage = certificate.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    except x509.ExtensionNotFound:
        usage = None
    if usage is not None and ExtendedKeyUsageOID.CLIENT_AUTH not in usage:
        raise TlsSetupError(f"{files.cert}: not for TLS clients (no clientAuth extended key usage)")
    names = certificate.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if not names:
        raise TlsSetupError(f"{files.cert}: no common name (the subject the access control names)")
    return str(names[0].value)


def zenoh_tls_inserts(files: TlsFiles) -> dict[str, Any]:
    """JSON5 path -> value of a session that speaks TLS only, both ways with its certificate, and
    asks every peer for one signed by the CA (clients too: without ``enable_mtls`` a client sends no
    certificate and is refused, the notes found)."""
    return {
        "transport/link/protocols": ["tls"],
        "transport/link/tls/root_ca_certificate": str(files.ca),
        "transport/link/tls/listen_certificate": str(files.cert),
        "transport/link/tls/listen_private_key": str(files.key),
        "transport/link/tls/connect_certificate": str(files.cert),
        "transport/link/tls/connect_private_key": str(files.key),
        "transport/link/tls/enable_mtls": True,
        "transport/link/tls/verify_name_on_connect": True,
    }


def _host_port(endpoint: str) -> tuple[str, int]:
    address = endpoint.split("/", 1)[1].split("#", 1)[0]
    host, _, port = address.rpartition(":")
    host = host.strip("[]")
    if not host or not port.isdigit():
        raise TlsSetupError(f"zenoh endpoint {endpoint}: expected tls/HOST:PORT")
    return host, int(port)


def _cause(error: BaseException, files: TlsFiles | None) -> str:
    """The peer's answer, in words."""
    reason = getattr(error, "reason", None) or ""
    text = str(error)
    if isinstance(error, ssl.SSLCertVerificationError):
        message = getattr(error, "verify_message", "") or text
        if "expired" in message:
            return "its certificate has expired"
        if "Hostname mismatch" in message or "IP address mismatch" in message:
            return (
                f"its certificate is not valid for this address ({message}: no such subject alternative name)"
            )
        if "issuer" in message or "self-signed" in message or "self signed" in message:
            ca = files.ca if files else "this host's CA"
            return f"its certificate is not signed by the CA this host trusts ({ca})"
        return f"its certificate was refused: {message}"
    refused = {
        "TLSV13_ALERT_CERTIFICATE_REQUIRED": "it asked for a client certificate this host did not send",
        "TLSV1_ALERT_DECRYPT_ERROR": "it refused this host's certificate (not signed by the CA it trusts)",
        "TLSV1_ALERT_UNKNOWN_CA": "it refused this host's certificate (not signed by the CA it trusts)",
        "SSLV3_ALERT_BAD_CERTIFICATE": "it refused this host's certificate",
        "SSLV3_ALERT_CERTIFICATE_EXPIRED": "it refused this host's certificate as expired",
        "SSLV3_ALERT_CERTIFICATE_UNKNOWN": "it refused this host's certificate",
        "WRONG_VERSION_NUMBER": "it does not speak TLS (a tcp/ listener?)",
        "UNEXPECTED_EOF_WHILE_READING": "it closed the connection during the TLS handshake",
    }
    if reason in refused:
        return refused[reason]
    if isinstance(error, TimeoutError):
        return "no TLS handshake within 2 s: it does not speak TLS (a tcp/ listener?)"
    return f"the TLS handshake failed: {text}"


def probe_endpoint(endpoint: str, files: TlsFiles, deadline: float) -> None:
    """One mutual-TLS handshake with the listener at ``endpoint`` (``tls/HOST:PORT``), as Zenoh
    will make it. Waits while nothing listens there (until ``deadline``, time.monotonic(): the
    other side may start later); raises :class:`TlsSetupError` when the peer refuses us or we it."""
    host, port = _host_port(endpoint)
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    try:
        context.load_verify_locations(cafile=str(files.ca))
        context.load_cert_chain(str(files.cert), str(files.key))
    except (ssl.SSLError, OSError) as error:
        raise TlsSetupError(f"{files.cert}: cannot be used for TLS: {error}") from None
    while True:
        try:
            raw = socket.create_connection((host, port), timeout=2.0)
            break
        except OSError as error:
            if time.monotonic() >= deadline:
                raise TlsSetupError(
                    f"zenoh endpoint {endpoint}: nothing accepts connections there "
                    f"({error.strerror or error}) until the start-up timeout"
                ) from None
            time.sleep(RETRY_S)
    with raw:
        try:
            with context.wrap_socket(raw, server_hostname=host) as tls:
                tls.settimeout(REFUSAL_WAIT_S)
                try:
                    tls.recv(1)  # Zenoh says nothing first: only a refusal comes back
                except TimeoutError:
                    return
        except (ssl.SSLError, OSError) as error:
            if isinstance(error, ConnectionResetError | BrokenPipeError):
                raise TlsSetupError(
                    f"zenoh endpoint {endpoint}: it closed the connection during the TLS handshake "
                    "(not a TLS listener, or it refused this host's certificate)"
                ) from None
            raise TlsSetupError(f"zenoh endpoint {endpoint}: {_cause(error, files)}") from None


def speaks_tls(endpoint: str, timeout_s: float = 1.0) -> bool:
    """Whether a listener already at ``endpoint`` (``tcp/HOST:PORT``) answers a TLS ClientHello:
    then a plain-TCP host will never get a session there, and should say so rather than wait.

    The hello goes out raw, then our side of the stream is closed: a TLS listener answers with a
    handshake or alert record at once, a Zenoh TCP listener reads our end of stream and closes (no
    wait for the timeout). False when nothing listens there (yet)."""
    host, port = _host_port(endpoint)
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    context.check_hostname = False
    context.verify_mode = ssl.CERT_NONE
    incoming, outgoing = ssl.MemoryBIO(), ssl.MemoryBIO()
    client = context.wrap_bio(incoming, outgoing, server_hostname=host)
    with contextlib.suppress(ssl.SSLWantReadError):  # the ClientHello is then in ``outgoing``
        client.do_handshake()
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as raw:
            raw.sendall(outgoing.read())
            raw.shutdown(socket.SHUT_WR)
            answer = raw.recv(5)
    except OSError:
        return False
    # A TLS record: content type 22 (handshake) or 21 (alert), version 3.x.
    return len(answer) >= 2 and answer[0] in (21, 22) and answer[1] == 3
