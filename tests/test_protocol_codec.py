"""Drive-protocol codec: exact bytes, fast == cantools, round trips, E2E layout, every malformed input."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.crc import e2e_p01_crc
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

DB = load_database()
GEAR = dict.fromkeys(NODE_IDS, 0.5)
FAST = DriveCodec(DB, gear_ratio=GEAR)
REFERENCE = DriveCodec(DB, backend="cantools", gear_ratio=GEAR)
FAST_FD = DriveCodec(DB, gear_ratio=GEAR, fd=True)
REFERENCE_FD = DriveCodec(DB, backend="cantools", gear_ratio=GEAR, fd=True)

# (message, arbitration id, payload) -- payloads produced by cantools (the peer tool), spot-checked by hand:
# FeedbackLink q = 3.14159 -> raw 1570795 = 0x17F7EB at bit 12; qd = -20 -> raw 0x9E580 (20 bit) at bit 36.
EXACT = [
    (TorqueCommand(1, -1.0, True, 3), 0x101, "0893c1ff"),
    (TorqueCommand(8, 524.286, False, 14), 0x108, "d0eeff7f"),
    (TorqueCommand(2, 0.0, False, 0), 0x102, "49000000"),
    (Sync(0), 0x080, "a000000000"),
    (Sync(268435455), 0x080, "e5f0ffffff"),
    (Sync(123456), 0x080, "a406241e00"),
    (FeedbackLink(1, 3.14159, -20.0, 5), 0x181, "92b57e7f01589e"),
    (FeedbackMotor(2, 6.0, -1.0, 9), 0x202, "3609366e018ffd"),  # r = 0.5: wire 3.0 rad, -0.5 rad/s
    (DriveStatus(3, DriveState.FAULT, FaultCode.WATCHDOG_EXPIRED, True, True, -12.5, 50.0, 4), 0x303,
     "66a40396e7470d03"),
    (DriveCounters(4, 16777215, 17, 4095, 0), 0x384, "6900ffffff11f0ff"),
    (TorqueLimitConfig(5, 50.0, 1), 0x405, "66016a18"),
    (TorqueLimitAck(6, LimitResult.CLAMPED, 40.0, 2), 0x486, "6e128813"),
]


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


def test_classic_feedback_is_two_frames_that_join() -> None:
    feedback = Feedback(3, 0.25, -0.5, 0.75, -1.0, 6)
    frames = FAST.encode_feedback(feedback)
    assert [arbitration_id for arbitration_id, _ in frames] == [0x183, 0x203]
    link, motor = (FAST.decode(*frame) for frame in frames)
    assert join_feedback(link, motor) == feedback
    with pytest.raises(CounterError, match="expected equal counters"):
        join_feedback(link, FeedbackMotor(3, 0.75, -1.0, 7))


# ---- hypothesis strategies: values on the quantisation grid round-trip exactly -------------------------
nodes = st.sampled_from(NODE_IDS)
counters = st.integers(0, 14)


def grid(raw_min: int, raw_max: int, scale: float):
    return st.integers(raw_min, raw_max).map(lambda raw: raw * scale)


torque = grid(-(1 << 18), (1 << 18) - 1, 0.002)
limit = grid(0, (1 << 18) - 1, 0.002)
position = grid(-(1 << 23), (1 << 23) - 1, 2e-06)
velocity = grid(-(1 << 19), (1 << 19) - 1, 5e-05)
anything = st.one_of(
    st.builds(TorqueCommand, nodes, torque, st.booleans(), counters),
    st.builds(FeedbackLink, nodes, position, velocity, counters),
    st.builds(DriveStatus, nodes, st.sampled_from(DriveState), st.sampled_from(FaultCode), st.booleans(),
              st.booleans(), torque, limit, counters),
    st.builds(DriveCounters, nodes, st.integers(0, 2**24 - 1), st.integers(0, 4095), st.integers(0, 4095),
              counters),
    st.builds(TorqueLimitConfig, nodes, limit, counters),
    st.builds(TorqueLimitAck, nodes, st.sampled_from(LimitResult), limit, counters),
    st.builds(Sync, st.integers(0, 2**28 - 1)),
)
physical_feedback = st.builds(
    Feedback, nodes, st.floats(-16.7, 16.7), st.floats(-26.2, 26.2), st.floats(-33.4, 33.4),
    st.floats(-52.4, 52.4), counters)


@settings(max_examples=400, deadline=None)
@given(anything)
def test_fast_equals_cantools_and_round_trips(message) -> None:
    frames = FAST.encode(message)
    assert frames == REFERENCE.encode(message)
    (arbitration_id, data), = frames
    decoded = FAST.decode(arbitration_id, data)
    assert decoded == REFERENCE.decode(arbitration_id, data)
    assert_same(decoded, message)  # on-grid values come back up to the float error of raw * scale


@settings(max_examples=300, deadline=None)
@given(physical_feedback, st.booleans())
def test_feedback_fast_equals_cantools_within_resolution(feedback: Feedback, fd: bool) -> None:
    fast, reference = (FAST_FD, REFERENCE_FD) if fd else (FAST, REFERENCE)
    frames = fast.encode(feedback)
    assert frames == reference.encode(feedback)
    decoded = [fast.decode(*frame) for frame in frames]
    assert decoded == [reference.decode(*frame) for frame in frames]
    result = decoded[0] if fd else join_feedback(*decoded)
    assert abs(result.q_rad - feedback.q_rad) <= 1e-6 * (1 + 1e-9)
    assert abs(result.qd_rad_s - feedback.qd_rad_s) <= 2.5e-5 * (1 + 1e-9)
    assert abs(result.qm_rad - feedback.qm_rad) <= 1e-6 / 0.5 * (1 + 1e-9)
    assert abs(result.qmd_rad_s - feedback.qmd_rad_s) <= 2.5e-5 / 0.5 * (1 + 1e-9)


@settings(max_examples=200, deadline=None)
@given(anything)
def test_every_frame_is_valid_e2e_profile1(message) -> None:
    p01 = pytest.importorskip("e2e.p01", reason="autosar-e2e (independent C implementation) not installed")
    (arbitration_id, data), = FAST.encode(message)
    assert p01.e2e_p01_check(bytearray(data), arbitration_id)
    assert data[1] & 0x0F == (message.cycle % 15 if isinstance(message, Sync) else message.counter)


@settings(max_examples=200, deadline=None)
@given(anything, st.data())
def test_any_single_bit_flip_is_rejected(message, data) -> None:
    (arbitration_id, payload), = FAST.encode(message)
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

    def test_unknown_ids(self, codec: DriveCodec) -> None:
        for arbitration_id in (0x000, 0x100, 0x109, 0x181 | 0x40, 0x7FF, 0x500 | 1, -1, None):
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
        with pytest.raises(OutOfRangeError, match=r"N1\.State: expected 0 <= value <= 2, found 7"):
            codec.decode(arbitration_id, reprotect(arbitration_id, payload))
        payload = bytearray(data)
        payload[2] |= 0xFE  # FaultCode = 127
        with pytest.raises(OutOfRangeError, match=r"FaultCode: expected 0 <= value <= 5, found 127"):
            codec.decode(arbitration_id, reprotect(arbitration_id, payload))

    def test_sync_counter_must_follow_cycle(self, codec: DriveCodec) -> None:
        arbitration_id, data = codec.encode_sync(Sync(16))
        payload = bytearray(data)
        payload[1] = (payload[1] & 0xF0) | 2  # 16 % 15 = 1
        with pytest.raises(CounterError, match=r"Sync\.Counter: expected Cycle % 15 = 1, found 2"):
            codec.decode(arbitration_id, reprotect(arbitration_id, payload))

    @pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
    def test_non_finite(self, codec: DriveCodec, value: float) -> None:
        with pytest.raises(NonFiniteError, match=r"N2\.Torque: expected a finite number"):
            codec.encode(TorqueCommand(2, value, True, 0))
        with pytest.raises(NonFiniteError, match="LinkVelocity"):
            codec.encode(Feedback(1, 0.0, value, 0.0, 0.0, 0))
        with pytest.raises(NonFiniteError, match="MotorPositionLink"):
            codec.encode(FeedbackMotor(1, value, 0.0, 0))
        with pytest.raises(NonFiniteError, match="TorqueLimit"):
            codec.encode(TorqueLimitConfig(1, value, 0))

    @pytest.mark.parametrize("message", [
        TorqueCommand(1, 524.3, True, 0), TorqueCommand(1, -524.3, True, 0),
        FeedbackLink(1, 16.8, 0.0, 0), FeedbackLink(1, 0.0, -26.22, 0),
        FeedbackMotor(1, 2 * 16.8, 0.0, 0),  # r = 0.5: wire value 16.8 rad
        TorqueLimitConfig(1, -0.01, 0), TorqueLimitAck(1, LimitResult.ACCEPTED, 524.3, 0),
        DriveCounters(1, 2**24, 0, 0, 0), DriveCounters(1, -1, 0, 0, 0), DriveCounters(1, 0, 4096, 0, 0),
        DriveStatus(1, 3, FaultCode.NONE, False, False, 0.0, 0.0, 0), Sync(2**28), Sync(-1),
    ])
    def test_out_of_range(self, codec: DriveCodec, message) -> None:
        with pytest.raises(OutOfRangeError):
            codec.encode(message)

    @pytest.mark.parametrize("message", [
        TorqueCommand(0, 1.0, True, 0), TorqueCommand(9, 1.0, True, 0), TorqueCommand(True, 1.0, True, 0),
        TorqueCommand(1, 1.0, True, 15), TorqueCommand(1, 1.0, True, -1), TorqueCommand(1, "1", True, 0),
        TorqueCommand(1, 1.0, 2, 0), DriveCounters(1, 1.5, 0, 0, 0), FeedbackLink(1, None, 0.0, 0),
    ])
    def test_bad_node_counter_and_types(self, codec: DriveCodec, message) -> None:
        with pytest.raises(OutOfRangeError, match=r"(?i)expected"):
            codec.encode(message)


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


def test_gear_ratio_scales_motor_quantities_on_the_wire() -> None:
    geared = DriveCodec(DB, gear_ratio=0.01)
    direct = DriveCodec(DB, gear_ratio=1.0)
    frame = geared.encode_feedback_motor(FeedbackMotor(1, 300.0, -1500.0, 0))  # motor side, r = 0.01
    assert frame == direct.encode_feedback_motor(FeedbackMotor(1, 3.0, -15.0, 0))
    assert geared.decode(*frame) == FeedbackMotor(1, 300.0, -1500.0, 0)
    with pytest.raises(OutOfRangeError, match="MotorPositionLink"):
        direct.encode_feedback_motor(FeedbackMotor(1, 300.0, 0.0, 0))
    with pytest.raises(ValueError, match="gear_ratio"):
        DriveCodec(DB, gear_ratio=0.0)


def test_unknown_backend() -> None:
    with pytest.raises(ValueError, match="backend: expected one of"):
        DriveCodec(DB, backend="bitstruct")


def test_default_database_is_the_packaged_dbc() -> None:
    assert dbc_path() == Path(__file__).resolve().parents[1] / "bridge" / "fjr_drive.dbc"
    codec = DriveCodec()
    assert codec.encode(EXACT[0][0]) == [(0x101, bytes.fromhex("0893c1ff"))]


@pytest.mark.parametrize(("old", "new", "problem"), [
    ("SG_ Torque : 13|19@1- (0.002,0)", "SG_ Torque : 13|19@1- (0.001,0)", "TorqueCommand_N1.Torque"),
    ("BO_ 385 FeedbackLink_N1: 7", "BO_ 385 FeedbackLink_N1: 8", "expected DLC 7"),
    ("SG_ LinkPosition : 12|24@1-", "SG_ LinkPosition : 12|23@1-", "LinkPosition"),
    ("BO_ 128 Sync: 5", "BO_ 129 Sync: 5", "0x080"),
])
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
