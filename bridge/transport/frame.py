"""The one frame type that crosses every transport.

A project-owned frozen dataclass instead of :class:`can.Message`, because

* the Zenoh backend must not depend on python-can (a Zenoh-only controller host
  needs no CAN stack),
* it is immutable and hashable, and compares by content (``timestamp`` is left out
  of ``==``), so tests can compare sent and received frames directly,
* it validates once at construction (id range, data length) instead of at every
  backend.

Conversion to and from :class:`can.Message` lives in the python-can backend and the
recorder only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from bridge.transport.errors import FrameError

STANDARD_ID_MAX = 0x7FF
EXTENDED_ID_MAX = 0x1FFF_FFFF
CLASSIC_MAX_DATA = 8
#: Valid CAN FD payload lengths (DLC 0..15 mapped to bytes).
FD_DATA_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))


@dataclass(frozen=True, slots=True)
class Frame:
    """One CAN (FD) data frame.

    :param arbitration_id: 11-bit id (0..0x7FF), or 29-bit (0..0x1FFFFFFF) when ``is_extended_id``.
    :param data: payload; 0..8 bytes for classic CAN, one of the CAN FD lengths when ``is_fd``.
    :param is_fd: CAN FD frame.
    :param is_extended_id: 29-bit identifier.
    :param timestamp: receive time in seconds on :func:`time.monotonic` (this process's clock),
        stamped when the transport took the frame from its backend (python-can: in ``recv``;
        Zenoh: when the receive pump took it from zenoh, i.e. before queueing); 0.0 on frames
        built for sending. Not part of equality.
    :param is_remote: a remote (RTR) frame: a request for the frame of this id, no data (its DLC
        is not kept; it travels as 0, as odrive-can and candump send one). Classic CAN only.
    :raises FrameError: on an id out of range or a bad payload length/type.
    """

    arbitration_id: int
    data: bytes = b""
    is_fd: bool = False
    is_extended_id: bool = False
    timestamp: float = field(default=0.0, compare=False)
    is_remote: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.data, bytes):
            if isinstance(self.data, bytearray | memoryview):
                object.__setattr__(self, "data", bytes(self.data))
            else:
                raise FrameError(f"frame data must be bytes, got {type(self.data).__name__}")
        if not isinstance(self.arbitration_id, int) or isinstance(self.arbitration_id, bool):
            raise FrameError(f"arbitration_id must be int, got {type(self.arbitration_id).__name__}")
        id_max = EXTENDED_ID_MAX if self.is_extended_id else STANDARD_ID_MAX
        if not 0 <= self.arbitration_id <= id_max:
            kind = "29-bit" if self.is_extended_id else "11-bit"
            raise FrameError(f"arbitration_id 0x{self.arbitration_id:X} out of {kind} range 0..0x{id_max:X}")
        length = len(self.data)
        if self.is_remote and (length or self.is_fd):
            raise FrameError("a remote (RTR) frame is classic CAN and carries no data")
        if self.is_fd:
            if length not in FD_DATA_LENGTHS:
                raise FrameError(f"CAN FD data length {length} is not one of {sorted(FD_DATA_LENGTHS)}")
        elif length > CLASSIC_MAX_DATA:
            raise FrameError(f"classic CAN data length {length} > 8 (set is_fd=True for CAN FD)")


_new_frame = object.__new__
_set_id, _set_data, _set_fd, _set_extended, _set_timestamp, _set_remote = (
    getattr(Frame, name).__set__ for name in Frame.__dataclass_fields__
)


def trusted_frame(
    arbitration_id: int,
    data: bytes,
    is_fd: bool = False,
    is_extended_id: bool = False,
    timestamp: float = 0.0,
    is_remote: bool = False,
) -> Frame:
    """A :class:`Frame` WITHOUT the constructor's checks, for content already known to be valid.

    For the hot paths only: frames the protocol codec just encoded (ids from the layout, DLCs of
    the message table) and copies of existing frames. It sets the same slots the generated
    ``__init__`` sets (through the slots' descriptors), so the result equals ``Frame(...)`` of the same
    content; it just skips ~2 µs of validation and ``object.__setattr__`` per frame. Anything that came
    from outside the process (a bus, the network) must go through ``Frame(...)`` or :func:`checked_frame`.
    """
    frame = _new_frame(Frame)
    _set_id(frame, arbitration_id)
    _set_data(frame, data)
    _set_fd(frame, is_fd)
    _set_extended(frame, is_extended_id)
    _set_timestamp(frame, timestamp)
    _set_remote(frame, is_remote)
    return frame


def checked_frame(
    arbitration_id: int,
    data: bytes,
    is_fd: bool,
    is_extended_id: bool,
    timestamp: float,
    is_remote: bool = False,
) -> Frame:
    """``Frame(...)`` for received content: the common valid case checked inline, anything else
    (wrong types, out-of-range id, bad length) handed to the full constructor so it raises the same
    :class:`FrameError` with the same message."""
    if (
        type(data) is bytes
        and type(arbitration_id) is int
        and 0 <= arbitration_id <= (EXTENDED_ID_MAX if is_extended_id else STANDARD_ID_MAX)
        and (len(data) in FD_DATA_LENGTHS if is_fd else len(data) <= CLASSIC_MAX_DATA)
        and not is_remote
    ):
        return trusted_frame(arbitration_id, data, bool(is_fd), bool(is_extended_id), timestamp)
    return Frame(
        arbitration_id,
        data,
        is_fd=is_fd,
        is_extended_id=is_extended_id,
        timestamp=timestamp,
        is_remote=bool(is_remote),
    )
