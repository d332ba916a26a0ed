"""Vectorised quantisation equals encode -> decode bit for bit (in-process runs == transported runs)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.protocol import (
    DriveCodec,
    Feedback,
    NonFiniteError,
    OutOfRangeError,
    TorqueCommand,
    join_feedback,
    quantize_feedback,
    quantize_torque,
    quantize_torque_limit,
)

RATIOS = (1.0, 0.5, 0.1, 0.05, 0.01)
RATIO_BY_NODE = {1: 1.0, 2: 0.5, 3: 0.1, 4: 0.05, 5: 0.01, 6: 1.0, 7: 1.0, 8: 1.0}
CODEC = DriveCodec(gear_ratio=RATIO_BY_NODE)  # compact
CODEC_SPLIT = DriveCodec(gear_ratio=RATIO_BY_NODE, feedback_layout="split")
CODEC_FD = DriveCodec(gear_ratio=0.01, fd=True)
# (link-side limit of q and of qd) per layout, slightly inside the wire range
LIMITS = {"compact": ((4.19, 6.55), (4.09, 10.2)), "split": ((16.7, 26.2), (16.7, 26.2))}


def decode_feedback(codec: DriveCodec, feedback: Feedback) -> Feedback:
    decoded = [codec.decode(*frame) for frame in codec.encode(feedback)]
    return join_feedback(*decoded) if len(decoded) == 2 else decoded[0]


unit = st.floats(-0.999, 0.999)


@settings(max_examples=200, deadline=None)
@given(
    st.sampled_from(["compact", "split"]),
    st.lists(st.tuples(st.integers(0, 4), unit, unit, unit, unit), min_size=1, max_size=6),
)
def test_feedback_quantisation_is_bitwise_encode_decode(layout: str, rows) -> None:
    codec = CODEC if layout == "compact" else CODEC_SPLIT
    (q_limit, qd_limit), (qm_limit, qmd_limit) = LIMITS[layout]  # link side; motor link-referred
    ratio = np.array([RATIOS[i] for i, *_ in rows])
    q, qd = np.array([r[1] for r in rows]) * q_limit, np.array([r[2] for r in rows]) * qd_limit
    qm = np.array([r[3] for r in rows]) * qm_limit / ratio  # motor side: up to 100 * qm_limit for r = 0.01
    qmd = np.array([r[4] for r in rows]) * qmd_limit / ratio
    quantized = quantize_feedback(q, qd, qm, qmd, ratio, layout=layout)
    for j, (index, *_) in enumerate(rows):
        decoded = decode_feedback(codec, Feedback(index + 1, q[j], qd[j], qm[j], qmd[j], 0))
        assert (decoded.q_rad, decoded.qd_rad_s, decoded.qm_rad, decoded.qmd_rad_s) == tuple(
            float(a[j]) for a in quantized
        )


@settings(max_examples=100, deadline=None)
@given(st.floats(-16.7, 16.7), st.floats(-26.2, 26.2), st.floats(-1670, 1670), st.floats(-2620, 2620))
def test_fd_and_split_quantise_identically(q, qd, qm, qmd) -> None:
    feedback = Feedback(5, q, qd, qm, qmd, 1)
    assert decode_feedback(CODEC_FD, feedback) == decode_feedback(CODEC_SPLIT, feedback)
    split = quantize_feedback(q, qd, qm, qmd, 0.01, layout="split")
    assert tuple(map(float, quantize_feedback(q, qd, qm, qmd, 0.01, layout="fd"))) == tuple(map(float, split))


@given(st.lists(st.floats(-524.288, 524.286), min_size=1, max_size=8))
def test_torque_quantisation_is_bitwise_encode_decode(values) -> None:
    quantized = quantize_torque(values)
    for value, expected in zip(values, quantized, strict=True):
        assert (
            CODEC.decode(*CODEC.encode_torque_command(TorqueCommand(1, value, True, 0))).torque_nm == expected
        )
    assert np.all(np.abs(quantized - np.asarray(values)) <= 0.001 * (1 + 1e-9))


def test_resolution_and_half_even_rounding() -> None:
    # independent expectation: split/FD steps of 2e-6 rad / 5e-5 rad/s, compact steps of 4e-6 rad /
    # 2e-4 rad/s (link) and 1e-3 rad / 2e-2 rad/s (r * motor), 0.002 N·m; ties go to even
    assert quantize_torque(0.003)[()] == pytest.approx(0.004)  # 1.5 steps -> 2
    assert quantize_torque(0.001)[()] == 0.0  # 0.5 steps -> 0
    q, qd, qm, qmd = quantize_feedback(0.9e-6, 7.6e-5, 1.0, 0.0, 0.01, layout="split")
    assert q == 0.0 and qd == pytest.approx(1e-4) and qm == pytest.approx(1.0) and qmd == 0.0
    # compact; (k + 0.5) * step divides back to exactly k + 0.5 for these k
    q, qd, qm, qmd = quantize_feedback(1.5 * 4e-6, 1.5 * 2e-4, 2.5 * 1e-3, 0.5 * 0.02)
    assert (q, qd, qm, qmd) == pytest.approx((8e-6, 4e-4, 2e-3, 0.0), abs=1e-15)
    q, qd, qm, qmd = quantize_feedback(0.5 * 4e-6, 1.1e-4, 0.0151, 0.031, gear_ratio=0.5)
    assert q == 0.0 and qd == pytest.approx(2e-4)
    assert qm == pytest.approx(0.016) and qmd == pytest.approx(0.04)  # wire 0.00755 -> 0.008, 0.0155 -> 0.02
    assert quantize_torque_limit(50.0001)[()] == pytest.approx(50.0)


def test_rejects_like_the_encoder() -> None:
    with pytest.raises(NonFiniteError):
        quantize_torque([0.0, np.nan])
    with pytest.raises(OutOfRangeError, match="Torque"):
        quantize_torque(600.0)
    with pytest.raises(OutOfRangeError, match="MotorPositionLink"):
        quantize_feedback(0.0, 0.0, 2000.0, 0.0, 0.01, layout="split")  # 20 rad link-referred
    with pytest.raises(OutOfRangeError, match="MotorPositionLink"):
        quantize_feedback(0.0, 0.0, 420.0, 0.0, 0.01)  # 4.2 rad link-referred: beyond compact's 4.095 rad
    with pytest.raises(OutOfRangeError, match="LinkVelocity"):
        quantize_feedback(0.0, 7.0, 0.0, 0.0)
    assert quantize_feedback(0.0, 7.0, 0.0, 0.0, layout="split")[1] == pytest.approx(7.0)
    with pytest.raises(NonFiniteError):
        quantize_feedback(0.0, 0.0, 0.0, np.inf)
    with pytest.raises(ValueError, match="layout: expected one of"):
        quantize_feedback(0.0, 0.0, 0.0, 0.0, layout="classic")
    with pytest.raises(OutOfRangeError, match="TorqueLimit"):
        quantize_torque_limit(-1.0)
