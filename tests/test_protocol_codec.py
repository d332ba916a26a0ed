"""Drive-protocol codec: exact bytes, fast == cantools, round trips, E2E layout, every malformed input."""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.protocol import (
    NODE_IDS,
    CounterError,
    CrcMismatchError,
    DriveCodec,
    DriveCounters,
    DriveState,
    DriveStatus,
    FaultCode,
    Feedback,
    FeedbackLink,
    FeedbackMotor,
    FrameError,
    LimitResult,
    NonFiniteError,
    OutOfRangeError,
    ProtocolDefinitionError,
    Sync,
    TorqueCommand,
    TorqueLimitAck,
    TorqueLimitConfig,
    UnknownFrameError,
    WrongDlcError,
    dbc_path,
    join_feedback,
    load_database,
)
from bridge.protocol.crc import e2e_p01_crc

DB = load_database()
GEAR = dict.fromkeys(NODE_IDS, 0.5)
FAST = DriveCodec(DB, gear_ratio=GEAR)  # feedback_layout "compact" by default
REFERENCE = DriveCodec(DB, backend="cantools", gear_ratio=GEAR)
FAST_SPLIT = DriveCodec(DB, gear_ratio=GEAR, feedback_layout="split")
REFERENCE_SPLIT = DriveCodec(DB, backend="cantools", gear_ratio=GEAR, feedback_layout="split")
FAST_FD = DriveCodec(DB, gear_ratio=GEAR, fd=True)
REFERENCE_FD = DriveCodec(DB, backend="cantools", gear_ratio=GEAR, fd=True)
CODECS = {"compact": (FAST, REFERENCE), "split": (FAST_SPLIT, REFERENCE_SPLIT), "fd": (FAST_FD, REFERENCE_FD)}

# (message, arbitration id, payload) -- payloads produced by cantools (the peer tool), spot-checked by hand:
# FeedbackLink q = 3.14159 -> raw 1570795 = 0x17F7EB at bit 12; qd = -20 -> raw 0x9E580 (20 bit) at bit 36.
EXACT = [
    (TorqueCommand(1, -1.0, True, 3), 0x101, "0893c1ff"),
    (TorqueCommand(8, 524.286, False, 14), 0x108, "d0eeff7f"),
    (TorqueCommand(2, 0.0, False, 0), 0x102, "49000000"),
    (Sync(0), 0x080, "00"),
    (Sync(255), 0x080, "ff"),
    (Sync(64), 0x080, "40"),
    (FeedbackLink(1, 3.14159, -20.0, 5), 0x181, "92b57e7f01589e"),
    (FeedbackMotor(2, 6.0, -1.0, 9), 0x202, "3609366e018ffd"),  # r = 0.5: wire 3.0 rad, -0.5 rad/s
    (
        DriveStatus(3, DriveState.FAULT, FaultCode.WATCHDOG_EXPIRED, True, True, -12.5, 50.0, 4),
        0x303,
        "66a40396e7470d03",
    ),
    # after a reboot: State 3 at bit 12 (byte 1's high nibble 3, its low nibble the counter 7)
    (
        DriveStatus(2, DriveState.NOT_CONFIGURED, FaultCode.NONE, False, False, 0.0, 50.0, 7),
        0x302,
        "0f37000000400d03",
    ),
    (DriveCounters(4, 16777215, 17, 4095, 0), 0x384, "6900ffffff11f0ff"),
    (TorqueLimitConfig(5, 50.0, 1), 0x405, "66016a18"),
    (TorqueLimitAck(6, LimitResult.CLAMPED, 40.0, 2), 0x486, "6e128813"),
    # FeedbackCompact, hand-packed below (test_compact_exact_bytes_by_hand); r = 0.5 doubles qm, qmd
    (Feedback(1, 1.0, -0.5, 2.0, 1.0, 5), 0x501, "05093d78ecd14706"),
    (Feedback(8, -4.194304, 6.5534, 2 * 4.095, 2 * -10.24, 14), 0x508, "0e0000fffffe1f80"),
    (Feedback(3, 0.0, 0.0, 0.0, 0.0, 0), 0x503, "0000000000000000"),
]


