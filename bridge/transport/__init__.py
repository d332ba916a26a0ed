"""Frame transports for the bridge: python-can interfaces and Zenoh behind one interface.

>>> from bridge.transport import Frame, open_transport
>>> with open_transport("virtual", "doc-bus") as a, open_transport("virtual", "doc-bus") as b:
...     a.send(Frame(0x2C, b"\\x01\\x02"))
...     b.recv(timeout=1.0) == Frame(0x2C, b"\\x01\\x02")
True

``open_transport("zenoh", robot, role=..., listen=[...] | connect=[...])`` opens the Zenoh
backend; any other ``kind`` is a python-can interface name. Backends are imported only
when asked for, so a Zenoh-only process never imports python-can's drivers and vice versa.
See docs/transport.md.
"""

from __future__ import annotations

from typing import Any

from bridge.transport.base import FrameHandler, FrameObserver, Transport, TransportCounters
from bridge.transport.errors import FrameError, TransportError
from bridge.transport.frame import Frame
from bridge.transport.keymap import HexKeyMap, KeyMap
from bridge.transport.zenoh_config import free_tcp_port

__all__ = [
    "BusRecorder",
    "Frame",
    "FrameError",
    "FrameHandler",
    "FrameObserver",
    "HexKeyMap",
    "KeyMap",
    "Transport",
    "TransportCounters",
    "TransportError",
    "free_tcp_port",
    "open_transport",
]


def open_transport(kind: str, channel: str | None = None, **options: Any) -> Transport:
    """Open a transport by name.

    :param kind: ``"zenoh"``, or a python-can interface name (``virtual``, ``socketcan``,
        ``udp_multicast``, ``pcan`` ...).
    :param channel: python-can channel (``vcan0``, a virtual bus name, a multicast group);
        for Zenoh the robot name (key segment).
    :param options: backend options, see :class:`bridge.transport.pycan.PythonCanTransport`
        and :class:`bridge.transport.zenoh_backend.ZenohTransport`.
    :raises TransportError: unknown kind, unsupported option, or the backend cannot be opened;
        the message names the interface and the cause.
    """
    if not isinstance(kind, str) or not kind:
        raise TransportError(f"transport kind must be a non-empty string, got {kind!r}")
    if kind == "zenoh":
        from bridge.transport.zenoh_backend import ZenohTransport  # lazy backend import

        try:
            return ZenohTransport(channel, **options)
        except TypeError as error:  # unexpected keyword argument
            raise TransportError(f"zenoh transport: {error}") from None
    from bridge.transport.pycan import PythonCanTransport  # lazy backend import

    return PythonCanTransport(kind, channel, **options)


def __getattr__(name: str) -> Any:
    # BusRecorder needs python-can; import it only when used.
    if name == "BusRecorder":
        from bridge.transport.recorder import BusRecorder

        return BusRecorder
    raise AttributeError(f"module 'bridge.transport' has no attribute {name!r}")
