"""Record every frame a transport sends and receives into python-can log writers.

>>> import can
>>> from bridge.transport import open_transport, BusRecorder
>>> with open_transport("virtual", "doc") as bus, BusRecorder(
...     [can.CanutilsLogWriter("/tmp/doc.log", channel="fjr0")]
... ).attach(bus) as recorder:
...     pass

Frames become :class:`can.Message` with ``is_rx`` set from the direction and
``channel`` set to the recorder's channel name. Timestamps: the frame's
:func:`time.monotonic` stamp shifted onto the wall clock (offset taken once at
construction), because candump/BLF viewers expect epoch seconds; pass
``timestamp_offset=0.0`` to keep monotonic seconds.

The writers run in the thread that sends or receives. The hosts of a run record through
:class:`bridge.results.spool.SpooledBusLog` instead, which keeps the writing out of their process.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterable
from types import TracebackType
from typing import Self

import can

from bridge.transport.base import Transport
from bridge.transport.errors import TransportError
from bridge.transport.frame import Frame


def frame_to_message(frame: Frame, *, is_rx: bool, channel: str | None, timestamp: float) -> can.Message:
    """The :class:`can.Message` python-can's writers expect for ``frame``."""
    return can.Message(
        timestamp=timestamp,
        arbitration_id=frame.arbitration_id,
        is_extended_id=frame.is_extended_id,
        is_fd=frame.is_fd,
        is_remote_frame=frame.is_remote,
        data=frame.data,
        is_rx=is_rx,
        channel=channel,
        check=False,
    )


class BusRecorder:
    """Feeds frames from one or more transports into python-can writers/listeners.

    :param writers: python-can listeners, typically ``can.CanutilsLogWriter(path)`` (``.log``)
        and ``can.BLFWriter(path)`` (``.blf``), or anything from ``can.Logger(path)``.
    :param channel: channel name written into each record (``can0`` style; candump needs one).
    :param timestamp_offset: seconds added to each frame's monotonic timestamp; default maps
        monotonic to :func:`time.time`.
    :raises TransportError: no writers given.

    :meth:`stop` flushes and closes every writer exactly once, even if some fail, and is
    idempotent; the context manager calls it on exit (also on exceptions).
    """

    def __init__(
        self,
        writers: Iterable[can.Listener],
        *,
        channel: str | None = "fjr0",
        timestamp_offset: float | None = None,
    ) -> None:
        self.writers = list(writers)
        if not self.writers:
            raise TransportError("BusRecorder needs at least one python-can writer")
        self.channel = channel
        self.timestamp_offset = (
            time.time() - time.monotonic() if timestamp_offset is None else timestamp_offset
        )
        self.recorded = 0
        self._lock = threading.Lock()
        self._stopped = False
        self._transports: list[Transport] = []

    def attach(self, transport: Transport) -> Self:
        """Start recording ``transport``'s traffic; returns self for chaining."""
        if self._stopped:
            raise TransportError("BusRecorder is stopped; create a new one")
        transport.add_observer(self._observe)
        self._transports.append(transport)
        return self

    def _observe(self, frame: Frame, is_rx: bool) -> None:
        self.record(frame, is_rx=is_rx)

    def record(self, frame: Frame, *, is_rx: bool, timestamp: float | None = None) -> None:
        """Write one frame; ``timestamp`` (seconds, written as given) overrides the frame's stamp."""
        stamp = frame.timestamp + self.timestamp_offset if timestamp is None else timestamp
        message = frame_to_message(frame, is_rx=is_rx, channel=self.channel, timestamp=stamp)
        with self._lock:
            if self._stopped:
                return
            for writer in self.writers:
                writer.on_message_received(message)
            self.recorded += 1

    def stop(self) -> None:
        """Detach from all transports, then stop (flush and close) every writer once.

        The first writer error is re-raised after all writers were given the chance to close.
        """
        with self._lock:
            if self._stopped:
                return
            self._stopped = True
        for transport in self._transports:
            transport.remove_observer(self._observe)
        self._transports.clear()
        first_error: BaseException | None = None
        for writer in self.writers:
            try:
                writer.stop()
            except Exception as error:
                first_error = first_error or error
        if first_error is not None:
            raise TransportError(f"BusRecorder could not close a writer: {first_error}") from first_error

    @property
    def stopped(self) -> bool:
        """True after :meth:`stop`."""
        return self._stopped

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()
