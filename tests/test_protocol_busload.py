"""Bus load: frame lengths against published figures and an exact bit-stuffing simulation; totals by hand."""

from __future__ import annotations

import random

import pytest

from bridge.protocol import busload
from bridge.protocol.busload import bus_load, classic_frame_bits, fd_frame_bits, fd_padded_length


# notes/can-drives.md §3 (can-utils canframelen.h / Davis et al. 2007): nominal 47 + 8n, worst 55 + 10n
@pytest.mark.parametrize(
    ("dlc", "nominal", "worst"), [(0, 47, 55), (1, 55, 65), (4, 79, 95), (6, 95, 115), (8, 111, 135)]
)
def test_classic_frame_lengths(dlc: int, nominal: int, worst: int) -> None:
    assert classic_frame_bits(dlc, worst_case=False) == nominal
    assert classic_frame_bits(dlc) == worst


def can_crc15(bits: list[int]) -> int:
    register = 0
    for bit in bits:
        feedback = bit ^ ((register >> 14) & 1)
        register = (register << 1) & 0x7FFF
        if feedback:
            register ^= 0x4599
    return register


def exact_classic_bits(arbitration_id: int, data: bytes) -> int:
    """Build the SOF..CRC bit stream of a standard data frame, count stuff bits, add the fixed tail."""
    bits = [0] + [(arbitration_id >> (10 - i)) & 1 for i in range(11)] + [0, 0, 0]  # SOF, ID, RTR, IDE, r0
    bits += [(len(data) >> (3 - i)) & 1 for i in range(4)]
    for byte in data:
        bits += [(byte >> (7 - i)) & 1 for i in range(8)]
    crc = can_crc15(bits)
    bits += [(crc >> (14 - i)) & 1 for i in range(15)]
    stuffed, run, previous = 0, 0, None
    for bit in bits:
        run = run + 1 if bit == previous else 1
        previous = bit
        if run == 5:  # insert the complement; it starts a new run
            stuffed += 1
            previous, run = 1 - bit, 1
    return len(bits) + stuffed + 1 + 2 + 7 + 3  # CRC delimiter, ACK, EOF, IFS


def test_worst_case_formula_bounds_exact_stuffing() -> None:
    rng = random.Random(4)
    for _ in range(3000):
        dlc = rng.randint(0, 8)
        pattern = rng.choice([0x00, 0xFF, None])
        data = bytes(pattern if pattern is not None else rng.randrange(256) for _ in range(dlc))
        exact = exact_classic_bits(rng.choice([0x000, 0x080, 0x101, 0x7FF, rng.randrange(0x800)]), data)
        assert classic_frame_bits(dlc, worst_case=False) <= exact <= classic_frame_bits(dlc)
    assert (
        exact_classic_bits(0x000, bytes(8)) > classic_frame_bits(8, worst_case=False) + 10
    )  # zeros stuff a lot


def test_fd_frame_lengths_by_hand() -> None:
    # 16 bytes: arbitration 17 + 4 stuff + 13 tail = 34; data 1 + 4 + 128 + (149 // 4 - 4 = 33) + 4 + 17 + 6
    assert fd_frame_bits(16) == (34, 193)
    assert fd_frame_bits(16, worst_case=False) == (30, 160)
    # 64 bytes: CRC-21 with 7 fixed stuff bits; data 1 + 4 + 512 + (533 // 4 - 4 = 129) + 4 + 21 + 7
    assert fd_frame_bits(64) == (34, 678)
    assert [fd_padded_length(n) for n in (0, 8, 9, 13, 17, 33, 64)] == [0, 8, 12, 16, 20, 48, 64]
    with pytest.raises(ValueError, match=r"0\.\.64"):
        fd_padded_length(65)


def test_two_joints_compact_meets_the_55_percent_goal() -> None:
    # per cycle: Sync (DLC 1) 65, 2 x TorqueCommand (4) 95, 2 x FeedbackCompact (8) 135,
    # DriveStatus (8) 135 x 2/20, DriveCounters (8) 135 x 2/100 -> 541.2 bit per 1 ms at 1 Mbit/s
    load = bus_load(2, 1000)
    assert load.feedback_layout == "compact" and not load.fd
    assert load.bits_per_cycle == pytest.approx(65 + 2 * 95 + 2 * 135 + 0.1 * 135 + 0.02 * 135)
    assert load.percent == pytest.approx(54.12) and load.percent <= 55
    assert not load.warn and load.warning is None
    shares = {item.name: item.percent for item in load.breakdown}
    assert shares == pytest.approx(
        {
            "Sync": 6.5,
            "TorqueCommand": 19.0,
            "FeedbackCompact": 27.0,
            "DriveStatus": 1.35,
            "DriveCounters": 0.27,
        }
    )
    assert sum(item.percent for item in load.breakdown) == pytest.approx(load.percent)
    summary = load.summary()
    assert "compact feedback" in summary and "FeedbackCompact" in summary and "54.12 %" in summary
    # without stuffing: 55 + 2 * 79 + 2 * 111 + 0.12 * 111
    assert bus_load(2, 1000, worst_case=False).bits_per_cycle == pytest.approx(55 + 158 + 222 + 0.12 * 111)


