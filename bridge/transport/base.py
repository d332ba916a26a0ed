"""The transport interface shared by every backend.

The drive emulator and the controller host only ever see :class:`Transport`:
``send(frame)``, ``send_many(frames)``, ``recv(timeout)``, ``close()``, ``counters``, and the optional
liveliness queries. Backends implement the three private hooks ``_send``,
``_recv`` and ``_close`` (the template-method split python-can's ``BusABC`` uses),
so counting and recording happen in exactly one place.
"""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Self

from bridge.transport.errors import TransportError
from bridge.transport.frame import Frame, trusted_frame

#: Called with (frame, is_rx) for every frame sent (is_rx=False) or received (is_rx=True).
FrameObserver = Callable[[Frame, bool], None]
#: Called in the transport's receiving thread with the frames of one delivery, in arrival order.
FrameHandler = Callable[[list[Frame]], None]


@dataclass(frozen=True, slots=True)
class TransportCounters:
    """Snapshot of a transport's frame counters.

    :param sent: frames handed to the backend successfully.
    :param received: frames returned by :meth:`Transport.recv`.
    :param dropped: frames the transport itself discarded (receive-queue overflow);
        losses on the wire or in a kernel/UDP buffer are invisible here and need a
        sequence counter in the protocol.
    """

    sent: int = 0
    received: int = 0
    dropped: int = 0


