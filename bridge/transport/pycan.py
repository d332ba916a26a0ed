"""python-can backend: any ``can.Bus`` interface behind :class:`~bridge.transport.Transport`.

Opened with ``can.Bus(interface=..., channel=..., fd=..., ignore_config=True, **options)``:
``ignore_config`` keeps ``~/.canrc`` and ``CAN_*`` environment variables from silently
changing a run. Options are checked against the backend class's constructor before
opening, because most python-can backends swallow unknown keyword arguments.

``udp_multicast`` note: python-can sends and receives on one socket with multicast
loopback on, so a bus receives its *own* frames even with ``receive_own_messages=False``
(checked in a network namespace, python-can 4.6.1). This backend tags every frame it
sends with a per-transport token in the ``channel`` field (which python-can's msgpack
wire format carries) and discards frames carrying its own token, so all interfaces
behave like socketcan: you never receive what you sent.

Receive fast paths (same frames, same wire; measured per received frame on the 2-core test machine):

* ``receive_ids`` on the ``virtual`` and ``udp_multicast`` interfaces, which filter in Python anyway,
  is checked here with one set lookup instead of python-can's loop over one filter dict per id.
* ``udp_multicast``: datagrams are read from the bus's own socket (a duplicate of ``bus.fileno()``)
  and decoded from python-can's msgpack wire format straight into a :class:`Frame`, skipping the
  ``can.Message`` python-can would build (and, for our own echoes, throw away). The frame is sent by
  python-can as before, so what goes on the wire is python-can's own encoding.
"""

from __future__ import annotations

import importlib
import inspect
import os
import select
import socket
import time
import uuid
from collections.abc import Iterable
from typing import Any

import can

from bridge.transport.base import Transport
from bridge.transport.errors import TransportError
from bridge.transport.frame import EXTENDED_ID_MAX, STANDARD_ID_MAX, Frame, checked_frame

#: Interfaces whose python-can backend applies ``can_filters`` in Python (no kernel/driver filter).
SOFTWARE_FILTERED = frozenset({"virtual", "udp_multicast"})
#: python-can's udp_multicast datagrams are < 200 bytes; this is its own receive buffer size.
_UDP_MAX_DATAGRAM = 4096

#: Options accepted for every interface (consumed by can.BusABC / our own code).
GENERIC_OPTIONS = frozenset({"can_filters"})
#: Default group of the udp_multicast interface used by this project (python-can's IPv4 default).
UDP_MULTICAST_DEFAULT_GROUP = "239.74.163.2"
UDP_MULTICAST_DEFAULT_PORT = 43113


def _backend_class(interface: str) -> type[can.BusABC]:
    """Import the python-can class for ``interface`` (lazily, like can.Bus does)."""
    from can.interfaces import BACKENDS  # registry incl. plugins

    if interface not in BACKENDS:
        known = ", ".join(sorted(BACKENDS))
        raise TransportError(
            f"unknown transport {interface!r}: not 'zenoh' nor a python-can interface ({known})"
        )
    module_name, class_name = BACKENDS[interface]
    try:
        module = importlib.import_module(module_name)
        return getattr(module, class_name)
    except Exception as error:  # an optional driver library is missing, etc.
        raise TransportError(f"{interface} interface cannot be loaded: {error}") from None


def accepted_options(bus_class: type[can.BusABC]) -> frozenset[str]:
    """Keyword names the backend's constructor declares (plus the generic ones)."""
    names = set(GENERIC_OPTIONS)
    for parameter in inspect.signature(bus_class.__init__).parameters.values():
        if parameter.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY):
            names.add(parameter.name)
    names.discard("self")
    names.discard("channel")
    return frozenset(names)


def filters_for_ids(receive_ids: Iterable[int]) -> list[dict[str, Any]]:
    """python-can ``can_filters`` matching exactly the given ids (ids > 0x7FF are 29-bit)."""
    filters: list[dict[str, Any]] = []
    for arbitration_id in receive_ids:
        if not isinstance(arbitration_id, int) or not 0 <= arbitration_id <= EXTENDED_ID_MAX:
            raise TransportError(f"receive_ids entries must be ints in 0..0x1FFFFFFF, got {arbitration_id!r}")
        extended = arbitration_id > STANDARD_ID_MAX
        filters.append(
            {
                "can_id": arbitration_id,
                "can_mask": EXTENDED_ID_MAX if extended else STANDARD_ID_MAX,
                "extended": extended,
            }
        )
    return filters


