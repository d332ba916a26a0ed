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

Buffered (the hosts): the observing thread only appends to a deque; a writer thread takes the
frames off it about every :data:`WRITE_PERIOD_S`, puts them in time order (a received frame is
stamped when it arrived, which may be before a frame sent later was observed) and writes and
flushes them, so memory stays flat, ``canplayer`` replays the log as it happened, and a killed
process leaves readable files holding all but the last moments.
"""

from __future__ import annotations

import collections
import heapq
import itertools
import threading
import time
from collections.abc import Iterable
from types import TracebackType
from typing import Self

import can

from bridge.transport.base import Transport
from bridge.transport.errors import TransportError
from bridge.transport.frame import Frame

#: How often the buffered writer writes (and flushes) what it holds.
WRITE_PERIOD_S = 0.25
#: Frames younger than this stay in the writer's heap, so a frame observed late is still written
#: in time order; only frames observed more than this late can land out of order (counted).
REORDER_HORIZON_S = 0.25
#: Frames the writer writes before it lets the observed loop have the interpreter again.
_FRAMES_PER_SLICE = 64


def frame_to_message(frame: Frame, *, is_rx: bool, channel: str | None, timestamp: float) -> can.Message:
    """The :class:`can.Message` python-can's writers expect for ``frame``."""
    return can.Message(
        timestamp=timestamp,
        arbitration_id=frame.arbitration_id,
        is_extended_id=frame.is_extended_id,
        is_fd=frame.is_fd,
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
        buffered: bool = False,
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
        # Buffered: the 1 kHz loop pays a deque append instead of two log writers per frame; a
        # writer thread does the writing (module docstring).
        self.buffered = buffered
        self._pending: collections.deque[tuple[Frame, bool]] = collections.deque()
        self._heap: list[tuple[float, int, Frame, bool]] = []
        self._sequence = itertools.count()
        self._newest = -float("inf")
        self._last_written = -float("inf")
        self.out_of_order = 0
        self._wake = threading.Event()
        self._writer: threading.Thread | None = None
        if buffered:
            self._writer = threading.Thread(target=self._write_loop, name="bus-recorder", daemon=True)
            self._writer.start()

    def attach(self, transport: Transport) -> Self:
        """Start recording ``transport``'s traffic; returns self for chaining."""
        if self._stopped:
            raise TransportError("BusRecorder is stopped; create a new one")
        transport.add_observer(self._observe)
        self._transports.append(transport)
        return self

    def _observe(self, frame: Frame, is_rx: bool) -> None:
        if self.buffered:
            self._pending.append((frame, is_rx))
        else:
            self.record(frame, is_rx=is_rx)

    def _write_loop(self) -> None:
        while not self._wake.wait(WRITE_PERIOD_S):
            self._write_ordered(final=False)

    def _write_ordered(self, final: bool) -> None:
        """Move pending frames into the time-ordered heap; write those older than the horizon."""
        pending, heap = self._pending, self._heap
        while pending:
            frame, is_rx = pending.popleft()
            heapq.heappush(heap, (frame.timestamp, next(self._sequence), frame, is_rx))
            self._newest = max(self._newest, frame.timestamp)
        horizon = self._newest - REORDER_HORIZON_S
        while heap and (final or heap[0][0] <= horizon):
            with self._lock:
                for _ in range(_FRAMES_PER_SLICE):
                    if not heap or not (final or heap[0][0] <= horizon):
                        break
                    stamp, _seq, frame, is_rx = heapq.heappop(heap)
                    if stamp < self._last_written:
                        self.out_of_order += 1
                    self._last_written = max(self._last_written, stamp)
                    message = frame_to_message(
                        frame, is_rx=is_rx, channel=self.channel, timestamp=stamp + self.timestamp_offset
                    )
                    for writer in self.writers:
                        writer.on_message_received(message)
                    self.recorded += 1
            if not final:
                time.sleep(0)  # yield the GIL to the 1 kHz loop between slices
        for writer in self.writers:
            file = getattr(writer, "file", None)
            if file is not None and not file.closed:
                file.flush()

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
        if self._writer is not None:
            self._wake.set()
            self._writer.join()
        try:
            self._write_ordered(final=True)
        except Exception as error:  # still close every writer below
            first_error = error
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
