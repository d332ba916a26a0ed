"""Figures of a run: tracking metrics on the simulation time base, and the one percentile definition.

The definitions are the public ones of ``summary.json`` and ``metrics.json`` (docs/results.md):
the tracking error is the true error e = q − q_d (not the compensated error v₁ the paper's theorem
bounds), windows are half-open in simulation time, and "saturated" means the drive clamped the
command of at least one joint in that control step.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from bridge.results.records import ColumnRecorder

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


def percentile(values: list[float] | np.ndarray, p: float) -> float:
    """The nearest-rank p-th percentile: the smallest sample with at least p % of samples at or below it.

    Always a value that was observed (a p99 latency is a latency some frame had), the definition of
    every percentile this project reports (docs/results.md). ``values`` must not be empty.
    """
    ordered = np.sort(np.asarray(values, dtype=float))
    rank = max(1, math.ceil(p / 100.0 * len(ordered)))
    return float(ordered[rank - 1])


def percentiles(values: list[float] | np.ndarray) -> dict[str, float | int | None]:
    """p50, p99 (nearest rank), max and count of ``values``; None figures when there are none."""
    if len(values) == 0:
        return {"p50": None, "p99": None, "max": None, "count": 0}
    return {
        "p50": percentile(values, 50),
        "p99": percentile(values, 99),
        "max": float(np.max(values)),
        "count": len(values),
    }


def join_on_cycle(
    drive_record: ColumnRecorder, controller_record: ColumnRecorder
) -> tuple[np.ndarray, np.ndarray]:
    """Row indices of the cycles k both hosts recorded: (drive rows, controller rows), in k order."""
    k_drive = drive_record.column("k").astype(int)
    k_ctrl = controller_record.column("k").astype(int)
    _common, i_drive, i_ctrl = np.intersect1d(k_drive, k_ctrl, return_indices=True)
    return i_drive, i_ctrl


def merged_tracking(drive_record: ColumnRecorder, controller_record: ColumnRecorder) -> dict[str, Any]:
    """Tracking figures from the drive's plant record and the controller's reference, joined on k."""
    i_drive, i_ctrl = join_on_cycle(drive_record, controller_record)
    q = drive_record.columns_matching("q")[i_drive]
    q_d = controller_record.columns_matching("q_d")[i_ctrl]
    tau = drive_record.columns_matching("tau_cmd")[i_drive]
    tau = np.where(np.isnan(tau), 0.0, tau)
    saturated = drive_record.columns_matching("saturated")[i_drive] > 0.5
    t = drive_record.column("t")[i_drive]
    return tracking_metrics(t, q, q_d, tau, saturated)