def hand_pack(dlc: int, fields: list[tuple[int, int, int]]) -> bytes:
    """Little-endian (Intel) bit fields (raw, start, length) packed one bit at a time into dlc bytes."""
    bits = [0] * (8 * dlc)
    for raw, start, length in fields:
        for i in range(length):
            bits[start + i] = (raw >> i) & 1  # Python's >> on a negative int gives two's complement bits
    return bytes(sum(bits[8 * n + i] << i for i in range(8)) for n in range(dlc))


def test_compact_exact_bytes_by_hand() -> None:
    # Counter 0|4, LinkPosition 4|21 @ 4e-6, LinkVelocity 25|16 @ 2e-4, MotorPositionLink 41|13 @ 1e-3,
    # MotorVelocityLink 54|10 @ 2e-2 (link-referred r*qm, r*qmd with r = 0.5)
    # 1.0 rad = 250000 steps, -0.5 rad/s = -2500, wire 1.0 rad = 1000, wire 0.5 rad/s = 25
    assert hand_pack(8, [(5, 0, 4), (250000, 4, 21), (-2500, 25, 16), (1000, 41, 13), (25, 54, 10)]) == (
        bytes.fromhex(EXACT[-3][2])
    )
    extremes = [(14, 0, 4), (-(1 << 20), 4, 21), (32767, 25, 16), (4095, 41, 13), (-512, 54, 10)]
    assert hand_pack(8, extremes) == bytes.fromhex(EXACT[-2][2])
    assert hand_pack(1, [(64, 0, 8)]) == bytes.fromhex("40")  # Sync: the byte k mod 256


@pytest.mark.parametrize("codec", [FAST, REFERENCE], ids=["fast", "cantools"])
@pytest.mark.parametrize(("message", "arbitration_id", "payload"), EXACT)
def test_exact_bytes(codec: DriveCodec, message, arbitration_id: int, payload: str) -> None:
    assert codec.encode(message) == [(arbitration_id, bytes.fromhex(payload))]
    assert_same(codec.decode(arbitration_id, bytes.fromhex(payload)), message)


def assert_same(decoded, message) -> None:
    """Equal types and fields; floats up to the rounding error of raw * scale."""
    assert type(decoded) is type(message)
    for name in message.__dataclass_fields__:
        expected, found = getattr(message, name), getattr(decoded, name)
        if isinstance(expected, float):
            assert found == pytest.approx(expected, rel=1e-12, abs=1e-12), name
        else:
            assert found == expected, name


def test_fd_feedback_exact_bytes() -> None:
    frames = DriveCodec(DB, fd=True).encode(Feedback(7, -1.5, 2.5, -3.0, 4.0, 11))  # r = 1
    assert frames == [(0x287, bytes.fromhex("290be5480f350ca01ce9803801000000"))]
    assert DB.get_message_by_frame_id(0x287).is_fd


def test_split_feedback_is_two_frames_that_join() -> None:
    feedback = Feedback(3, 0.25, -0.5, 0.75, -1.0, 6)
    frames = FAST_SPLIT.encode_feedback(feedback)
    assert [arbitration_id for arbitration_id, _ in frames] == [0x183, 0x203]
    link, motor = (FAST_SPLIT.decode(*frame) for frame in frames)
    assert join_feedback(link, motor) == feedback
    with pytest.raises(CounterError, match="expected equal counters"):
        join_feedback(link, FeedbackMotor(3, 0.75, -1.0, 7))


