"""python-can ``virtual`` back-to-back (in process), error handling, and the socketcan gate."""

from __future__ import annotations

import itertools
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
from test_transport_peer import frame_sequence

from bridge.transport import Frame, FrameError, Transport, TransportCounters, TransportError, open_transport

_names = itertools.count()


def _channel() -> str:
    # A fresh virtual channel per test: python-can keeps virtual channels in a process-wide dict.
    return f"fjr-test-{uuid.uuid4().hex[:8]}-{next(_names)}"


@pytest.fixture
def pair() -> Iterator[tuple[Transport, Transport]]:
    channel = _channel()
    with open_transport("virtual", channel) as a, open_transport("virtual", channel) as b:
        yield a, b


# ---- Frame ---------------------------------------------------------------------------------
def test_frame_validates_ids_and_lengths() -> None:
    assert Frame(0x7FF, bytes(8)).data == bytes(8)
    assert Frame(0x1FFFFFFF, b"", is_extended_id=True).arbitration_id == 0x1FFFFFFF
    assert Frame(0x10, bytearray(b"\x01\x02")).data == b"\x01\x02"
    assert Frame(0x10, bytes(64), is_fd=True).is_fd
    with pytest.raises(FrameError, match="out of 11-bit range"):
        Frame(0x800, b"")
    with pytest.raises(FrameError, match="out of 29-bit range"):
        Frame(0x2000_0000, b"", is_extended_id=True)
    with pytest.raises(FrameError, match="classic CAN data length 9"):
        Frame(0x10, bytes(9))
    with pytest.raises(FrameError, match="CAN FD data length 9"):
        Frame(0x10, bytes(9), is_fd=True)
    with pytest.raises(FrameError, match="must be bytes"):
        Frame(0x10, [1, 2])  # type: ignore[arg-type]
    with pytest.raises(FrameError, match="must be int"):
        Frame(True, b"")  # type: ignore[arg-type]


def test_frame_equality_ignores_timestamp_and_is_hashable() -> None:
    assert Frame(1, b"\x01", timestamp=5.0) == Frame(1, b"\x01", timestamp=9.0)
    assert Frame(1, b"\x01") != Frame(1, b"\x01", is_extended_id=True)
    assert len({Frame(1, b"\x01", timestamp=1.0), Frame(1, b"\x01", timestamp=2.0)}) == 1


# ---- back to back --------------------------------------------------------------------------
def test_send_recv_exact_frames_in_order_with_counters(pair: tuple[Transport, Transport]) -> None:
    a, b = pair
    frames = frame_sequence(500)
    for frame in frames:
        a.send(frame)
    received = [b.recv(timeout=1.0) for _ in frames]
    assert received == frames
    assert b.recv(timeout=0) is None
    assert a.recv(timeout=0) is None  # virtual default receive_own_messages=False
    assert a.counters == TransportCounters(sent=500, received=0, dropped=0)
    assert b.counters == TransportCounters(sent=0, received=500, dropped=0)


def test_received_timestamp_is_monotonic_clock(pair: tuple[Transport, Transport]) -> None:
    a, b = pair
    before = time.monotonic()
    a.send(Frame(0x1, b"\x00"))
    frame = b.recv(timeout=1.0)
    after = time.monotonic()
    assert frame is not None and before <= frame.timestamp <= after


def test_fd_frames_need_fd_bus() -> None:
    channel = _channel()
    with open_transport("virtual", channel, fd=True) as a, open_transport("virtual", channel, fd=True) as b:
        frame = Frame(0x123, bytes(range(48)), is_fd=True)
        a.send(frame)
        assert b.recv(timeout=1.0) == frame


