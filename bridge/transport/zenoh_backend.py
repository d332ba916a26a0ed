"""Zenoh backend: frames as Zenoh samples, one key per arbitration id.

* Key layout ``fjr/<robot>/<node_or_joint>/<message>`` from a :class:`~bridge.transport.KeyMap`
  (default :class:`~bridge.transport.HexKeyMap`: ``fjr/<robot>/id/<hex id>``).
* Payload = the frame's data bytes unchanged, so a Zenoh↔CAN gateway forwards 1:1.
  Flags travel in a one-byte attachment, present only when non-zero
  (bit 0 = CAN FD, bit 1 = 29-bit id, bit 2 = remote (RTR) frame, whose payload is empty).
* QoS: ``CongestionControl.BLOCK`` (a full queue makes ``send`` wait instead of silently
  losing a lockstep command), ``express=True`` (no batching delay), priority
  ``REAL_TIME``, reliable. Publications go to remote sessions only and subscriptions take
  remote samples only, so, as on CAN, a transport never receives what it sent.
* Bundles: :meth:`ZenohTransport.send_many` (one cycle's frames) puts them as one sample on
  ``fjr/<robot>/bundle/<role>`` (bridge.transport.bundle), so a cycle costs one put and one wake-up
  per direction; ``bundle=False`` sends one sample per frame. Both are always received.
* Receive: zenoh calls our callback on its own thread; it appends the sample to a deque and,
  when ``recv`` is waiting, writes one byte to a pipe; ``recv(timeout)`` takes the samples apart
  into frames in its own thread and, when none is there, waits in ``select`` on the pipe
  (interruptible, bounded). The callback parses nothing: zenoh's thread holds the GIL ~1 µs, not
  the ~30 µs that parsing there took. Measured here (bench/bench_zenoh.py floors): a callback +
  pipe costs ~130 µs a round trip, a pump thread + queue ~150 µs, zenoh's FIFO read in the main
  thread ~105 µs but it cannot time out. On overflow (``queue_capacity`` samples) the oldest sample
  is discarded and its frames counted in ``counters.dropped`` (zenoh's FifoChannel would block
  the network thread instead, RingChannel would drop without telling).
* Liveliness: each transport declares ``fjr/<robot>/alive/<role>`` and watches
  ``fjr/<robot>/alive/*``; :meth:`ZenohTransport.peer_alive` and
  :meth:`ZenohTransport.wait_for_peer` answer from that.
"""

from __future__ import annotations

import collections
import logging
import os
import select
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import zenoh

from bridge.transport.base import FrameHandler, Transport
from bridge.transport.bundle import pack_bundle, unpack_bundle
from bridge.transport.errors import FrameError, TransportError
from bridge.transport.frame import Frame, checked_frame
from bridge.transport.keymap import (
    HexKeyMap,
    KeyMap,
    alive_key,
    bundle_key,
    bundle_prefix,
    check_segment,
    frames_key_expr,
)
from bridge.transport.zenoh_config import open_session, zenoh_config_inserts

FLAG_FD = 0x01
FLAG_EXTENDED = 0x02
FLAG_REMOTE = 0x04
_ATTACHMENTS = {flags: bytes([flags]) for flags in range(8)}

_PUT = zenoh.SampleKind.PUT
CONGESTION_CONTROLS = {"block": zenoh.CongestionControl.BLOCK, "drop": zenoh.CongestionControl.DROP}
PRIORITIES = {
    "real_time": zenoh.Priority.REAL_TIME,
    "interactive_high": zenoh.Priority.INTERACTIVE_HIGH,
    "interactive_low": zenoh.Priority.INTERACTIVE_LOW,
    "data_high": zenoh.Priority.DATA_HIGH,
    "data": zenoh.Priority.DATA,
    "data_low": zenoh.Priority.DATA_LOW,
    "background": zenoh.Priority.BACKGROUND,
}

#: Called with (role, alive) whenever a liveliness token appears or disappears.
PeerCallback = Callable[[str, bool], None]

log = logging.getLogger(__name__)