def test_layouts_and_the_fd_keyword() -> None:
    feedback = Feedback(2, 0.5, -0.25, 1.0, 0.5, 7)
    assert [len(DriveCodec(DB, feedback_layout=name).encode(feedback)) for name in CODECS] == [1, 2, 1]
    assert [i for i, _ in DriveCodec(DB, feedback_layout="compact").encode(feedback)] == [0x502]
    assert DriveCodec(DB, fd=True).feedback_layout == "fd" and DriveCodec(DB, fd=True).fd
    assert DriveCodec(DB, fd=False).feedback_layout == "compact" and not DriveCodec(DB).fd
    assert DriveCodec(DB, fd=False, feedback_layout="split").feedback_layout == "split"
    for kwargs in (
        dict(fd=True, feedback_layout="compact"),
        dict(fd=False, feedback_layout="fd"),
        dict(feedback_layout="classic"),
    ):
        with pytest.raises(ValueError, match="expected"):
            DriveCodec(DB, **kwargs)


def test_decode_accepts_every_layout() -> None:
    # the layout only chooses what encode_feedback sends; any codec decodes all feedback messages
    feedback = Feedback(4, 0.5, -0.25, 1.0, 0.8, 9)  # on every layout's grid (r = 0.5)
    for name, (fast, _) in CODECS.items():
        frames = fast.encode(feedback)
        decoded = [FAST.decode(*frame) for frame in frames]
        assert (join_feedback(*decoded) if name == "split" else decoded[0]) == feedback
    assert FAST.encode_feedback_fd(feedback) == FAST_FD.encode(feedback)[0]
    assert FAST_FD.encode_feedback_compact(feedback) == FAST.encode(feedback)[0]


def test_sync_sends_the_cycle_modulo_256() -> None:
    for codec in (FAST, REFERENCE):
        for k, byte in ((0, 0), (255, 255), (256, 0), (1000, 1000 - 3 * 256), (2**40 + 7, 7)):
            assert codec.encode_sync(Sync(k)) == (0x080, bytes([byte]))
            assert codec.decode(0x080, bytes([byte])) == Sync(byte)


def test_unwrapping_sync_recovers_the_cycle() -> None:
    # the receiver's rule k = k_prev + ((c - c_prev) mod 256) recovers k across wraps and gaps < 256
    k_prev, c_prev = 0, 0
    for k in (1, 2, 200, 255, 256, 257, 500, 511, 512, 700, 955):
        c = FAST.decode(*FAST.encode_sync(Sync(k))).cycle
        k_prev, c_prev = k_prev + (c - c_prev) % 256, c
        assert k_prev == k


def test_compact_and_sync_carry_no_crc() -> None:
    # classic CAN's CRC-15 guards these on the wire; a flipped value bit decodes to a neighbour value
    arbitration_id, data = FAST.encode_feedback_compact(Feedback(1, 1.0, 0.0, 0.0, 0.0, 5))
    flipped = bytes([data[0] ^ 0x10]) + data[1:]  # bit 4: the LSB of LinkPosition
    assert FAST.decode(arbitration_id, flipped).q_rad == pytest.approx(1.0 + 4e-6, abs=1e-12)
    assert REFERENCE.decode(arbitration_id, flipped) == FAST.decode(arbitration_id, flipped)
    assert data[0] & 0x0F == 5  # the alive counter is the low nibble of byte 0


# ---- hypothesis strategies: values on the quantisation grid round-trip exactly -------------------------
nodes = st.sampled_from(NODE_IDS)
counters = st.integers(0, 14)


def grid(raw_min: int, raw_max: int, scale: float):
    return st.integers(raw_min, raw_max).map(lambda raw: raw * scale)


