"""The Zenoh frame bundle: a table of (frames, exact bytes) written out by hand from the layout in
bridge/transport/bundle.py, malformed bundles refused whole, and real Zenoh sessions on
tcp/127.0.0.1 carrying one cycle as one sample (or one sample per frame with ``bundle=False``)."""

from __future__ import annotations

import json
import time

import pytest
import zenoh

from bridge.transport import Frame, FrameError, free_tcp_port, open_transport
from bridge.transport.bundle import pack_bundle, unpack_bundle

TABLE = [
    ([], b"\x01"),
    ([Frame(0x080, b"\x07")], b"\x01" + b"\x80\x00\x00\x00" + b"\x00\x01" + b"\x07"),
    (
        [Frame(0x501, bytes(range(8))), Frame(0x7FF, b"")],
        b"\x01"
        + b"\x01\x05\x00\x00\x00\x08" + bytes(range(8))
        + b"\xff\x07\x00\x00\x00\x00",
    ),
    (
        [Frame(0x1FFF_FFFF, b"\xaa", is_extended_id=True), Frame(0x281, bytes(12), is_fd=True)],
        b"\x01"
        + b"\xff\xff\xff\x1f\x02\x01\xaa"
        + b"\x81\x02\x00\x00\x01\x0c" + bytes(12),
    ),
]  # fmt: skip


@pytest.mark.parametrize(("frames", "payload"), TABLE)
def test_pack_and_unpack_match_the_layout_byte_for_byte(frames: list[Frame], payload: bytes) -> None:
    assert pack_bundle(frames) == payload
    unpacked = unpack_bundle(payload, timestamp=12.5)
    assert unpacked == frames
    assert all(frame.timestamp == 12.5 for frame in unpacked)


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (b"", "empty frame bundle"),
        (b"\x02", "version 2"),
        (b"\x01\x80\x00\x00", "truncated: 3 bytes left of a 6-byte record header"),
        (b"\x01\x80\x00\x00\x00\x00\x04\x07", "says 4 bytes, 1 left"),
        (b"\x01\x80\x00\x00\x00\x08\x00", "unknown flags 0x08"),
        (b"\x01\x00\x08\x00\x00\x00\x00", "out of 11-bit range"),  # id 0x800 without the 29-bit flag
        (b"\x01\x80\x00\x00\x00\x00\x09" + bytes(9), "classic CAN data length 9"),
        (b"\x01\x80\x00\x00\x00\x01\x09" + bytes(9), "CAN FD data length 9"),
    ],
)
def test_a_malformed_bundle_is_refused_whole(payload: bytes, message: str) -> None:
    with pytest.raises(FrameError, match=message):
        unpack_bundle(payload)


def _frame_fields(frames: list[Frame]) -> list[tuple[object, ...]]:
    return [
        (
            f.arbitration_id,
            type(f.arbitration_id),
            f.data,
            type(f.data),
            f.is_fd,
            f.is_extended_id,
            f.timestamp,
        )
        for f in frames
    ]


def test_the_compiled_unpacker_equals_the_python_one_on_every_bundle_valid_or_not() -> None:
    # bridge/transport/_native.c against bundle.py's own Python path: seeded bundles of every kind
    # of frame, then every one of them cut short and with single bytes changed.
    import random

    from bridge.transport import bundle

    if bundle.IMPLEMENTATION != "native":
        pytest.skip("the compiled unpacker is not built in this installation (the Python path runs)")
    rng = random.Random(3)
    lengths = {False: list(range(9)), True: [0, 1, 5, 8, 12, 16, 20, 24, 32, 48, 64]}
    payloads = [payload for _frames, payload in TABLE]
    for _ in range(300):
        frames = []
        for _ in range(rng.randrange(0, 6)):
            fd, extended = rng.random() < 0.4, rng.random() < 0.3
            arbitration_id = rng.randrange(0x2000_0000 if extended else 0x800)
            data = bytes(rng.randrange(256) for _ in range(rng.choice(lengths[fd])))
            frames.append(Frame(arbitration_id, data, is_fd=fd, is_extended_id=extended))
        payloads.append(pack_bundle(frames))
    for payload in list(payloads):
        payloads.append(payload[: rng.randrange(len(payload) + 1)])
        changed = bytearray(payload)
        changed[rng.randrange(len(changed))] = rng.randrange(256)
        payloads.append(bytes(changed))
    refused = 0
    for payload in payloads:
        compiled = bundle._COMPILED(payload, 4.25, Frame)
        try:
            expected = bundle.unpack_bundle_python(payload, 4.25)
        except FrameError:
            assert compiled is None, payload
            refused += 1
            continue
        assert compiled is not None, payload
        assert _frame_fields(compiled) == _frame_fields(expected)
        assert _frame_fields(unpack_bundle(payload, 4.25)) == _frame_fields(expected)
    assert 50 < refused < len(payloads) - 300  # both kinds were met


def _spy(endpoint: str, robot: str) -> tuple[zenoh.Session, list[str]]:
    config = zenoh.Config()
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    session = zenoh.open(config)
    keys: list[str] = []
    session.declare_subscriber(f"fjr/{robot}/**", lambda sample: keys.append(str(sample.key_expr)))
    return session, keys


@pytest.mark.parametrize("bundle", [True, False])
def test_send_many_over_zenoh_arrives_whole_and_in_order(bundle: bool) -> None:
    robot = f"b{int(bundle)}"
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    cycle = [Frame(0x501, bytes(range(8))), Frame(0x502, bytes(8)), Frame(0x080, b"\x05")]
    with (
        open_transport("zenoh", robot, role="drive", listen=[endpoint], bundle=bundle) as sender,
        open_transport("zenoh", robot, role="controller", connect=[endpoint]) as receiver,
    ):
        assert receiver.wait_for_peer("drive", 10.0)
        spy, keys = _spy(endpoint, robot)
        try:
            time.sleep(0.5)  # subscriptions propagate after liveliness
            sender.send_many(cycle)
            got = [receiver.recv(5.0) for _ in cycle]
            time.sleep(0.2)
        finally:
            spy.close()
        assert got == cycle
        assert sender.counters.sent == 3 and receiver.counters.received == 3
    if bundle:
        assert keys == [f"fjr/{robot}/bundle/drive"]
    else:
        assert keys == [f"fjr/{robot}/id/501", f"fjr/{robot}/id/502", f"fjr/{robot}/id/080"]


def test_a_receive_filter_applies_to_the_frames_inside_a_bundle() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with (
        open_transport("zenoh", "bf", role="drive", listen=[endpoint]) as sender,
        open_transport("zenoh", "bf", role="controller", connect=[endpoint], receive_ids=[0x080]) as receiver,
    ):
        assert receiver.wait_for_peer("drive", 10.0)
        time.sleep(0.5)
        sender.send_many([Frame(0x501, bytes(8)), Frame(0x080, b"\x05")])
        assert receiver.recv(5.0) == Frame(0x080, b"\x05")
        assert receiver.recv(0.3) is None