class PythonCanTransport(Transport):
    """A python-can bus as a :class:`Transport`.

    :param interface: python-can interface name (``virtual``, ``socketcan``, ``udp_multicast``, ``pcan`` ...).
    :param channel: interface channel (``vcan0``; a shared name for ``virtual``; the group
        address for ``udp_multicast``, default ``239.74.163.2``); None = the backend default.
    :param fd: open the bus for CAN FD.
    :param receive_ids: only these arbitration ids are received (translated to ``can_filters``).
    :param send_timeout: seconds ``bus.send`` may block (None = backend default).
    :param strict_options: reject options the backend's constructor does not name; set False
        for drivers that read extra ``**kwargs`` (e.g. pcan FD timing keys).
    :param options: passed to ``can.Bus`` (``receive_own_messages``, ``bitrate``, ``port`` ...).
    :raises TransportError: unknown interface, option not taken, or the bus cannot be opened.
    """

    def __init__(
        self,
        interface: str,
        channel: str | None = None,
        *,
        fd: bool = False,
        receive_ids: Iterable[int] | None = None,
        send_timeout: float | None = None,
        strict_options: bool = True,
        **options: Any,
    ) -> None:
        bus_class = _backend_class(interface)
        if strict_options:
            unknown = sorted(set(options) - accepted_options(bus_class))
            if unknown:
                raise TransportError(
                    f"{interface} interface does not take option(s) {', '.join(unknown)}"
                    f" (accepted: {', '.join(sorted(accepted_options(bus_class)))})"
                )
        # (id, is_extended) pairs accepted, when filtered here instead of by python-can.
        self._accepted: frozenset[tuple[int, bool]] | None = None
        if receive_ids is not None:
            if "can_filters" in options:
                raise TransportError(f"{interface}: give receive_ids or can_filters, not both")
            filters = filters_for_ids(receive_ids)
            if interface in SOFTWARE_FILTERED:
                self._accepted = frozenset((f["can_id"], f["extended"]) for f in filters)
            else:
                options["can_filters"] = filters
        if interface == "udp_multicast" and channel is None:
            channel = UDP_MULTICAST_DEFAULT_GROUP
        super().__init__(interface, repr(channel))
        self.interface = interface
        self.channel = channel
        self.fd = fd
        self._send_timeout = send_timeout
        # Own-echo suppression (see module docstring); only udp_multicast needs it.
        self._echo_token: str | None = (
            f"fjr-{os.getpid()}-{uuid.uuid4().hex[:12]}" if interface == "udp_multicast" else None
        )
        try:
            self.bus: can.BusABC = can.Bus(
                channel=channel, interface=interface, fd=fd, ignore_config=True, **options
            )
        except (can.CanError, OSError, ValueError, TypeError, NotImplementedError) as error:
            where = f"{interface} interface {channel!r}" if channel is not None else f"{interface} interface"
            raise TransportError(f"{where} not available: {error}") from error
        self._udp_socket: socket.socket | None = None
        if interface == "udp_multicast":
            try:
                self._udp_socket = socket.socket(fileno=os.dup(self.bus.fileno()))
            except (OSError, AttributeError, ValueError):
                self._udp_socket = None  # fall back to bus.recv
            try:
                import msgpack

                self._unpack = msgpack.unpackb
            except ImportError:  # python-can's udp_multicast cannot run without it anyway
                self._udp_socket = None

    def _send(self, frame: Frame) -> None:
        message = can.Message(
            arbitration_id=frame.arbitration_id,
            data=frame.data,
            is_fd=frame.is_fd,
            is_extended_id=frame.is_extended_id,
            is_remote_frame=frame.is_remote,
            channel=self._echo_token,
            check=False,  # Frame already validated id range and length
        )
        try:
            self.bus.send(message, timeout=self._send_timeout)
        except can.CanError as error:
            raise TransportError(f"{self.interface} {self.channel!r} send failed: {error}") from error

    def _recv(self, timeout: float | None) -> Frame | None:
        if self._udp_socket is not None:
            return self._recv_udp(timeout)
        accepted = self._accepted
        deadline = None if timeout is None else time.monotonic() + timeout
        remaining = timeout
        while True:
            try:
                message = self.bus.recv(remaining)
            except can.CanError as error:
                raise TransportError(f"{self.interface} {self.channel!r} receive failed: {error}") from error
            if message is None:
                return None
            arrival = time.monotonic()
            own_echo = self._echo_token is not None and message.channel == self._echo_token
            if (
                not own_echo
                and not message.is_error_frame
                and (accepted is None or (message.arbitration_id, message.is_extended_id) in accepted)
            ):
                remote = message.is_remote_frame
                return checked_frame(
                    message.arbitration_id,
                    b"" if remote else bytes(message.data),
                    message.is_fd,
                    message.is_extended_id,
                    arrival,
                    remote,
                )
            if deadline is not None:
                # keep polling (recv(0) returns None once the queue is empty)
                remaining = max(0.0, deadline - arrival)

    def _recv_udp(self, timeout: float | None) -> Frame | None:
        """udp_multicast receive straight from the socket (see the module docstring)."""
        sock = self._udp_socket
        monotonic = time.monotonic
        deadline = None if timeout is None else monotonic() + timeout
        token, accepted, fd_bus = self._echo_token, self._accepted, self.fd
        where = f"{self.interface} {self.channel!r} receive failed"
        while True:
            try:
                datagram = sock.recv(_UDP_MAX_DATAGRAM, socket.MSG_DONTWAIT)
            except BlockingIOError:
                remaining = None if deadline is None else deadline - monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                try:
                    select.select((sock,), (), (), remaining)
                except (OSError, ValueError) as error:
                    raise TransportError(f"{where}: {error}") from error
                continue
            except OSError as error:
                raise TransportError(f"{where}: {error}") from error
            arrival = monotonic()
            try:
                fields = self._unpack(datagram, raw=False)
                if fields.get("channel") == token:
                    continue  # our own frame, looped back by multicast
                if fields.get("is_error_frame"):
                    continue
                remote = bool(fields.get("is_remote_frame", False))
                is_fd = bool(fields.get("is_fd", False))
                if is_fd and not fd_bus:
                    continue  # python-can drops FD frames on a classic bus the same way
                arbitration_id = fields["arbitration_id"]
                extended = bool(fields.get("is_extended_id", True))  # can.Message's default
                if accepted is not None and (arbitration_id, extended) not in accepted:
                    continue
                data = b"" if remote else fields.get("data", b"")
                data = data if type(data) is bytes else bytes(data)
            except Exception as error:  # not python-can's wire format
                raise TransportError(f"{where}: could not unpack received message ({error})") from error
            return checked_frame(arbitration_id, data, is_fd, extended, arrival, remote)

    def _close(self) -> None:
        if self._udp_socket is not None:
            self._udp_socket.close()
        self.bus.shutdown()