class ZenohTransport(Transport):
    """A Zenoh session as a :class:`Transport`.

    :param robot: robot name (key segment); may be omitted when ``key_map`` is given.
    :param role: this side's role (``"drive"``, ``"controller"`` ...), announced as a liveliness token.
    :param key_map: id ↔ key mapping; default ``HexKeyMap(robot)``.
    :param mode: ``"peer"`` (default) or ``"client"`` (via a zenohd router).
    :param listen: endpoints to listen on (default ``tcp/127.0.0.1:0`` when nothing to connect to).
    :param connect: endpoints to connect to; a peer keeps retrying in the background
        (50 ms doubling to 500 ms), so it may start before its listener.
    :param receive_ids: subscribe only to these ids' keys (default: all of ``fjr/<robot>/**``).
    :param queue_capacity: receive queue bound in samples; overflow drops the oldest sample (its
        frames are counted as dropped).
    :param bundle: :meth:`send_many` puts one bundle sample (default True); False: one per frame.
    :param congestion_control: ``"block"`` (default) or ``"drop"``.
    :param express: send without batching (default True).
    :param priority: zenoh priority name (default ``"real_time"``).
    :param lease_ms: a silent (frozen, unplugged) peer is declared gone after this; default zenoh's 10 s.
        A peer whose process dies closes its TCP link and is noticed at once.
    :param connect_timeout: seconds ``zenoh.open`` waits for ``connect`` endpoints (client mode
        fails after it).
    :param config_file: a zenoh json5 config file loaded first; our keys are applied on top.
    :param zenoh_options: extra raw ``{json5 path: value}`` inserts.
    :raises TransportError: bad options or the session cannot be opened.
    """

    has_receive_thread = True

    def __init__(
        self,
        robot: str | None = None,
        *,
        role: str | None = None,
        key_map: KeyMap | None = None,
        mode: str = "peer",
        listen: Sequence[str] | str | None = None,
        connect: Sequence[str] | str | None = None,
        receive_ids: Iterable[int] | None = None,
        queue_capacity: int = 4096,
        bundle: bool = True,
        congestion_control: str = "block",
        express: bool = True,
        priority: str = "real_time",
        lease_ms: int | None = None,
        connect_timeout: float | None = None,
        connect_retry: dict[str, Any] | None = None,
        config_file: str | None = None,
        zenoh_options: dict[str, Any] | None = None,
        bundle_from: Iterable[str] | None = None,
    ) -> None:
        if role is None:
            raise TransportError("zenoh transport needs role='drive'|'controller'|... (used for liveliness)")
        self.role = check_segment(role, "role")
        if key_map is None:
            if robot is None:
                raise TransportError("zenoh transport needs a robot name (channel) or a key_map")
            key_map = HexKeyMap(robot)
        elif not isinstance(key_map, KeyMap):
            raise TransportError(f"key_map must provide robot, key_for, arbitration_id_for; got {key_map!r}")
        elif robot is not None and robot != key_map.robot:
            raise TransportError(f"robot {robot!r} differs from key_map.robot {key_map.robot!r}")
        self.key_map = key_map
        self.robot = check_segment(key_map.robot, "robot name")
        if congestion_control not in CONGESTION_CONTROLS:
            raise TransportError(
                f"congestion_control must be one of {sorted(CONGESTION_CONTROLS)}, got {congestion_control!r}"
            )
        if priority not in PRIORITIES:
            raise TransportError(f"priority must be one of {sorted(PRIORITIES)}, got {priority!r}")
        if not isinstance(queue_capacity, int) or queue_capacity < 1:
            raise TransportError(f"queue_capacity must be an int >= 1, got {queue_capacity!r}")
        inserts = zenoh_config_inserts(
            mode=mode,
            listen=listen,
            connect=connect,
            lease_ms=lease_ms,
            connect_timeout_ms=None if connect_timeout is None else round(connect_timeout * 1000),
            connect_retry=connect_retry,
            extra=zenoh_options,
        )
        super().__init__("zenoh", f"{mode} {self.robot}/{self.role}")
        self.mode = mode
        self.config_inserts = inserts
        self.listen_endpoints = list(inserts["listen/endpoints"])
        self.connect_endpoints = list(inserts["connect/endpoints"])
        self._congestion_control = CONGESTION_CONTROLS[congestion_control]
        self._priority = PRIORITIES[priority]
        self._express = express
        self._capacity = queue_capacity
        # Samples received, oldest first: appended by zenoh's callback thread, taken apart into
        # frames by the thread in recv(). deque append/popleft are atomic; the pipe wakes a recv()
        # waiting in select (no timed wait on a queue: SimpleQueue.get(timeout) on CPython 3.11/3.12
        # could block for ever), and is written only while one waits.
        self._samples: collections.deque[tuple[zenoh.Sample, float]] = collections.deque()
        self._ready: collections.deque[Frame] = collections.deque()  # parsed, not yet returned
        self._waiting = False
        # deliver_in_receive_thread: frames go to this handler in zenoh's thread instead of the
        # queue; the lock orders a switch against a sample arriving meanwhile (uncontended: ~0.1 µs).
        self._handler: FrameHandler | None = None
        self._handler_lock = threading.Lock()
        self._key_ids: dict[str, int] = {}  # frame key -> arbitration id, as the key map said
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)  # a full pipe already holds a wake-up: never block zenoh
        self._bundle = bool(bundle)
        self._bundle_publisher: zenoh.Publisher | None = None
        self._bundle_prefix = bundle_prefix(self.robot)
        self._publishers: dict[int, zenoh.Publisher] = {}
        self._peers: dict[str, int] = {}
        self._peers_changed = threading.Condition()
        self._peer_callbacks: tuple[PeerCallback, ...] = ()
        self.unmapped = 0  # samples on our key space the key map did not know (ignored)
        # Bundles are opaque to Zenoh's access control (any frame may ride in one): with a policy,
        # a side takes them only from the roles allowed to send what it receives (docs/security.md).
        self._bundle_from = None if bundle_from is None else frozenset(bundle_from)
        self.untrusted_bundles = 0  # bundles from a role not in bundle_from (ignored)

        endpoints = f"listen={inserts['listen/endpoints']}, connect={inserts['connect/endpoints']}"
        self.session = open_session(inserts, f"zenoh {mode} session ({endpoints})", config_file)
        try:
            # One wildcard subscription with a callback (no pump thread): a frame's only thread
            # hand-off is zenoh's thread → the thread in recv(). The receive filter is applied here.
            self._accepted = None if receive_ids is None else frozenset(receive_ids)
            self._subscribers = [
                self.session.declare_subscriber(
                    frames_key_expr(self.robot), self._on_sample, allowed_origin=zenoh.Locality.REMOTE
                )
            ]
            liveliness = self.session.liveliness()
            self._liveliness_subscriber = liveliness.declare_subscriber(
                alive_key(self.robot, "*"), self._on_liveliness, history=True
            )
            self._token = liveliness.declare_token(alive_key(self.robot, self.role))
        except Exception as error:
            self.session.close()
            os.close(self._wake_r)
            os.close(self._wake_w)
            raise TransportError(
                f"zenoh declarations for {self.robot}/{self.role} failed: {error}"
            ) from error

    # ---- frames ------------------------------------------------------------------------
    def _publisher(self, arbitration_id: int) -> zenoh.Publisher:
        publisher = self._publishers.get(arbitration_id)
        if publisher is None:
            publisher = self.session.declare_publisher(
                self.key_map.key_for(arbitration_id),
                congestion_control=self._congestion_control,
                priority=self._priority,
                express=self._express,
                allowed_destination=zenoh.Locality.REMOTE,
            )
            self._publishers[arbitration_id] = publisher
        return publisher

    def _send(self, frame: Frame) -> None:
        flags = (
            (FLAG_FD if frame.is_fd else 0)
            | (FLAG_EXTENDED if frame.is_extended_id else 0)
            | (FLAG_REMOTE if frame.is_remote else 0)
        )
        try:
            publisher = self._publisher(frame.arbitration_id)
            if flags:
                publisher.put(frame.data, attachment=_ATTACHMENTS[flags])
            else:
                publisher.put(frame.data)
        except TransportError:
            raise
        except Exception as error:
            raise TransportError(f"zenoh put for id 0x{frame.arbitration_id:X} failed: {error}") from error

    def _send_many(self, frames: Sequence[Frame]) -> None:
        if not self._bundle or len(frames) == 1:
            for frame in frames:
                self._send(frame)
            return
        try:
            if self._bundle_publisher is None:
                self._bundle_publisher = self.session.declare_publisher(
                    bundle_key(self.robot, self.role),
                    congestion_control=self._congestion_control,
                    priority=self._priority,
                    express=self._express,
                    allowed_destination=zenoh.Locality.REMOTE,
                )
            self._bundle_publisher.put(pack_bundle(frames))
        except Exception as error:
            raise TransportError(f"zenoh put of a {len(frames)}-frame bundle failed: {error}") from error

    def _set_handler(self, handler: FrameHandler | None) -> bool:
        with self._handler_lock:
            if handler is not None:
                queued = list(self._ready)
                self._ready.clear()
                while self._samples:
                    queued += self._frames_of(*self._samples.popleft())
                if queued:
                    handler(queued)
            self._handler = handler
        return True

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """zenoh's callback (its thread, holding the GIL): keep the sample, wake recv() if it waits;
        or, with a handler (deliver_in_receive_thread), hand its frames over here and now.

        Queued, nothing is parsed here: a sample's frames are taken apart in the thread that receives
        them (:meth:`_frames_of`), so zenoh's thread holds the GIL for ~1 µs instead of ~30 µs of
        Python that the waiting loop would otherwise wait for (measured: bench/bench_zenoh.py).
        """
        arrival = time.monotonic()
        with self._handler_lock:  # a switch of handler happens before or after this sample, whole
            handler = self._handler
            if handler is not None:
                frames = self._frames_of(sample, arrival)
                if frames:
                    handler(frames)
                return
            samples = self._samples
            if len(samples) >= self._capacity:
                self._drop_oldest()
            samples.append((sample, arrival))
        if self._waiting:  # set by recv() before it looks at the samples for the last time
            try:  # noqa: SIM105 (hot path: try costs nothing, contextlib.suppress ~1 µs)
                os.write(self._wake_w, b"\0")
            except (BlockingIOError, OSError):  # full: a wake-up is pending; closed: nobody waits
                pass

    def _drop_oldest(self) -> None:
        """The receive queue is full: the oldest sample goes; its frames are counted as dropped."""
        try:
            sample, arrival = self._samples.popleft()
        except IndexError:
            return
        self._dropped += len(self._frames_of(sample, arrival))

    def _frames_of(self, sample: zenoh.Sample, arrival: float) -> list[Frame]:
        """The frames of one sample that this side accepts (none for a sample that is not ours)."""
        if sample.kind != _PUT:
            return []
        key = str(sample.key_expr)
        try:
            if key.startswith(self._bundle_prefix):
                trusted = self._bundle_from
                if trusted is not None and key[len(self._bundle_prefix) :] not in trusted:
                    self.untrusted_bundles += 1
                    return []
                frames = unpack_bundle(sample.payload.to_bytes(), arrival)
            else:
                arbitration_id = self._key_ids.get(key)
                if arbitration_id is None:
                    arbitration_id = self._key_ids[key] = self.key_map.arbitration_id_for(key)
                attachment = sample.attachment
                flags = attachment.to_bytes()[0] if attachment is not None else 0
                frames = [
                    checked_frame(
                        arbitration_id,
                        sample.payload.to_bytes(),
                        bool(flags & FLAG_FD),
                        bool(flags & FLAG_EXTENDED),
                        arrival,
                        bool(flags & FLAG_REMOTE),
                    )
                ]
        except (KeyError, ValueError, IndexError, FrameError):
            self.unmapped += 1
            return []
        accepted = self._accepted
        if accepted is None:
            return frames
        return [frame for frame in frames if frame.arbitration_id in accepted]

    def _next_frame(self) -> Frame | None:
        """The oldest frame received and not yet returned, parsing samples as needed."""
        ready, samples = self._ready, self._samples
        while not ready:
            if not samples:
                return None
            ready.extend(self._frames_of(*samples.popleft()))
        return ready.popleft()

    def _recv(self, timeout: float | None) -> Frame | None:
        frame = self._next_frame()
        if frame is not None or timeout == 0:
            return frame
        deadline = None if timeout is None else time.monotonic() + timeout
        samples = self._samples
        while True:
            wait = None if deadline is None else deadline - time.monotonic()
            if wait is not None and wait <= 0:
                return self._next_frame()
            # Say we wait, then look once more: a sample appended before the flag was seen is
            # found here, one appended after it writes to the pipe (both under the GIL).
            self._waiting = True
            if samples:
                self._waiting = False
            else:
                # select: bounded, and a signal interrupts it (its handler runs, then we come back).
                try:
                    ready, _, _ = select.select([self._wake_r], [], [], wait)
                except (OSError, ValueError):  # closed by another thread meanwhile
                    self._waiting = False
                    return None
                self._waiting = False
                if ready:
                    try:  # noqa: SIM105 (hot path)
                        os.read(self._wake_r, 4096)
                    except (BlockingIOError, OSError):
                        pass
            frame = self._next_frame()
            if frame is not None:
                return frame
            if self._closed:
                return None

    @property
    def route(self) -> str:
        parts = []
        if self.listen_endpoints:
            parts.append(f"listening on {', '.join(self.listen_endpoints)}")
        if self.connect_endpoints:
            parts.append(f"connecting to {', '.join(self.connect_endpoints)}")
        return f"Zenoh {self.mode} session {self.robot}/{self.role} " + " and ".join(parts)

    # ---- liveliness --------------------------------------------------------------------
    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        role = str(sample.key_expr).rsplit("/", 1)[-1]
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._peers_changed:
            count = self._peers.get(role, 0) + (1 if alive else -1)
            if count > 0:
                self._peers[role] = count
            else:
                self._peers.pop(role, None)
            self._peers_changed.notify_all()
        for callback in self._peer_callbacks:
            try:
                callback(role, alive)
            except Exception:  # a user callback must not kill zenoh's thread
                log.exception("peer-change callback %r failed", callback)

    def on_peer_change(self, callback: PeerCallback) -> None:
        """Call ``callback(role, alive)`` on every liveliness change (runs on a zenoh thread)."""
        self._peer_callbacks = (*self._peer_callbacks, callback)

    def peer_alive(self, role: str) -> bool:
        """True while a session on this robot holds the liveliness token of ``role``."""
        # No lock: one set lookup is atomic under the GIL, and a value one callback old is as good
        # as a locked one (the drive asks every lockstep cycle; the Condition cost ~1 µs of it).
        return role in self._peers

    def alive_roles(self) -> frozenset[str]:
        """Roles currently alive on this robot (this side's own role included)."""
        with self._peers_changed:
            return frozenset(self._peers)

    def wait_for_peer(self, role: str, timeout: float) -> bool:
        """Wait up to ``timeout`` s for ``role`` to be alive; also covers connection set-up."""
        with self._peers_changed:
            return self._peers_changed.wait_for(lambda: role in self._peers, timeout)

    def wait_for_peer_gone(self, role: str, timeout: float) -> bool:
        """Wait up to ``timeout`` s until ``role`` is no longer alive."""
        with self._peers_changed:
            return self._peers_changed.wait_for(lambda: role not in self._peers, timeout)

    # ---- teardown ----------------------------------------------------------------------
    def _close(self) -> None:
        try:
            self._token.undeclare()
            for publisher in self._publishers.values():
                publisher.undeclare()
            if self._bundle_publisher is not None:
                self._bundle_publisher.undeclare()
            for subscriber in self._subscribers:
                subscriber.undeclare()
            self._liveliness_subscriber.undeclare()
        finally:
            self.session.close()
            os.close(self._wake_w)
            os.close(self._wake_r)