torque = grid(-(1 << 18), (1 << 18) - 1, 0.002)
limit = grid(0, (1 << 18) - 1, 0.002)
position = grid(-(1 << 23), (1 << 23) - 1, 2e-06)
velocity = grid(-(1 << 19), (1 << 19) - 1, 5e-05)
# motor values are sent as r*qm with r = 0.5 (exact in binary), so qm = wire / 0.5 stays on the grid
compact_feedback = st.builds(
    Feedback,
    nodes,
    grid(-(1 << 20), (1 << 20) - 1, 4e-06),
    grid(-(1 << 15), (1 << 15) - 1, 0.0002),
    grid(-(1 << 12), (1 << 12) - 1, 0.001).map(lambda x: x / 0.5),
    grid(-(1 << 9), (1 << 9) - 1, 0.02).map(lambda x: x / 0.5),
    counters,
)
protected = st.one_of(
    st.builds(TorqueCommand, nodes, torque, st.booleans(), counters),
    st.builds(FeedbackLink, nodes, position, velocity, counters),
    st.builds(
        DriveStatus,
        nodes,
        st.sampled_from(DriveState),
        st.sampled_from(FaultCode),
        st.booleans(),
        st.booleans(),
        torque,
        limit,
        counters,
    ),
    st.builds(
        DriveCounters, nodes, st.integers(0, 2**24 - 1), st.integers(0, 4095), st.integers(0, 4095), counters
    ),
    st.builds(TorqueLimitConfig, nodes, limit, counters),
    st.builds(TorqueLimitAck, nodes, st.sampled_from(LimitResult), limit, counters),
)
anything = st.one_of(protected, compact_feedback, st.builds(Sync, st.integers(0, 255)))
# physical ranges per layout (motor side with r = 0.5) and the worst-case quantisation error
PHYSICAL = {
    "compact": ((4.19, 6.55, 8.19, 20.4), (2e-6, 1e-4, 1e-3, 2e-2)),
    "split": ((16.7, 26.2, 33.4, 52.4), (1e-6, 2.5e-5, 2e-6, 5e-5)),
}
PHYSICAL["fd"] = PHYSICAL["split"]


@st.composite
def physical_feedback(draw, layout_name: str) -> Feedback:
    limits = PHYSICAL[layout_name][0]
    return Feedback(draw(nodes), *(draw(st.floats(-limit, limit)) for limit in limits), draw(counters))


@settings(max_examples=400, deadline=None)
@given(anything)
def test_fast_equals_cantools_and_round_trips(message) -> None:
    frames = FAST.encode(message)
    assert frames == REFERENCE.encode(message)
    ((arbitration_id, data),) = frames
    decoded = FAST.decode(arbitration_id, data)
    assert decoded == REFERENCE.decode(arbitration_id, data)
    assert_same(decoded, message)  # on-grid values come back up to the float error of raw * scale


@settings(max_examples=300, deadline=None)
@given(st.data(), st.sampled_from(sorted(CODECS)))
def test_feedback_fast_equals_cantools_within_resolution(data, layout_name: str) -> None:
    feedback = data.draw(physical_feedback(layout_name))
    fast, reference = CODECS[layout_name]
    frames = fast.encode(feedback)
    assert frames == reference.encode(feedback)
    decoded = [fast.decode(*frame) for frame in frames]
    assert decoded == [reference.decode(*frame) for frame in frames]
    result = join_feedback(*decoded) if layout_name == "split" else decoded[0]
    errors = PHYSICAL[layout_name][1]  # half a step; motor steps are 1/r = 2 times coarser
    assert abs(result.q_rad - feedback.q_rad) <= errors[0] * (1 + 1e-9)
    assert abs(result.qd_rad_s - feedback.qd_rad_s) <= errors[1] * (1 + 1e-9)
    assert abs(result.qm_rad - feedback.qm_rad) <= errors[2] * (1 + 1e-9)
    assert abs(result.qmd_rad_s - feedback.qmd_rad_s) <= errors[3] * (1 + 1e-9)


@settings(max_examples=200, deadline=None)
@given(protected)
def test_every_protected_frame_is_valid_e2e_profile1(message) -> None:
    p01 = pytest.importorskip("e2e.p01", reason="autosar-e2e (independent C implementation) not installed")
    ((arbitration_id, data),) = FAST.encode(message)
    assert p01.e2e_p01_check(bytearray(data), arbitration_id)
    assert data[1] & 0x0F == message.counter


