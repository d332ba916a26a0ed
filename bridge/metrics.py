"""Tracking metrics of a run, computed from its timeseries on the simulation time base.

The definitions are the public ones of ``summary.json`` and ``metrics.json`` (docs/results.md):
the tracking error is the true error e = q − q_d (not the compensated error v₁ the paper's theorem
bounds), windows are half-open in simulation time, and "saturated" means the drive clamped the
command of at least one joint in that control step.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

SETTLE_TIME_S = 5.0
TRANSIENT_TIME_S = 1.0


def _rms(values: np.ndarray) -> list[float]:
    if values.shape[0] == 0:
        return [math.nan] * values.shape[1]
    return np.sqrt(np.mean(values**2, axis=0)).tolist()


def _max_abs(values: np.ndarray) -> list[float]:
    if values.shape[0] == 0:
        return [math.nan] * values.shape[1]
    return np.max(np.abs(values), axis=0).tolist()


def tracking_metrics(
    t: np.ndarray,
    q: np.ndarray,
    q_d: np.ndarray,
    tau_cmd: np.ndarray,
    saturated: np.ndarray,
    settle_time_s: float = SETTLE_TIME_S,
    transient_time_s: float = TRANSIENT_TIME_S,
) -> dict[str, Any]:
    """Per-joint tracking figures: arrays are (n_steps,) for t and (n_steps, n_joint) otherwise."""
    t = np.asarray(t, dtype=float)
    error = np.asarray(q, dtype=float) - np.asarray(q_d, dtype=float)
    tau_cmd = np.asarray(tau_cmd, dtype=float)
    early = t < settle_time_s
    late = ~early
    after_transient = t >= transient_time_s
    any_saturated = np.any(np.asarray(saturated, dtype=bool), axis=1) if len(t) else np.zeros(0, bool)
    return {
        "rms_error_rad": _rms(error[late]),
        "max_error_after_5s_rad": _max_abs(error[late]),
        "rms_error_0_5s_rad": _rms(error[early]),
        "max_error_0_5s_rad": _max_abs(error[early]),
        "max_abs_torque_after_1s_nm": _max_abs(tau_cmd[after_transient]),
        "saturated_fraction": float(np.mean(any_saturated)) if len(t) else math.nan,
        "finite": bool(np.all(np.isfinite(error))),
        "duration_s": float(t[-1] - t[0]) if len(t) else 0.0,
        "steps": len(t),
    }
