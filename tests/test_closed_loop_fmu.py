"""Acceptance checks of paper-math §6.4 through the REAL plant FMU (fmpy) and bridge.cycle.loop.

Plant: scenarios/paper.toml (the normalised preset, D⁻¹rK = I, gravity 10 cos q), the paper's gains,
reference and disturbances, controller at 1 ms. Runs are 8 s (the checks concern 5 s onwards);
the bounds are the notes' acceptance values, not numbers produced by this code.
"""

from __future__ import annotations

import numpy as np
import pytest

from bridge.cycle.loop import LoopResult, run_closed_loop
from bridge.scenario import SCENARIO_DIR, load_scenario

DURATION_S = 8.0
SETTLE_S = 5.0
MAX_ERROR_RAD = 0.05  # paper-math §6.4: max|e| ≤ ~0.05 rad after 5 s
TORQUE_LIMIT_NM = 50.0
# ‖Θ̂‖ bound: the notes see peaks of ≈ 90–100 (BSS) during the initial saturation, O(1–15) later.
THETA_NORM_BOUND = 200.0
# Quantization: the wire's resolutions (docs/protocol.md) are ≤ 1e-4 rad / 1e-3 N·m; the loop's
# sensitivity to them must stay 100x below the 0.05 rad tracking band (measured: 4e-5 rad over 20 s).
QUANTIZE_MAX_DIFF_RAD = 5e-4


def _scenario(approximator: str):
    return load_scenario(SCENARIO_DIR / "paper.toml").with_overrides(
        **{"timing.duration_s": DURATION_S, "controller.approximator": approximator}
    )


@pytest.fixture(scope="module", params=["bss", "fuzzy"])
def exact_run(request: pytest.FixtureRequest) -> tuple[str, LoopResult]:
    return request.param, run_closed_loop(_scenario(request.param), quantize=False, record_theta=True)


def _late(result: LoopResult) -> np.ndarray:
    return result.drive_record.column("t") >= SETTLE_S


@pytest.mark.slow
def test_tracking_error_after_5s(exact_run: tuple[str, LoopResult]) -> None:
    name, result = exact_run
    # Recompute e = q − q_d from the plant's own q and the analytic reference, independent of the
    # controller's diagnostics and of bridge.results.metrics.
    t = result.drive_record.column("t")
    q = result.drive_record.columns_matching("q")
    q_d = np.column_stack(
        [0.8 * np.sin(0.8 * t) + 0.3 * np.cos(0.4 * t), 0.6 * np.cos(0.6 * t) + 0.2 * np.sin(0.3 * t)]
    )
    error = q - q_d
    assert np.all(np.isfinite(error))
    late_max = np.max(np.abs(error[t >= SETTLE_S]), axis=0)
    assert np.all(late_max <= MAX_ERROR_RAD), f"{name}: max|e| after 5 s = {late_max}"
    # The runner's metric agrees with the independent computation.
    assert np.allclose(result.tracking()["max_error_after_5s_rad"], late_max, rtol=0, atol=1e-12)


def test_torque_within_limit_after_transient(exact_run: tuple[str, LoopResult]) -> None:
    name, result = exact_run
    tau_cmd = result.drive_record.columns_matching("tau_cmd")[_late(result)]
    saturated = result.drive_record.columns_matching("saturated")[_late(result)]
    assert np.max(np.abs(tau_cmd)) < TORQUE_LIMIT_NM, f"{name}: |u| after 5 s up to {np.max(np.abs(tau_cmd))}"
    assert not saturated.any()
    # The drive really applied the command unclamped once below the limit.
    applied = result.drive_record.columns_matching("tau_applied")[_late(result)]
    assert np.array_equal(applied, tau_cmd)


def test_adaptive_weights_bounded(exact_run: tuple[str, LoopResult]) -> None:
    name, result = exact_run
    theta1 = np.stack(result.theta1)
    theta2 = np.stack(result.theta2)
    weights = 8 if name == "bss" else 49
    assert theta1.shape == theta2.shape == (round(DURATION_S / 1e-3), 2, weights)
    assert np.all(np.isfinite(theta1)) and np.all(np.isfinite(theta2))
    norms1 = np.linalg.norm(theta1, axis=2)
    norms2 = np.linalg.norm(theta2, axis=2)
    assert norms1.max() < THETA_NORM_BOUND and norms2.max() < THETA_NORM_BOUND
    # The recorded norm columns are the norms of the recorded weights.
    assert np.allclose(result.controller_record.columns_matching("theta1_norm"), norms1, rtol=1e-12, atol=0)
    # The weights do adapt (not stuck at Θ̂(0) = 0).
    assert norms1[-1].min() > 0.1 and norms2.max() > 1.0


@pytest.mark.slow
def test_bss_and_fuzzy_differ_but_little() -> None:
    """Identical gains, only Φ swapped: both track; the difference is small (paper-math §6.4)."""
    errors = {}
    for name in ("bss", "fuzzy"):
        result = run_closed_loop(_scenario(name), quantize=False)
        late = result.drive_record.column("t") >= SETTLE_S
        errors[name] = result.controller_record.columns_matching("e")[late]
    difference = np.max(np.abs(errors["bss"] - errors["fuzzy"]))
    assert 1e-6 < difference < MAX_ERROR_RAD


@pytest.mark.slow
def test_quantize_changes_tracking_only_slightly() -> None:
    scenario = _scenario("bss")
    exact = run_closed_loop(scenario, quantize=False)
    wire = run_closed_loop(scenario, quantize=True)
    q_exact = exact.drive_record.columns_matching("q")
    q_wire = wire.drive_record.columns_matching("q")
    assert q_exact.shape == q_wire.shape
    difference = np.max(np.abs(q_exact - q_wire))
    assert 0.0 < difference < QUANTIZE_MAX_DIFF_RAD, difference
    late_wire = wire.tracking()["max_error_after_5s_rad"]
    assert max(late_wire) <= MAX_ERROR_RAD


@pytest.mark.slow
def test_two_runs_bit_identical() -> None:
    scenario = _scenario("bss").with_overrides(**{"timing.duration_s": 3.0})
    first = run_closed_loop(scenario, quantize=True, record_theta=True)
    second = run_closed_loop(scenario, quantize=True, record_theta=True)
    drive_columns = [c for c in first.drive_record.columns if c != "wall_s"]
    for column in drive_columns:
        assert np.array_equal(first.drive_record.column(column), second.drive_record.column(column)), column
    ctrl_columns = [c for c in first.controller_record.columns if c != "wall_s"]
    for column in ctrl_columns:
        assert np.array_equal(
            first.controller_record.column(column), second.controller_record.column(column), equal_nan=True
        ), column
    assert np.array_equal(np.stack(first.theta2), np.stack(second.theta2))