@settings(max_examples=200, deadline=None)
@given(protected, st.data())
def test_any_single_bit_flip_is_rejected(message, data) -> None:
    ((arbitration_id, payload),) = FAST.encode(message)
    bit = data.draw(st.integers(0, 8 * len(payload) - 1))
    corrupted = bytearray(payload)
    corrupted[bit // 8] ^= 1 << (bit % 8)
    for codec in (FAST, REFERENCE):
        with pytest.raises(CrcMismatchError, match=r"\.CRC: expected 0x[0-9A-F]{2}, found 0x"):
            codec.decode(arbitration_id, bytes(corrupted))


# ---- malformed inputs -----------------------------------------------------------------------------------
def reprotect(arbitration_id: int, payload: bytearray) -> bytes:
    payload[0] = e2e_p01_crc(arbitration_id, payload[1:])
    return bytes(payload)


@pytest.mark.parametrize("codec", [FAST, REFERENCE], ids=["fast", "cantools"])
class TestRejected:
    def test_wrong_dlc(self, codec: DriveCodec) -> None:
        arbitration_id, data = codec.encode_torque_command(TorqueCommand(1, 1.0, True, 0))
        for bad in (data[:-1], data + b"\x00", b"", data * 2):
            with pytest.raises(WrongDlcError, match=r"TorqueCommand_N1 \(0x101\): expected DLC 4, found"):
                codec.decode(arbitration_id, bad)

    def test_wrong_dlc_of_unprotected_frames(self, codec: DriveCodec) -> None:
        arbitration_id, data = codec.encode_feedback_compact(Feedback(1, 0.1, 0.2, 0.3, 0.4, 0))
        for bad in (data[:-1], data + b"\x00", b""):
            with pytest.raises(WrongDlcError, match=r"FeedbackCompact_N1 \(0x501\): expected DLC 8, found"):
                codec.decode(arbitration_id, bad)
        for bad in (b"", b"\x00\x00", bytes.fromhex("a000000000")):  # the old 5-byte Sync is rejected
            with pytest.raises(WrongDlcError, match=r"Sync \(0x080\): expected DLC 1, found"):
                codec.decode(0x080, bad)

    def test_unknown_ids(self, codec: DriveCodec) -> None:
        unknown = (0x000, 0x100, 0x109, 0x181 | 0x40, 0x7FF, 0x500, 0x509, 0x580 | 1, -1, None, [])
        for arbitration_id in unknown:
            with pytest.raises(UnknownFrameError, match="expected a drive-protocol id"):
                codec.decode(arbitration_id, bytes(4))

    def test_counter_15_is_invalid(self, codec: DriveCodec) -> None:
        arbitration_id, data = codec.encode_torque_command(TorqueCommand(1, 1.0, True, 14))
        payload = bytearray(data)
        payload[1] |= 0x0F
        with pytest.raises(OutOfRangeError, match=r"N1\.Counter: expected 0 <= counter <= 14, found 15"):
            codec.decode(arbitration_id, reprotect(arbitration_id, payload))

    def test_unknown_enum_values(self, codec: DriveCodec) -> None:
        status = DriveStatus(1, DriveState.ENABLED, FaultCode.NONE, False, False, 0.0, 10.0, 0)
        arbitration_id, data = codec.encode_drive_status(status)
        payload = bytearray(data)
        payload[1] |= 0x70  # State = 7
        with pytest.raises(OutOfRangeError, match=r"N1\.State: expected 0 <= value <= 3, found 7"):
            codec.decode(arbitration_id, reprotect(arbitration_id, payload))
        payload = bytearray(data)
        payload[2] |= 0xFE  # FaultCode = 127
        with pytest.raises(OutOfRangeError, match=r"FaultCode: expected 0 <= value <= 5, found 127"):
            codec.decode(arbitration_id, reprotect(arbitration_id, payload))

    def test_compact_counter_15_is_invalid(self, codec: DriveCodec) -> None:
        arbitration_id, data = codec.encode_feedback_compact(Feedback(2, 0.1, 0.2, 0.3, 0.4, 14))
        corrupted = bytes([data[0] | 0x0F]) + data[1:]
        expected = r"FeedbackCompact_N2\.Counter: expected 0 <= counter <= 14, found 15"
        with pytest.raises(OutOfRangeError, match=expected):
            codec.decode(arbitration_id, corrupted)

    @pytest.mark.parametrize("cycle", [-1, 1.5, "3", None])
    def test_bad_sync_cycle(self, codec: DriveCodec, cycle) -> None:
        with pytest.raises(OutOfRangeError, match=r"Sync\.Cycle: expected"):
            codec.encode_sync(Sync(cycle))

    @pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
    def test_non_finite(self, codec: DriveCodec, value: float) -> None:
        with pytest.raises(NonFiniteError, match=r"N2\.Torque: expected a finite number"):
            codec.encode(TorqueCommand(2, value, True, 0))
        for layout_name in CODECS:
            for index, signal in enumerate(
                ("LinkPosition", "LinkVelocity", "MotorPositionLink", "MotorVelocityLink")
            ):
                values = [0.0] * 4
                values[index] = value
                layout_codec = DriveCodec(DB, backend=codec.backend, feedback_layout=layout_name)
                with pytest.raises(NonFiniteError, match=rf"_N1\.{signal}: expected a finite number"):
                    layout_codec.encode(Feedback(1, *values, 0))
        with pytest.raises(NonFiniteError, match="MotorPositionLink"):
            codec.encode(FeedbackMotor(1, value, 0.0, 0))
        with pytest.raises(NonFiniteError, match="TorqueLimit"):
            codec.encode(TorqueLimitConfig(1, value, 0))

    @pytest.mark.parametrize(
        "message",
        [
            TorqueCommand(1, 524.3, True, 0),
            TorqueCommand(1, -524.3, True, 0),
            FeedbackLink(1, 16.8, 0.0, 0),
            FeedbackLink(1, 0.0, -26.22, 0),
            FeedbackMotor(1, 2 * 16.8, 0.0, 0),  # r = 0.5: wire value 16.8 rad
            TorqueLimitConfig(1, -0.01, 0),
            TorqueLimitAck(1, LimitResult.ACCEPTED, 524.3, 0),
            DriveCounters(1, 2**24, 0, 0, 0),
            DriveCounters(1, -1, 0, 0, 0),
            DriveCounters(1, 0, 4096, 0, 0),
            DriveStatus(1, 4, FaultCode.NONE, False, False, 0.0, 0.0, 0),
            Sync(-1),
            # compact (r = 0.5): wire ranges [-4.194304, 4.1943] rad, [-6.5536, 6.5534] rad/s,
            # [-4.096, 4.095] rad, [-10.24, 10.22] rad/s
            Feedback(1, 4.19431, 0.0, 0.0, 0.0, 0),
            Feedback(1, -4.19431, 0.0, 0.0, 0.0, 0),
            Feedback(1, 0.0, 6.5535, 0.0, 0.0, 0),
            Feedback(1, 0.0, -6.5537, 0.0, 0.0, 0),
            Feedback(1, 0.0, 0.0, 2 * 4.0951, 0.0, 0),
            Feedback(1, 0.0, 0.0, 2 * -4.0961, 0.0, 0),
            Feedback(1, 0.0, 0.0, 0.0, 2 * 10.221, 0),
            Feedback(1, 0.0, 0.0, 0.0, 2 * -10.241, 0),
        ],
    )
    def test_out_of_range(self, codec: DriveCodec, message) -> None:
        with pytest.raises(OutOfRangeError):
            codec.encode(message)

    @pytest.mark.parametrize(
        "message",
        [
            Feedback(0, 0.0, 0.0, 0.0, 0.0, 0),
            Feedback(9, 0.0, 0.0, 0.0, 0.0, 0),
            Feedback(True, 0.0, 0.0, 0.0, 0.0, 0),
            Feedback(1.0, 0.0, 0.0, 0.0, 0.0, 0),
            Feedback(1, 0.0, 0.0, 0.0, 0.0, 15),
            Feedback(1, 0.0, 0.0, 0.0, 0.0, True),
            Feedback(1, "0", 0.0, 0.0, 0.0, 0),
            Feedback(1, 0.0, 0.0, None, 0.0, 0),
        ],
    )
    def test_bad_compact_node_counter_and_types(self, codec: DriveCodec, message) -> None:
        with pytest.raises(OutOfRangeError, match=r"(?i)expected"):
            codec.encode(message)

    @pytest.mark.parametrize(
        "message",
        [
            TorqueCommand(0, 1.0, True, 0),
            TorqueCommand(9, 1.0, True, 0),
            TorqueCommand(True, 1.0, True, 0),
            TorqueCommand(1, 1.0, True, 15),
            TorqueCommand(1, 1.0, True, -1),
            TorqueCommand(1, "1", True, 0),
            TorqueCommand(1, 1.0, 2, 0),
            DriveCounters(1, 1.5, 0, 0, 0),
            FeedbackLink(1, None, 0.0, 0),
        ],
    )
    def test_bad_node_counter_and_types(self, codec: DriveCodec, message) -> None:
        with pytest.raises(OutOfRangeError, match=r"(?i)expected"):
            codec.encode(message)


def test_compact_range_errors_name_field_and_limits() -> None:
    # fast path only: the cantools backend passes cantools' own wording through
    expected = r"FeedbackCompact_N1\.LinkVelocity: expected -6\.5536 <= value <= 6\.5534 rad/s, found 7\.0"
    with pytest.raises(OutOfRangeError, match=expected):
        FAST.encode(Feedback(1, 0.0, 7.0, 0.0, 0.0, 0))


def test_errors_are_value_errors_with_one_line_messages() -> None:
    with pytest.raises(ValueError) as info:
        FAST.decode(0x101, b"\x00")
    assert isinstance(info.value, FrameError) and "\n" not in str(info.value)


def test_tolerance_at_range_edge_matches_cantools() -> None:
    # cantools accepts |excess| <= scale * 1e-6; the fast path must draw the same line
    inside = TorqueCommand(1, 524.286 + 0.002 * 0.9e-6, True, 0)
    outside = TorqueCommand(1, 524.286 + 0.002 * 1.5e-6, True, 0)
    assert FAST.encode(inside) == REFERENCE.encode(inside)
    for codec in (FAST, REFERENCE):
        with pytest.raises(OutOfRangeError):
            codec.encode(outside)


def test_integer_valued_floats_and_numpy_scalars_encode_like_floats() -> None:
    np = pytest.importorskip("numpy")
    reference = FAST.encode(Feedback(1, 1.0, -2.0, 0.0, 3.0, 4))
    assert FAST.encode(Feedback(1, 1, -2, 0, 3, 4)) == reference
    assert FAST.encode(Feedback(1, *np.array([1.0, -2.0, 0.0, 3.0]), np.int64(4).item())) == reference


def test_missing_gear_ratio_is_reported() -> None:
    partial = DriveCodec(DB, gear_ratio={1: 0.5})
    frame = FAST.encode_feedback_compact(Feedback(2, 0.0, 0.0, 0.0, 0.0, 0))
    with pytest.raises(OutOfRangeError, match="no ratio configured for node 2"):
        partial.decode(*frame)
    with pytest.raises(OutOfRangeError, match="no ratio configured for node 2"):
        partial.encode(Feedback(2, 0.0, 0.0, 0.0, 0.0, 0))
    assert partial.decode(*FAST.encode_torque_command(TorqueCommand(2, 1.0, True, 0))).torque_nm == 1.0


def test_gear_ratio_scales_motor_quantities_on_the_wire() -> None:
    geared = DriveCodec(DB, gear_ratio=0.01)
    direct = DriveCodec(DB, gear_ratio=1.0)
    frame = geared.encode_feedback_motor(FeedbackMotor(1, 300.0, -1500.0, 0))  # motor side, r = 0.01
    assert frame == direct.encode_feedback_motor(FeedbackMotor(1, 3.0, -15.0, 0))
    assert geared.decode(*frame) == FeedbackMotor(1, 300.0, -1500.0, 0)
    with pytest.raises(OutOfRangeError, match="MotorPositionLink"):
        direct.encode_feedback_motor(FeedbackMotor(1, 300.0, 0.0, 0))
    compact = geared.encode(Feedback(1, 0.0, 0.0, 300.0, -500.0, 0))  # wire 3 rad, -5 rad/s
    assert compact == direct.encode(Feedback(1, 0.0, 0.0, 3.0, -5.0, 0))
    assert geared.decode(*compact[0]).qm_rad == pytest.approx(300.0)
    with pytest.raises(ValueError, match="gear_ratio"):
        DriveCodec(DB, gear_ratio=0.0)


def test_unknown_backend() -> None:
    with pytest.raises(ValueError, match="backend: expected one of"):
        DriveCodec(DB, backend="bitstruct")


def test_default_database_is_the_packaged_dbc() -> None:
    assert dbc_path() == Path(__file__).resolve().parents[1] / "bridge" / "protocol" / "fjr_drive.dbc"
    codec = DriveCodec()
    assert codec.encode(EXACT[0][0]) == [(0x101, bytes.fromhex("0893c1ff"))]


@pytest.mark.parametrize(
    ("old", "new", "problem"),
    [
        ("SG_ Torque : 13|19@1- (0.002,0)", "SG_ Torque : 13|19@1- (0.001,0)", "TorqueCommand_N1.Torque"),
        ("BO_ 385 FeedbackLink_N1: 7", "BO_ 385 FeedbackLink_N1: 8", "expected DLC 7"),
        ("SG_ LinkPosition : 12|24@1-", "SG_ LinkPosition : 12|23@1-", "LinkPosition"),
        ("BO_ 128 Sync: 1", "BO_ 129 Sync: 1", "0x080"),
        ("BO_ 128 Sync: 1", "BO_ 128 Sync: 2", "Sync: expected DLC 1"),
        (
            "SG_ LinkVelocity : 25|16@1- (0.0002,0)",
            "SG_ LinkVelocity : 25|16@1- (0.0001,0)",
            "FeedbackCompact_N1.LinkVelocity",
        ),
        (
            "SG_ MotorVelocityLink : 54|10@1-",
            "SG_ MotorVelocityLink : 54|9@1-",
            "FeedbackCompact_N1.MotorVelocityLink",
        ),
        (
            "SG_ Counter : 0|4@1+ (1,0) [0|14]",
            "SG_ Counter : 0|4@1+ (1,0) [0|15]",
            "FeedbackCompact_N1.Counter",
        ),
    ],
)
def test_layout_drift_from_dbc_is_detected(tmp_path: Path, old: str, new: str, problem: str) -> None:
    text = dbc_path().read_text()
    assert old in text
    changed = tmp_path / "changed.dbc"
    changed.write_text(text.replace(old, new, 1))
    with pytest.raises(ProtocolDefinitionError, match=problem.replace(".", r"\.")):
        DriveCodec(load_database(changed))


def test_dbc_ids_follow_the_scheme() -> None:
    for message in DB.messages:
        node = message.frame_id & 0x7F
        assert not message.is_extended_frame and message.frame_id < 0x800
        if message.name == "Sync":
            assert message.frame_id == 0x080
        else:
            assert message.name.endswith(f"_N{node}") and node in NODE_IDS


def test_the_dbc_is_parsed_once_per_file_version(tmp_path: Path) -> None:
    from bridge.protocol import dbc

    assert dbc.load_database() is dbc.load_database()  # shared: ~0.14 s a parse, twice a run
    copy = tmp_path / "copy.dbc"
    copy.write_text(dbc.dbc_path().read_text())
    first = dbc.load_database(copy)
    assert dbc.load_database(copy) is first
    copy.write_text(dbc.dbc_path().read_text().replace("BO_ ", "BO_  ", 1))  # a new version of the file
    os.utime(copy, ns=(time.time_ns() + 10**9, time.time_ns() + 10**9))
    again = dbc.load_database(copy)
    assert again is not first and [m.name for m in again.messages] == [m.name for m in first.messages]
