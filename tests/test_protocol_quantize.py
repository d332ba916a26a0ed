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
CODEC = DriveCodec(gear_ratio={1: 1.0, 2: 0.5, 3: 0.1, 4: 0.05, 5: 0.01, 6: 1.0, 7: 1.0, 8: 1.0})
CODEC_FD = DriveCodec(gear_ratio=0.01, fd=True)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(0, 4),
            st.floats(-16.7, 16.7),
            st.floats(-26.2, 26.2),
            st.floats(-0.99, 0.99),
            st.floats(-0.99, 0.99),
        ),
        min_size=1,
        max_size=6,
    )
)
def test_feedback_quantisation_is_bitwise_encode_decode(rows) -> None:
    ratio = np.array([RATIOS[i] for i, *_ in rows])
    q, qd = np.array([r[1] for r in rows]), np.array([r[2] for r in rows])
    qm = np.array([r[3] for r in rows]) * 16.7 / ratio  # motor side: up to 1670 rad for r = 0.01
    qmd = np.array([r[4] for r in rows]) * 26.2 / ratio
    quantized = quantize_feedback(q, qd, qm, qmd, ratio)
    for j, (index, *_) in enumerate(rows):
        node = index + 1
        link, motor = (CODEC.decode(*f) for f in CODEC.encode(Feedback(node, q[j], qd[j], qm[j], qmd[j], 0)))
        decoded = join_feedback(link, motor)
        assert (decoded.q_rad, decoded.qd_rad_s, decoded.qm_rad, decoded.qmd_rad_s) == tuple(
            float(a[j]) for a in quantized
        )


@settings(max_examples=100, deadline=None)
@given(st.floats(-16.7, 16.7), st.floats(-26.2, 26.2), st.floats(-1670, 1670), st.floats(-2620, 2620))
def test_fd_and_classic_quantise_identically(q, qd, qm, qmd) -> None:
    (fd_frame,) = CODEC_FD.encode(Feedback(5, q, qd, qm, qmd, 1))
    link, motor = (CODEC.decode(*f) for f in CODEC.encode(Feedback(5, q, qd, qm, qmd, 1)))
    assert CODEC_FD.decode(*fd_frame) == join_feedback(link, motor)


@given(st.lists(st.floats(-524.288, 524.286), min_size=1, max_size=8))
def test_torque_quantisation_is_bitwise_encode_decode(values) -> None:
    quantized = quantize_torque(values)
    for value, expected in zip(values, quantized, strict=True):
        assert (
            CODEC.decode(*CODEC.encode_torque_command(TorqueCommand(1, value, True, 0))).torque_nm == expected
        )
    assert np.all(np.abs(quantized - np.asarray(values)) <= 0.001 * (1 + 1e-9))


def test_resolution_and_half_even_rounding() -> None:
    # independent expectation: steps of 2e-6 rad / 5e-5 rad/s / 0.002 N·m, ties to even
    assert quantize_torque(0.003)[()] == pytest.approx(0.004)  # 1.5 steps -> 2
    assert quantize_torque(0.001)[()] == 0.0  # 0.5 steps -> 0
    q, qd, qm, qmd = quantize_feedback(0.9e-6, 7.6e-5, 1.0, 0.0, 0.01)
    assert q == 0.0 and qd == pytest.approx(1e-4) and qm == pytest.approx(1.0) and qmd == 0.0
    assert quantize_torque_limit(50.0001)[()] == pytest.approx(50.0)


def test_rejects_like_the_encoder() -> None:
    with pytest.raises(NonFiniteError):
        quantize_torque([0.0, np.nan])
    with pytest.raises(OutOfRangeError, match="Torque"):
        quantize_torque(600.0)
    with pytest.raises(OutOfRangeError, match="MotorPositionLink"):
        quantize_feedback(0.0, 0.0, 2000.0, 0.0, 0.01)  # 20 rad link-referred
    with pytest.raises(OutOfRangeError, match="TorqueLimit"):
        quantize_torque_limit(-1.0)
