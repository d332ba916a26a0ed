"""The frame bundle: every frame of one cycle from one sender in one Zenoh sample.

Why: each Zenoh sample costs a ``put`` (~25 µs from Python here) on the sender and a wake-up of a
zenoh thread plus a GIL hand-off on the receiver; a cycle of the paper scenario is 3–5 frames one way
and 2 the other. One sample per cycle per direction keeps a cycle to one round trip (docs/zenoh.md).

Layout (all little-endian), pure and apart from any session::

    byte 0          format version, 1
    then per frame: u32 arbitration id · u8 flags (bit 0 CAN FD, bit 1 29-bit id, bit 2 remote
                    (RTR), no data) · u8 length · data

A bundle is published on ``fjr/<robot>/bundle/<role>``; a :class:`~bridge.transport.zenoh_backend.
ZenohTransport` receives bundles and single-frame keys alike, so a sender that does not bundle (a third
party, a gateway with ``bundle = false``) still works. Frames keep their order inside a bundle.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Callable, Iterable

from bridge.transport.errors import FrameError
from bridge.transport.frame import Frame, checked_frame

BUNDLE_VERSION = 1
FLAG_FD = 0x01
FLAG_EXTENDED = 0x02
FLAG_REMOTE = 0x04
_HEADER = struct.Struct("<IBB")
_VERSION_BYTE = bytes([BUNDLE_VERSION])


def pack_bundle(frames: Iterable[Frame]) -> bytes:
    """The bundle of ``frames`` (in order)."""
    parts = [_VERSION_BYTE]
    pack = _HEADER.pack
    for frame in frames:
        flags = (
            (FLAG_FD if frame.is_fd else 0)
            | (FLAG_EXTENDED if frame.is_extended_id else 0)
            | (FLAG_REMOTE if frame.is_remote else 0)
        )
        parts.append(pack(frame.arbitration_id, flags, len(frame.data)))
        parts.append(frame.data)
    return b"".join(parts)


def _compiled_unpacker() -> Callable[[bytes, float, type], list[Frame] | None] | None:
    """bridge/transport/_native.c's unpack_bundle, where built and not turned off by FJR_NATIVE=0."""
    if os.environ.get("FJR_NATIVE", "1").strip() == "0":
        return None
    try:
        from bridge.transport._native import unpack_bundle as compiled
    except ImportError:  # not built in this installation (no compiler or headers): Python's path
        return None
    return compiled


_COMPILED = _compiled_unpacker()
#: "native" when bundles are taken apart by the compiled path, else "python" (equal frames, tested).
IMPLEMENTATION = "python" if _COMPILED is None else "native"


def unpack_bundle(payload: bytes, timestamp: float = 0.0) -> list[Frame]:
    """The frames of a bundle, each stamped ``timestamp``.

    :raises FrameError: a version other than 1, a truncated record, or a frame that is not valid
        (id out of range, bad length); nothing of a bad bundle is returned.
    """
    if _COMPILED is not None and type(payload) is bytes:
        frames = _COMPILED(payload, float(timestamp), Frame)
        if frames is not None:
            return frames
    return unpack_bundle_python(payload, timestamp)


def unpack_bundle_python(payload: bytes, timestamp: float = 0.0) -> list[Frame]:
    """:func:`unpack_bundle` in Python: the reference, and what names a bad bundle's fault."""
    if not payload:
        raise FrameError("empty frame bundle")
    if payload[0] != BUNDLE_VERSION:
        raise FrameError(f"frame bundle version {payload[0]} (this side reads version {BUNDLE_VERSION})")
    frames = []
    offset, end = 1, len(payload)
    unpack_from, header_size = _HEADER.unpack_from, _HEADER.size
    while offset < end:
        if end - offset < header_size:
            raise FrameError(f"frame bundle truncated: {end - offset} bytes left of a 6-byte record header")
        arbitration_id, flags, length = unpack_from(payload, offset)
        offset += header_size
        if end - offset < length:
            raise FrameError(
                f"frame bundle truncated: frame 0x{arbitration_id:X} says {length} bytes, {end - offset} left"
            )
        if flags & ~(FLAG_FD | FLAG_EXTENDED | FLAG_REMOTE):
            raise FrameError(f"frame bundle: unknown flags 0x{flags:02X} on frame 0x{arbitration_id:X}")
        frames.append(
            checked_frame(
                arbitration_id,
                payload[offset : offset + length],
                bool(flags & FLAG_FD),
                bool(flags & FLAG_EXTENDED),
                timestamp,
                bool(flags & FLAG_REMOTE),
            )
        )
        offset += length
    return frames
