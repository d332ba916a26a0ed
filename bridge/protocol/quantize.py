"""Vectorised quantisation equal to encode -> decode, for the in-process runner.

Each function performs the same IEEE-754 operations, in the same order, as DriveCodec (round half to
even of ``value / scale``, then ``raw * scale``; motor values are multiplied by r before and divided by r
after), so in-process runs reproduce transported runs exactly. Values outside the wire range raise
OutOfRangeError and NaN/inf raise NonFiniteError, as the encoder would.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from . import layout as wire_layout
from .errors import NonFiniteError, OutOfRangeError
from .layout import FieldSpec


def _quantize(values: ArrayLike, field: FieldSpec, what: str) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    if not np.all(np.isfinite(array)):
        raise NonFiniteError(f"{what}: expected finite numbers, found {array[~np.isfinite(array)][:3]}")
    tolerance = field.scale * 1e-6
    bad = (array < field.minimum - tolerance) | (array > field.maximum + tolerance)
    if np.any(bad):
        raise OutOfRangeError(
            f"{what}: expected {field.minimum} <= value <= {field.maximum}, found {array[bad][:3]}"
        )
    return np.rint(array / field.scale) * field.scale


_FIELDS = {
    name: {field.signal: field for spec in specs for field in spec.fields}
    for name, specs in wire_layout.FEEDBACK_SPECS.items()
}
_TORQUE = wire_layout.TORQUE_COMMAND.fields[1]
_TORQUE_LIMIT = wire_layout.TORQUE_LIMIT_CONFIG.fields[0]


def quantize_torque(tau_nm: ArrayLike) -> np.ndarray:
    """Torque command as the drive decodes it (0.002 N·m steps)."""
    return _quantize(tau_nm, _TORQUE, "Torque")


def quantize_torque_limit(limit_nm: ArrayLike) -> np.ndarray:
    """Torque limit as TorqueLimitConfig/Ack/DriveStatus carry it (0.002 N·m steps, >= 0)."""
    return _quantize(limit_nm, _TORQUE_LIMIT, "TorqueLimit")


def quantize_feedback(
    q: ArrayLike,
    qd: ArrayLike,
    qm: ArrayLike,
    qmd: ArrayLike,
    gear_ratio: ArrayLike = 1.0,
    layout: str = "compact",
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Feedback (q, qd, qm, qmd) as the controller decodes it; ``gear_ratio`` r broadcasts (per joint).

    ``layout`` is the codec's feedback layout: "compact" (q 4e-6 rad, qd 2e-4 rad/s, r*qm 1e-3 rad,
    r*qmd 2e-2 rad/s) or "split"/"fd" (2e-6 rad, 5e-5 rad/s for both; the two are identical).
    """
    try:
        fields = _FIELDS[layout]
    except KeyError:
        raise ValueError(f"layout: expected one of {tuple(_FIELDS)}, found {layout!r}") from None
    ratio = np.asarray(gear_ratio, dtype=np.float64)
    qm_link = np.asarray(qm, dtype=np.float64) * ratio
    qmd_link = np.asarray(qmd, dtype=np.float64) * ratio
    return (
        _quantize(q, fields["LinkPosition"], "LinkPosition"),
        _quantize(qd, fields["LinkVelocity"], "LinkVelocity"),
        _quantize(qm_link, fields["MotorPositionLink"], "MotorPositionLink") / ratio,
        _quantize(qmd_link, fields["MotorVelocityLink"], "MotorVelocityLink") / ratio,
    )
