"""Who may do what on a Zenoh link: mutual TLS (``tls``), the access policy compiled to Zenoh's
access control (``policy``), and the lab certificates of ``fjr certs`` (``certs``).
docs/security.md has the threat model."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

from bridge.security.policy import SENDS, access_control, bundle_senders
from bridge.security.tls import (
    TlsSetupError,
    check_files,
    probe_endpoint,
    speaks_tls,
    tls_files,
    zenoh_tls_inserts,
)

__all__ = ["TlsSetupError", "session_options"]


def session_options(
    scenario: Any,
    role: str,
    side: str | None,
    connect: Sequence[str],
    startup_timeout_s: float,
    listens: bool = True,
) -> dict[str, Any]:
    """What a host of ``role`` adds to its Zenoh transport's options (``zenoh_options`` inserts and
    ``bundle_from``), after checking that its set-up can work: its own TLS files, its certificate's
    name under the policy (``side``: the side of the link it sends, None for a router), and each
    endpoint it connects to (one TLS handshake there, waiting up to ``startup_timeout_s`` for a
    listener). Without TLS: no inserts, and a plain-TCP endpoint whose listener speaks TLS is
    refused rather than waited on. Raises :class:`TlsSetupError` (one line)."""
    zenoh = scenario.transport.zenoh
    options: dict[str, Any] = {}
    if side is not None:
        options["bundle_from"] = bundle_senders(scenario, side)
    if zenoh.tls is None:
        for endpoint in connect:
            if endpoint.startswith("tcp/") and speaks_tls(endpoint):
                raise TlsSetupError(
                    f"zenoh endpoint {endpoint}: its listener speaks TLS and this host's scenario has "
                    "no [transport.zenoh.tls] (plain TCP would never get a session there)"
                )
        return options
    files = tls_files(zenoh.tls, role)
    name = check_files(files)
    inserts = zenoh_tls_inserts(files)
    if zenoh.access_control:
        permission = zenoh.access.subjects.get(name, "none")
        if side is not None and SENDS.get(permission) != side:
            raise TlsSetupError(
                f"{files.cert}: names {name!r}, which [transport.zenoh.access] lets do "
                f"{permission!r}; a {role} sends the {side}'s frames (subjects.{name} = {side!r}, or "
                f"the {role}'s own certificate)"
            )
        # On every node that accepts connections (a listening peer, the router): a forwarding node
        # without it would let anyone through. Not on a node that only connects (a client; the
        # controller peer): nobody can reach it but through the listener it dialled, which applies
        # the policy; and a client's one link is to the router, whose name the policy does not list
        # (it would deny the router everything). Each check costs a few µs per sample (measured).
        if role == "router" or (zenoh.mode == "peer" and listens):
            inserts["access_control"] = access_control(scenario)
    deadline = time.monotonic() + startup_timeout_s
    for endpoint in connect:
        probe_endpoint(endpoint, files, deadline)
    options["zenoh_options"] = inserts
    return options
