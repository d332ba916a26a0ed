"""Zenoh session configuration as plain data (no zenoh import), plus a free-port helper.

Every session the bridge opens has multicast scouting disabled and uses explicit
endpoints; by default it listens on loopback only (zenoh's own peer default would be
``tcp/[::]:0``, i.e. every interface).
"""

from __future__ import annotations

import socket
from collections.abc import MutableMapping, Sequence
from typing import Any

from bridge.transport.errors import TransportError

MODES = ("peer", "client", "router")
DEFAULT_LISTEN = ("tcp/127.0.0.1:0",)
#: Background reconnect schedule: first retry after 50 ms, doubling up to 500 ms. Zenoh's
#: default (1 s .. 4 s) makes a connecting side that started before its listener wait seconds.
DEFAULT_CONNECT_RETRY = {"period_init_ms": 50, "period_max_ms": 500, "period_increase_factor": 2}


#: zenoh's own variable for its runtimes (tokio, RON syntax), read once per process when the first
#: session opens.
RUNTIME_ENV = "ZENOH_RUNTIME"
#: The bridge's default: every zenoh runtime of a process handed over to one, with one worker
#: thread. Why: by default a sample arrives on one of zenoh's rx threads and a put made there
#: wakes its tx thread, and a thread wake-up costs tens of µs on these machines; with one thread
#: the put of a receive callback is written by the same thread when the callback returns. Measured
#: here (docs/performance.md): bare round trip answered in zenoh's thread 137-160 → 106-109 µs,
#: lockstep RTF of the paper scenario 3.22 → 3.62 (medians of 6 alternated runs).
ONE_THREAD_RUNTIME = (
    "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app),"
    " acc: (handover: app), net: (handover: app))"
)


def apply_runtime_default(environ: MutableMapping[str, str] | None = None) -> str:
    """Set :data:`RUNTIME_ENV` to :data:`ONE_THREAD_RUNTIME` unless the user set it (then theirs
    is kept; ``ZENOH_RUNTIME='()'`` is zenoh's own defaults). Returns the value in force. Must run
    before the process opens its first zenoh session (bridge.transport.zenoh_backend does, on import).
    """
    import os

    target = os.environ if environ is None else environ
    return target.setdefault(RUNTIME_ENV, ONE_THREAD_RUNTIME)


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that was free a moment ago (bind to port 0 and release it).

    Racy by nature (another process may take it before use); good enough for tests.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((host, 0))
        return int(probe.getsockname()[1])


def _endpoint_list(value: Sequence[str] | str | None, what: str) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        value = [value]
    endpoints = list(value)
    for endpoint in endpoints:
        if not isinstance(endpoint, str) or "/" not in endpoint:
            raise TransportError(
                f"zenoh {what} endpoint must look like 'tcp/127.0.0.1:7447', got {endpoint!r}"
            )
    return endpoints


def zenoh_config_inserts(
    *,
    mode: str = "peer",
    listen: Sequence[str] | str | None = None,
    connect: Sequence[str] | str | None = None,
    lease_ms: int | None = None,
    connect_timeout_ms: int | None = None,
    connect_retry: dict[str, Any] | None = None,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """JSON5 path → value pairs to apply with ``zenoh.Config.insert_json5``.

    :param mode: ``"peer"`` (default), ``"client"`` (against a router; then ``connect`` must
        name the router and ``listen`` stays empty) or ``"router"`` (``fjr router``; it listens).
    :param listen: endpoints to listen on; default ``tcp/127.0.0.1:0`` when ``connect`` is
        empty too, else none.
    :param connect: endpoints to connect to.
    :param lease_ms: transport lease; a silent peer is declared gone after it (zenoh default 10000).
    :param connect_timeout_ms: how long ``zenoh.open`` may wait for the connect endpoints
        (client mode: it fails after this).
    :param connect_retry: overrides of ``connect/retry``.
    :param extra: further raw inserts (``{"transport/link/tx/queue/...": ...}``); cannot
        re-enable multicast scouting.
    :raises TransportError: bad mode or endpoints.
    """
    if mode not in MODES:
        raise TransportError(f"zenoh mode must be one of {MODES}, got {mode!r}")
    listen_endpoints = _endpoint_list(listen, "listen")
    connect_endpoints = _endpoint_list(connect, "connect")
    if mode == "client":
        if not connect_endpoints:
            raise TransportError("zenoh client mode needs connect=[router endpoint], got none")
        if listen_endpoints:
            raise TransportError(f"zenoh client mode cannot listen, got listen={listen_endpoints}")
    elif mode == "router" and not listen_endpoints:
        raise TransportError("zenoh router mode needs listen=[endpoint], got none")
    elif listen is None and not connect_endpoints:
        listen_endpoints = list(DEFAULT_LISTEN)
    inserts: dict[str, Any] = {
        "mode": mode,
        "listen/endpoints": listen_endpoints,
        "connect/endpoints": connect_endpoints,
        "connect/retry": {**DEFAULT_CONNECT_RETRY, **(connect_retry or {})},
    }
    if lease_ms is not None:
        if lease_ms <= 0:
            raise TransportError(f"zenoh lease_ms must be > 0, got {lease_ms}")
        inserts["transport/link/tx/lease"] = int(lease_ms)
    if connect_timeout_ms is not None:
        inserts["connect/timeout_ms"] = int(connect_timeout_ms)
    for key, value in (extra or {}).items():
        if key.startswith("scouting/multicast"):
            raise TransportError(f"zenoh multicast scouting stays disabled in this project (got {key!r})")
        inserts[key] = value
    # Last, so nothing above can undo it.
    inserts["scouting/multicast/enabled"] = False
    return inserts


def open_session(inserts: dict[str, Any], what: str, config_file: str | None = None) -> Any:
    """A zenoh session from ``config_file`` (or zenoh's defaults) with ``inserts`` applied; every
    failure a TransportError naming ``what`` (the runtime zenoh cannot build too: pyo3's
    PanicException is a BaseException)."""
    import json
    import os

    import zenoh

    try:
        config = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
        for path, value in inserts.items():
            config.insert_json5(path, json.dumps(value))
    except Exception as error:
        raise TransportError(f"zenoh config rejected: {error}") from error
    # zenoh builds its runtimes when the process's first session opens: one thread unless the
    # user set ZENOH_RUNTIME (ONE_THREAD_RUNTIME says why).
    apply_runtime_default()
    try:
        return zenoh.open(config)
    except Exception as error:
        raise TransportError(f"{what} could not open: {error}") from error
    except BaseException as error:
        if type(error).__name__ != "PanicException":
            raise
        raise TransportError(
            f"zenoh could not start its runtime ({RUNTIME_ENV}={os.environ.get(RUNTIME_ENV)!r}): {error}"
        ) from None