def test_receive_ids_filter(pair: tuple[Transport, Transport]) -> None:
    a, _ = pair
    channel = a.channel  # type: ignore[attr-defined]
    with open_transport("virtual", channel, receive_ids=[0x2C, 0x18FF0001]) as filtered:
        sent = [
            Frame(0x2D, b"\x01"),
            Frame(0x2C, b"\x02"),
            Frame(0x2C, b"\x03", is_extended_id=True),  # same number, 29-bit: not wanted
            Frame(0x18FF0001, b"\x04", is_extended_id=True),
            Frame(0x12C, b"\x05"),
        ]
        for frame in sent:
            a.send(frame)
        assert [filtered.recv(timeout=1.0) for _ in range(2)] == [sent[1], sent[3]]
        assert filtered.recv(timeout=0.05) is None


def test_recv_timeout_bounds(pair: tuple[Transport, Transport]) -> None:
    _, b = pair
    started = time.monotonic()
    assert b.recv(timeout=0.1) is None
    assert 0.09 <= time.monotonic() - started < 0.6
    started = time.monotonic()
    assert b.recv(timeout=0) is None
    assert time.monotonic() - started < 0.05
    with pytest.raises(TransportError, match="timeout must be >= 0"):
        b.recv(timeout=-1)


def test_closed_transport_raises_and_close_is_idempotent() -> None:
    transport = open_transport("virtual", _channel())
    transport.close()
    transport.close()
    assert transport.closed
    with pytest.raises(TransportError, match="closed"):
        transport.send(Frame(1, b""))
    with pytest.raises(TransportError, match="closed"):
        transport.recv(0)


def test_send_rejects_non_frames(pair: tuple[Transport, Transport]) -> None:
    a, _ = pair
    with pytest.raises(TransportError, match=r"expects a bridge\.transport\.Frame"):
        a.send(can.Message(arbitration_id=1))  # type: ignore[arg-type]


def test_no_liveliness_on_can(pair: tuple[Transport, Transport]) -> None:
    a, _ = pair
    assert a.peer_alive("drive") is None
    assert a.wait_for_peer("drive", 0.01) is None


# ---- errors --------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kind", "channel", "options", "match"),
    [
        ("nosuchbus", None, {}, r"unknown transport 'nosuchbus'"),
        ("virtual", "x", {"bitrate": 500_000}, r"virtual interface does not take option\(s\) bitrate"),
        ("virtual", "x", {"receive_ids": [0x1], "can_filters": []}, "receive_ids or can_filters"),
        ("virtual", "x", {"receive_ids": [-1]}, "receive_ids entries"),
        # raises before python-can creates any socket, so it is safe outside a namespace
        ("udp_multicast", None, {"receive_own_messages": True}, "udp_multicast interface .* not available"),
        ("", None, {}, "non-empty string"),
    ],
)
def test_bad_interface_or_options_raise_transport_error(
    kind: str, channel: str | None, options: dict, match: str
) -> None:
    with pytest.raises(TransportError, match=match):
        open_transport(kind, channel, **options)


def test_error_message_is_one_line_naming_interface() -> None:
    with pytest.raises(TransportError) as caught:
        open_transport("virtual", "x", bogus_option=1)
    message = str(caught.value)
    assert "\n" not in message and message.startswith("virtual interface")


# ---- socketcan (real kernel CAN only) --------------------------------------------------------
VCAN_PRESENT = Path("/sys/class/net/vcan0").exists()


def test_socketcan_missing_interface_raises_transport_error() -> None:
    with pytest.raises(TransportError, match="socketcan interface 'fjrnosuch0' not available"):
        open_transport("socketcan", "fjrnosuch0")


@pytest.mark.vcan
@pytest.mark.skipif(not VCAN_PRESENT, reason="vcan0 not present (this kernel has no CAN support)")
def test_socketcan_vcan0_back_to_back() -> None:
    with open_transport("socketcan", "vcan0") as a, open_transport("socketcan", "vcan0") as b:
        frames = frame_sequence(100)
        for frame in frames:
            a.send(frame)
        assert [b.recv(timeout=1.0) for _ in frames] == frames
        assert a.recv(timeout=0.05) is None