class Transport(ABC):
    """A frame transport: python-can bus or Zenoh session behind one interface.

    Use as a context manager or call :meth:`close` (idempotent). ``send`` and ``recv``
    may be called from different threads; each of them from one thread at a time.
    """

    #: Backend name as given to :func:`~bridge.transport.open_transport`.
    kind: str
    #: Frames arrive on a thread of the backend's own (zenoh's), so
    #: :meth:`deliver_in_receive_thread` can save the hand-off to the thread that waits.
    has_receive_thread: bool = False

    def __init__(self, kind: str, description: str) -> None:
        self.kind = kind
        self.description = description
        self._sent = 0
        self._received = 0
        self._dropped = 0
        self._closed = False
        self._close_lock = threading.Lock()
        self._observers: tuple[FrameObserver, ...] = ()
        #: What a handler given to :meth:`deliver_in_receive_thread` raised (None: nothing).
        self.handler_error: BaseException | None = None

    # ---- public API -------------------------------------------------------------------
    def send(self, frame: Frame) -> None:
        """Send one frame.

        :raises TransportError: when the transport is closed or the backend fails.
        """
        if not isinstance(frame, Frame):
            raise TransportError(
                f"{self.kind} send expects a bridge.transport.Frame, got {type(frame).__name__}"
            )
        if self._closed:
            raise TransportError(f"{self.kind} transport {self.description} is closed")
        self._send(frame)
        self._sent += 1
        if self._observers:
            # A copy of a valid frame: no need for dataclasses.replace's re-validation.
            stamped = trusted_frame(
                frame.arbitration_id,
                frame.data,
                frame.is_fd,
                frame.is_extended_id,
                time.monotonic(),
                frame.is_remote,
            )
            for observer in self._observers:
                observer(stamped, False)

    def send_many(self, frames: Sequence[Frame]) -> None:
        """Send ``frames`` in order: one cycle's frames from one sender.

        Backends that can carry them in one message do (Zenoh: one bundle sample,
        bridge.transport.bundle); the others send them one by one. Counters and observers
        see every frame, as for :meth:`send`.

        :raises TransportError: when the transport is closed or the backend fails.
        """
        for frame in frames:
            if not isinstance(frame, Frame):
                raise TransportError(
                    f"{self.kind} send expects a bridge.transport.Frame, got {type(frame).__name__}"
                )
        if self._closed:
            raise TransportError(f"{self.kind} transport {self.description} is closed")
        if not frames:
            return
        self._send_many(frames)
        self._sent += len(frames)
        if self._observers:
            now = time.monotonic()
            for frame in frames:
                stamped = trusted_frame(
                    frame.arbitration_id, frame.data, frame.is_fd, frame.is_extended_id, now, frame.is_remote
                )
                for observer in self._observers:
                    observer(stamped, False)

    def recv(self, timeout: float | None = None) -> Frame | None:
        """Return the next received frame, or None when ``timeout`` seconds pass without one.

        ``timeout=None`` blocks until a frame arrives, ``0`` polls. The frame's
        ``timestamp`` is :func:`time.monotonic` at arrival in this process.

        :raises TransportError: when the transport is closed or the backend fails.
        """
        if timeout is not None and timeout < 0:
            raise TransportError(f"{self.kind} recv timeout must be >= 0 or None, got {timeout}")
        if self._closed:
            raise TransportError(f"{self.kind} transport {self.description} is closed")
        frame = self._recv(timeout)
        if frame is None:
            return None
        self._received += 1
        for observer in self._observers:
            observer(frame, True)
        return frame

    def deliver_in_receive_thread(self, handler: FrameHandler | None) -> bool:
        """Push instead of pull: hand every frame received from now on to ``handler`` in the thread
        that receives it (frames already queued first, in order), instead of returning it from
        :meth:`recv`; ``None`` goes back to :meth:`recv`. Counters and observers see every frame.

        Why: a frame that arrives on a thread of the transport's own (zenoh's) and is waited for in
        another pays a thread wake-up of tens of µs on these machines; handled where it arrives, it
        pays none (measured, bench/bench_zenoh.py). The handler runs under that thread's rules: keep
        it to the cycle's work, never block in it, and catch what it raises (what escapes is kept in
        :attr:`handler_error` and the handler is not called again).

        :returns: False when the backend has no receiving thread of its own (python-can: the frame
            is read by the thread that calls :meth:`recv`, so there is no hand-off to save).
        """
        if handler is None:
            return self._set_handler(None)

        def counted(frames: list[Frame]) -> None:
            if self.handler_error is not None:
                return
            self._received += len(frames)
            if self._observers:
                for frame in frames:
                    for observer in self._observers:
                        observer(frame, True)
            try:
                handler(frames)
            except BaseException as exc:  # (zenoh's thread would only print it)
                self.handler_error = exc

        return self._set_handler(counted)

    def close(self) -> None:
        """Release the backend; safe to call more than once."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        self._close()

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed

    @property
    def counters(self) -> TransportCounters:
        """Current frame counters (a snapshot)."""
        return TransportCounters(sent=self._sent, received=self._received, dropped=self._dropped)

    @property
    def route(self) -> str:
        """Where this transport reaches its peers, for messages (e.g. "socketcan 'can0'")."""
        return f"{self.kind} {self.description}"

    def add_observer(self, observer: FrameObserver) -> None:
        """Call ``observer(frame, is_rx)`` for every frame sent and received from now on.

        Observers run in the thread that calls ``send``/``recv``; keep them short.
        """
        self._observers = (*self._observers, observer)

    def remove_observer(self, observer: FrameObserver) -> None:
        """Stop calling ``observer``; unknown observers are ignored."""
        self._observers = tuple(o for o in self._observers if o is not observer)

    def peer_alive(self, role: str) -> bool | None:
        """Whether a peer announcing ``role`` is currently present.

        None means this transport cannot tell (plain CAN has no liveliness; use the
        protocol's feedback timeout instead).
        """
        del role
        return None

    def wait_for_peer(self, role: str, timeout: float) -> bool | None:
        """Block up to ``timeout`` s until :meth:`peer_alive` is True; None if unsupported."""
        del role, timeout
        return None

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"<{type(self).__name__} {self.kind} {self.description} {state}>"

    # ---- backend hooks ----------------------------------------------------------------
    @abstractmethod
    def _send(self, frame: Frame) -> None:
        """Hand one frame to the backend; raise TransportError on failure."""

    def _send_many(self, frames: Sequence[Frame]) -> None:
        """Hand several frames to the backend, in order (default: one by one)."""
        for frame in frames:
            self._send(frame)

    def _set_handler(self, handler: FrameHandler | None) -> bool:
        """Deliver received frames to ``handler`` in the receiving thread; False: not supported."""
        del handler
        return False

    @abstractmethod
    def _recv(self, timeout: float | None) -> Frame | None:
        """Return the next frame (timestamp stamped) or None after ``timeout``."""

    @abstractmethod
    def _close(self) -> None:
        """Release backend resources; called once."""
