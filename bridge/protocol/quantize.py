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
from .native import wire_functions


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


class WireValues:
    """The per-cycle, scalar form of quantize_feedback / quantize_torque: what a value looks like after
    the codec's encode and decode, without building a frame (the in-process loop's hand-over).

    The same operations as the codec, so the same floats: ``round(v / scale) * scale`` (Python's
    round is half to even, as the encoder's), motor values times r before and divided by r after.
    A value the encoder would refuse (non-finite, out of range) returns None from
    :meth:`feedback`; the caller then encodes for real, which raises the encoder's own message.
    """

    def __init__(self, layout: str, gear_ratios: list[float], native: bool = True) -> None:
        try:
            fields = _FIELDS[layout]
        except KeyError:
            raise ValueError(f"layout: expected one of {tuple(_FIELDS)}, found {layout!r}") from None
        self.frames_per_feedback = len(wire_layout.FEEDBACK_SPECS[layout])
        self.gear_ratios = list(gear_ratios)
        # (scale, low, high) with the encoder's tolerance, for q, qd, r*qm, r*qmd
        self._limits = [
            (field.scale, field.minimum - field.scale * 1e-6, field.maximum + field.scale * 1e-6)
            for field in (
                fields["LinkPosition"],
                fields["LinkVelocity"],
                fields["MotorPositionLink"],
                fields["MotorVelocityLink"],
            )
        ]
        self._torque_scale = _TORQUE.scale
        self._limits_tuple = tuple(self._limits)
        compiled = wire_functions() if native else None
        self._compiled, self._compiled_torques = compiled if compiled is not None else (None, None)
        self.implementation = "native" if compiled is not None else "python"

    def feedback(self, values: list[float]) -> list[float] | None:
        """``values`` = (q, qd, qm, qmd) with n joints each, flat, as the controller decodes them."""
        if self._compiled is not None:
            return self._compiled(values, self.gear_ratios, self._limits_tuple)
        return self.feedback_python(values)

    def feedback_python(self, values: list[float]) -> list[float] | None:
        """:meth:`feedback` in Python (the compiled one does the same operations)."""
        n = len(self.gear_ratios)
        (s_q, lo_q, hi_q), (s_qd, lo_qd, hi_qd), (s_m, lo_m, hi_m), (s_md, lo_md, hi_md) = self._limits
        out = [0.0] * (4 * n)
        for i, ratio in enumerate(self.gear_ratios):
            q, qd = values[i], values[n + i]
            qm, qmd = values[2 * n + i] * ratio, values[3 * n + i] * ratio
            # NaN fails every comparison, inf the range: both go to the encoder
            inside = lo_q <= q <= hi_q and lo_qd <= qd <= hi_qd
            if not (inside and lo_m <= qm <= hi_m and lo_md <= qmd <= hi_md):
                return None
            out[i] = round(q / s_q) * s_q
            out[n + i] = round(qd / s_qd) * s_qd
            out[2 * n + i] = round(qm / s_m) * s_m / ratio
            out[3 * n + i] = round(qmd / s_md) * s_md / ratio
        return out

    def torques(self, torques_nm: list[float]) -> list[float]:
        """Torque commands (already clipped to the wire's range) as the drive decodes them."""
        if self._compiled_torques is not None:
            return self._compiled_torques(torques_nm, self._torque_scale)
        scale = self._torque_scale
        return [round(value / scale) * scale for value in torques_nm]