def test_two_joints_split_by_hand() -> None:
    # Sync 65, 2 x TorqueCommand 95, 2 x FeedbackLink (7) 125, 2 x FeedbackMotor (7) 125, status/20, counters
    load = bus_load(2, 1000, feedback_layout="split")
    assert load.bits_per_cycle == pytest.approx(65 + 2 * 95 + 4 * 125 + 0.1 * 135 + 0.02 * 135)
    assert load.percent == pytest.approx(77.12)
    assert load.warn and "exceeds 70 %" in load.warning
    assert {item.name: item.percent for item in load.breakdown}["FeedbackMotor"] == pytest.approx(25.0)
    # the earlier defaults (DriveStatus every 10th cycle) add 0.1 x 135 bit
    assert bus_load(2, 1000, feedback_layout="split", status_divider=10).percent == pytest.approx(78.47)


def test_two_joints_fd_meets_the_55_percent_goal() -> None:
    # 1 Mbit/s arbitration, 5 Mbit/s data: frame time = 34 us + data bits / 5 per us
    # data phase: ESI + DLC 5, 8n data, dynamic stuff (22 + 8n - 1) // 4 - 4, stuff count 4 + CRC 17 + 6 fixed
    expected_us = (
        34
        + (5 + 8 + 3 + 27) / 5  # Sync, 1 byte: dynamic data stuff 29 // 4 - 4 = 3
        + 2 * (34 + (5 + 32 + 9 + 27) / 5)  # TorqueCommand
        + 2 * (34 + 193 / 5)  # FeedbackFD
        + 0.12 * (34 + (5 + 64 + 17 + 27) / 5)
    )  # DriveStatus (2/20) + DriveCounters (2/100)
    load = bus_load(2, 1000, fd=True, data_bitrate=5_000_000)
    assert load.time_per_cycle_s * 1e6 == pytest.approx(expected_us)
    assert load.feedback_layout == "fd" and load.fd
    assert load.percent <= 55 and not load.warn and load.warning is None
    assert bus_load(2, 1000, feedback_layout="fd", data_bitrate=5_000_000) == load
    assert bus_load(2, 1000, fd=True, data_bitrate=2_000_000).percent <= 55


def test_rates_and_options_scale_the_load() -> None:
    base = bus_load(1, 1000, status_divider=0, counters_divider=0, include_sync=False)
    assert base.percent == pytest.approx((95 + 135) / 10)  # compact: 230 bit per ms -> 23.0 %
    assert bus_load(
        1, 1000, status_divider=0, counters_divider=0, include_sync=False, feedback_layout="split"
    ).percent == pytest.approx((95 + 2 * 125) / 10)
    assert bus_load(
        1, 500, status_divider=0, counters_divider=0, include_sync=False
    ).percent == pytest.approx(base.percent / 2)
    assert bus_load(
        1, 1000, bitrate=500_000, status_divider=0, counters_divider=0, include_sync=False
    ).percent == pytest.approx(2 * base.percent)
    assert bus_load(4, 1000).percent > bus_load(2, 1000).percent
    assert "FeedbackFD" in bus_load(2, 1000, fd=True, data_bitrate=5_000_000).summary()


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(n_joints=0),
        dict(n_joints=9),
        dict(rate_hz=0),
        dict(bitrate=0),
        dict(status_divider=-1),
        dict(feedback_layout="classic"),
        dict(fd=True, feedback_layout="compact"),
        dict(fd=False, feedback_layout="fd"),
    ],
)
def test_invalid_arguments(kwargs) -> None:
    arguments = dict(n_joints=2, rate_hz=1000) | kwargs
    with pytest.raises(ValueError, match="expected"):
        bus_load(**arguments)


def test_threshold_constant() -> None:
    assert busload.warn_threshold_percent == 70


def test_the_load_without_stuffing_is_the_same_frames_at_their_stuff_free_length() -> None:
    # Classic: 47 + 8n bits a frame (can-utils' canframelen.c, no stuffing), by hand for the
    # default: Sync 1 B, 2 commands 4 B, 2 compact feedback 8 B, status and counters (0.12 a cycle).
    load = bus_load(2, 1000)
    assert load.percent_without_stuffing == pytest.approx(0.1 * (55 + 2 * 79 + 2 * 111 + 0.12 * 111))
    assert load.percent_without_stuffing == pytest.approx(bus_load(2, 1000, worst_case=False).percent)
    fd = {"feedback_layout": "fd", "data_bitrate": 5_000_000}
    assert bus_load(2, 1000, **fd).percent_without_stuffing == pytest.approx(
        bus_load(2, 1000, worst_case=False, **fd).percent
    )
    assert "worst-case bit stuffing" in bus_load(2, 1000, feedback_layout="split").warning
