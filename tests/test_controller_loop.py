"""Closed-loop checks of the controller against an independent plant integration written here.

The plant is the decoupled normalised plant of paper-math.md §3.3 (D = J = 1, r = 0.1, K = 10, gravity
10 cos q, B = 1, friction 0.5 qdot), integrated with a hand-written RK4 in this file; disturbances d1, d2
of the paper are added at acceleration level. Nothing here is mocked.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import scipy.linalg

from controller import (
    ControllerInputError,
    ControllerParams,
    Measurement,
    get_reference,
    make_controller,
)

R_GEAR, K_SPRING = 0.1, 10.0
TORQUE_LIMIT = 50.0


def plant_rhs(t: float, x: list[float], tau: list[float], disturbed: bool = True) -> list[float]:
    """x = (q1, q2, qd1, qd2, qm1, qm2, qmd1, qmd2); eqs. (1), (2) with the §3.3 parameters."""
    d1 = 0.5 * math.sin(2 * t) if disturbed else 0.0
    d2 = 0.4 * math.cos(1.5 * t) if disturbed else 0.0
    out = [0.0] * 8
    for i in range(2):
        q, qd, qm, qmd = x[i], x[2 + i], x[4 + i], x[6 + i]
        out[i] = qd
        out[2 + i] = R_GEAR * K_SPRING * qm - K_SPRING * q - 10.0 * math.cos(q) - 0.5 * qd + d1
        out[4 + i] = qmd
        out[6 + i] = tau[i] - qmd - R_GEAR * K_SPRING * (R_GEAR * qm - q) + d2
    return out


def rk4(rhs, t, x, tau, h):
    k1 = rhs(t, x, tau)
    k2 = rhs(t + h / 2, [a + h / 2 * b for a, b in zip(x, k1, strict=True)], tau)
    k3 = rhs(t + h / 2, [a + h / 2 * b for a, b in zip(x, k2, strict=True)], tau)
    k4 = rhs(t + h, [a + h * b for a, b in zip(x, k3, strict=True)], tau)
    return [a + h / 6 * (b + 2 * c + 2 * d + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4, strict=True)]


def measurement(x: list[float]) -> Measurement:
    return Measurement(np.array(x[0:2]), np.array(x[2:4]), np.array(x[4:6]), np.array(x[6:8]))


def initial_state() -> list[float]:
    """On the reference with matching velocity, q_m at static equilibrium rK q_m = K q + G(q)."""
    ref = get_reference("paper_q_d")
    q0, qd0 = ref.value(0.0), ref.first(0.0)
    qm0 = (K_SPRING * q0 + 10.0 * np.cos(q0)) / (R_GEAR * K_SPRING)
    qmd0 = (K_SPRING - 10.0 * np.sin(q0)) * qd0 / (R_GEAR * K_SPRING)
    return [*q0, *qd0, *qm0, *qmd0]


def run_loop(params: ControllerParams, t_end: float, dt: float = 1e-3, substeps: int = 4):
    controller = make_controller(params)
    x = initial_state()
    steps = round(t_end / dt)
    e, u_log, theta = np.zeros((steps, 2)), np.zeros((steps, 2)), np.zeros((steps, 2, 2))
    for k in range(steps):
        t = k * dt
        u = controller.step(t, measurement(x), dt)
        tau = np.clip(u, -TORQUE_LIMIT, TORQUE_LIMIT).tolist()
        for j in range(substeps):
            x = rk4(plant_rhs, t + j * dt / substeps, x, tau, dt / substeps)
        diag = controller.diagnostics
        e[k], u_log[k] = diag.e, u
        theta[k, 0], theta[k, 1] = diag.theta1_norm, diag.theta2_norm
    return e, u_log, theta


@pytest.mark.parametrize("approximator", ["bss", "fuzzy"])
@pytest.mark.slow
def test_tracking_on_normalised_plant_meets_acceptance(approximator):
    """paper-math.md §6.4: max|e| <= 0.05 rad after 5 s, |u| < 50 after the transient, bounded Theta."""
    e, u, theta = run_loop(ControllerParams(approximator=approximator), t_end=15.0)
    after_5s = slice(5000, None)
    assert np.abs(e[after_5s]).max() <= 0.05
    assert np.abs(u[after_5s]).max() < TORQUE_LIMIT
    assert np.isfinite(theta).all()
    assert theta.max() < 500.0  # the notes saw peaks of ~100 during the initial saturation
    assert theta[-1].max() < 30.0  # and a decay to O(1-10) afterwards


def _probe_derivative(params: ControllerParams, t_probe: float = 0.4, dt: float = 1e-3):
    """Run the loop to t_probe, then estimate dv/dt there by Richardson-extrapolated forward differences.

    Returns (dv/dt estimate, diagnostics at t_probe, plant xdot at t_probe, applied torque).
    """
    controller = make_controller(params)
    x = initial_state()
    limit = params.torque_limit_nm
    steps = round(t_probe / dt)
    for k in range(steps):
        u = controller.step(k * dt, measurement(x), dt)
        tau = np.clip(u, -limit, limit).tolist()
        for j in range(4):
            x = rk4(plant_rhs, k * dt + j * dt / 4, x, tau, dt / 4)
    t0 = steps * dt

    def v_after(h: float):
        clone = copy.deepcopy(controller)
        u0 = clone.step(t0, measurement(x), h)
        diag0 = clone.diagnostics
        tau0 = np.clip(u0, -limit, limit).tolist()
        x_h = x
        for j in range(8):
            x_h = rk4(plant_rhs, t0 + j * h / 8, x_h, tau0, h / 8)
        clone.step(t0 + h, measurement(x_h), h)
        return diag0, tau0, clone.diagnostics.v

    h = 2e-6
    diag0, tau0, v_h = v_after(h)
    _, _, v_h2 = v_after(h / 2)
    d_h = (v_h - diag0.v) / h
    d_h2 = (v_h2 - diag0.v) / (h / 2)
    return 2 * d_h2 - d_h, diag0, np.array(plant_rhs(t0, x, tau0)), np.array(tau0)


@pytest.mark.parametrize("step4", ["fix_a", "fix_b"])
def test_closed_loop_identities_hold(step4):
    """dv/dt from the full loop equals the reduced forms -k1 v1 + v2, ... (paper-math.md §2.1).

    A lowered torque limit makes the auxiliary system active so the lambda terms are exercised.
    """
    params = ControllerParams(step4=step4, torque_limit_nm=20.0)
    vdot, diag, xdot, tau = _probe_derivative(params)
    assert np.abs(diag.lambda_aux).max() > 1e-3  # saturation really happened
    assert np.abs(diag.z).max() > 1e-4
    k1, k2, k3, k4 = 15.0, 20.0, 18.0, 22.0
    v1, v2, v3, v4 = diag.v.T
    x3 = _last_x3(diag)
    f1 = xdot[2:4] - x3  # f1 = x2' - x3 (unit-gain form (4))
    f2 = xdot[6:8] - tau  # f2 = x4' - sat(u)
    reduced = np.stack(
        [
            -k1 * v1 + v2,
            (f1 - diag.f1_hat) + v3 - v1 - k2 * v2,
            -k3 * v3 + v4 - v2,
            (f2 - diag.f2_hat) - k4 * v4 - v3,
        ],
        axis=1,
    )
    scale = np.abs(reduced).max()
    np.testing.assert_allclose(vdot, reduced, atol=1e-6 * max(scale, 1.0))


def _last_x3(diag) -> np.ndarray:
    # x3 = q_m = omega3 + x3c + lambda3
    return diag.omega[:, 2] + diag.x_c[:, 1] + diag.lambda_aux[:, 2]


def test_printed_step4_leaves_the_z3_residual():
    """With (40)+(42) as printed, dv4/dt = ... - v3 + z3 (paper-math.md §2 item 10): the test can fail."""
    params = ControllerParams(step4="printed", torque_limit_nm=20.0)
    vdot, diag, xdot, tau = _probe_derivative(params)
    v3, v4 = diag.v[:, 2], diag.v[:, 3]
    f2 = xdot[6:8] - tau
    fix_a_form = (f2 - diag.f2_hat) - 22.0 * v4 - v3
    residual = vdot[:, 3] - fix_a_form
    assert np.abs(diag.z[:, 2]).max() > 1e-4
    np.testing.assert_allclose(residual, diag.z[:, 2], atol=1e-6 * max(np.abs(vdot).max(), 1.0))


def test_closed_loop_identities_with_nominal_input_gain_scaling():
    """Scaled design: dv2 = f1' - f1hat + G0 v3 - v1 - k2 v2, dv3 = -k3 v3 + v4 - G0^T v2."""
    g0 = np.array([[1.2, 0.3], [0.1, 0.8]])
    j0 = np.array([0.5, 2.0])
    params = ControllerParams(
        torque_limit_nm=20.0,
        input_gain_scaling="nominal",
        nominal_link_input_gain=g0.tolist(),
        nominal_motor_inertia=j0.tolist(),
    )
    vdot, diag, xdot, tau = _probe_derivative(params, t_probe=0.2)
    v1, v2, v3, v4 = diag.v.T
    f1 = xdot[2:4] - g0 @ _last_x3(diag)
    f2 = xdot[6:8] - tau / j0
    reduced = np.stack(
        [
            -15.0 * v1 + v2,
            (f1 - diag.f1_hat) + g0 @ v3 - v1 - 20.0 * v2,
            -18.0 * v3 + v4 - g0.T @ v2,
            (f2 - diag.f2_hat) - 22.0 * v4 - v3,
        ],
        axis=1,
    )
    np.testing.assert_allclose(vdot, reduced, atol=1e-6 * max(np.abs(reduced).max(), 1.0))


def _chain_loop_error(dt: float, t_end: float) -> float:
    """Adaptation off, integrator-chain plant (f1 = f2 = 0), no saturation: v(t) = expm(A_v t) v(0)."""
    params = ControllerParams(adaptation={"enabled": False}, torque_limit_nm=1e9)
    controller = make_controller(params)
    # Exact ZOH discretisation of x1' = x2, x2' = x3, x3' = x4, x4' = u (per joint).
    chain = np.zeros((5, 5))
    chain[0, 1] = chain[1, 2] = chain[2, 3] = chain[3, 4] = 1.0
    step_matrix = scipy.linalg.expm(chain * dt)
    ref = get_reference("paper_q_d")
    x = np.zeros((2, 4))
    x[:, 0] = ref.value(0.0) + np.array([0.05, -0.04])
    x[:, 1] = ref.first(0.0)
    a_v = np.array([[-15.0, 1, 0, 0], [-1, -20.0, 1, 0], [0, -1, -18.0, 1], [0, 0, -1, -22.0]])
    v_step = scipy.linalg.expm(a_v * dt)  # expected v(t_k) = expm(A_v t_k) v(0), propagated step by step
    v0 = expected = None
    worst = 0.0
    for k in range(round(t_end / dt)):
        t = k * dt
        u = controller.step(t, Measurement(x[:, 0], x[:, 1], x[:, 2], x[:, 3]), dt)
        v = controller.diagnostics.v
        if v0 is None:
            v0 = v.copy()
            expected = v0.T
            assert np.abs(v0).max() > 0.01
        else:
            expected = v_step @ expected
        worst = max(worst, float(np.abs(v - expected.T).max() / np.abs(v0).max()))
        augmented = np.hstack([x, u[:, None]])
        x = (step_matrix @ augmented.T).T[:, :4]
    return worst


@pytest.mark.slow
def test_without_adaptation_the_loop_is_the_linear_backstepping_loop():
    """The sampled loop converges to the continuous linear v-dynamics at first order in dt."""
    coarse = _chain_loop_error(2e-5, 0.1)
    fine = _chain_loop_error(1e-5, 0.1)
    assert fine < 2e-3
    assert 1.6 < coarse / fine < 2.4


def test_step_is_deterministic_and_reset_restores_initial_behaviour():
    params = ControllerParams()
    a, b = make_controller(params), make_controller(params)
    x = initial_state()
    outputs_a = [a.step(k * 1e-3, measurement(x), 1e-3) for k in range(50)]
    outputs_b = [b.step(k * 1e-3, measurement(x), 1e-3) for k in range(50)]
    for ua, ub in zip(outputs_a, outputs_b, strict=True):
        assert ua.tobytes() == ub.tobytes()
    a.reset()
    again = [a.step(k * 1e-3, measurement(x), 1e-3) for k in range(50)]
    assert all(u1.tobytes() == u2.tobytes() for u1, u2 in zip(outputs_a, again, strict=True))


def test_first_step_initialises_filters_at_their_inputs():
    controller = make_controller(ControllerParams())
    controller.step(0.0, measurement(initial_state()), 1e-3)
    diag = controller.diagnostics
    np.testing.assert_array_equal(diag.x_c, diag.x_d)
    np.testing.assert_array_equal(diag.z, 0.0)
    np.testing.assert_array_equal(diag.lambda_aux, 0.0)
    # with x_c = x_d, omega_1 = e and x2d = -k1 e + qd_ref
    np.testing.assert_allclose(diag.omega[:, 0], diag.e)
    np.testing.assert_allclose(diag.x_d[:, 0], -15.0 * diag.e + diag.q_d_dot)


def test_tau_applied_drives_the_auxiliary_system():
    """sat(u) comes from the drive's reported torque when given, else from the configured clamp."""
    params = ControllerParams(torque_limit_nm=1e6)  # the controller's own clamp never acts
    x = initial_state()
    reported, clamped = make_controller(params), make_controller(params)
    u = reported.step(0.0, measurement(x), 1e-3)
    clamped.step(0.0, measurement(x), 1e-3)
    applied = np.clip(u, -50.0, 50.0)
    m_reported = Measurement(*(np.array(x[i : i + 2]) for i in (0, 2, 4, 6)), tau_applied=applied)
    reported.step(1e-3, m_reported, 1e-3)
    clamped.step(1e-3, measurement(x), 1e-3)
    assert np.abs(clamped.diagnostics.lambda_aux).max() == 0.0
    lam4 = reported.diagnostics.lambda_aux[:, 3]
    # lambda4' = (sat(u) - u) - p4 lambda4 from 0 over h: lambda4(h) = (1 - e^{-p4 h}) / p4 * (sat(u) - u)
    np.testing.assert_allclose(lam4, (1 - math.exp(-8.0 * 1e-3)) / 8.0 * (applied - u), rtol=1e-12)


def test_parameter_counts():
    assert make_controller(ControllerParams()).adaptive_parameter_count == 32
    assert make_controller(ControllerParams(approximator="fuzzy")).adaptive_parameter_count == 196
    assert make_controller(ControllerParams(approximator="fuzzy")).weights_per_approximator == 49
    assert make_controller(ControllerParams(bss={"n_deg": 3, "p_shift": 1})).weights_per_approximator == 5


def test_adaptation_off_keeps_weights_fixed():
    controller = make_controller(ControllerParams(adaptation={"enabled": False, "theta1_init": 0.5}))
    x = initial_state()
    for k in range(20):
        controller.step(k * 1e-3, measurement(x), 1e-3)
    np.testing.assert_array_equal(controller.diagnostics.theta1, 0.5)
    np.testing.assert_array_equal(controller.diagnostics.theta2, 0.0)


def test_identity_scaling_equals_unscaled_design():
    plain = make_controller(ControllerParams())
    scaled = make_controller(
        ControllerParams(
            input_gain_scaling="nominal", nominal_link_input_gain=[1.0, 1.0], nominal_motor_inertia=[1.0, 1.0]
        )
    )
    x = initial_state()
    for k in range(100):
        m = measurement(x)
        np.testing.assert_allclose(plain.step(k * 1e-3, m, 1e-3), scaled.step(k * 1e-3, m, 1e-3), rtol=1e-12)
        x = rk4(plant_rhs, k * 1e-3, x, [0.0, 0.0], 1e-3)


@pytest.mark.parametrize(
    ("t", "dt", "q", "fragment"),
    [
        (0.0, 0.0, [0.1, 0.2], "dt must be"),
        (0.0, -1e-3, [0.1, 0.2], "dt must be"),
        (0.0, float("nan"), [0.1, 0.2], "dt must be"),
        (float("inf"), 1e-3, [0.1, 0.2], "t must be"),
        (0.0, 1e-3, [float("nan"), 0.2], "measurement.q must be finite"),
        (0.0, 1e-3, [0.1, float("inf")], "measurement.q must be finite"),
        (0.0, 1e-3, [0.1, 0.2, 0.3], r"shape \(2,\)"),
        (0.0, 1e-3, 0.1, "measurement.q must be"),
    ],
)
def test_invalid_step_inputs_rejected(t, dt, q, fragment):
    controller = make_controller(ControllerParams())
    m = Measurement(np.array(q), np.zeros(2), np.zeros(2), np.zeros(2))
    with pytest.raises(ControllerInputError, match=fragment):
        controller.step(t, m, dt)
    assert isinstance(ControllerInputError("x"), ValueError)


def test_nan_tau_applied_rejected():
    controller = make_controller(ControllerParams())
    x = initial_state()
    controller.step(0.0, measurement(x), 1e-3)
    bad = Measurement(*(np.array(x[i : i + 2]) for i in (0, 2, 4, 6)), tau_applied=np.array([np.nan, 0.0]))
    with pytest.raises(ControllerInputError, match="tau_applied"):
        controller.step(1e-3, bad, 1e-3)


@pytest.mark.parametrize("approximator", ["bss", "fuzzy"])
def test_estimates_are_weights_times_documented_regressor(approximator):
    """f_hat = Theta^T Phi with Phi from the public basis functions (phillips_basis / FuzzyBasis)."""
    from controller import FuzzyBasis, phillips_basis

    params = ControllerParams(approximator=approximator)
    controller = make_controller(params)
    x = initial_state()
    for k in range(30):
        u = controller.step(k * 1e-3, measurement(x), 1e-3)
        x = rk4(plant_rhs, k * 1e-3, x, np.clip(u, -50, 50).tolist(), 1e-3)
    diag = controller.diagnostics
    if approximator == "bss":
        phi1 = phi2 = phillips_basis(7, 0.95, np.clip((diag.q_d + 1.2) / 2.4, 0, 1))
    else:
        fz = params.fuzzy
        # x was advanced after the last step; reconstruct the measurement that step saw
        q, qd, qm, qmd = _measured_at_last_step(diag)
        phi1 = FuzzyBasis(fz.link_position.centres, fz.link_velocity.centres, 0.5, 0.5).evaluate(q, qd)
        phi2 = FuzzyBasis(fz.motor_position.centres, fz.motor_velocity.centres, 34.0 / 6, 16.0 / 6).evaluate(
            qm, qmd
        )
    assert np.abs(diag.theta1).max() > 1e-3
    np.testing.assert_allclose(diag.f1_hat, (diag.theta1 * phi1).sum(axis=1), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(diag.f2_hat, (diag.theta2 * phi2).sum(axis=1), rtol=1e-12, atol=1e-14)


def _measured_at_last_step(diag):
    # x_j = omega_j + x_jc + lambda_j (j >= 2), x_1 = e + q_d
    q = diag.e + diag.q_d
    qd = diag.omega[:, 1] + diag.x_c[:, 0] + diag.lambda_aux[:, 1]
    qm = diag.omega[:, 2] + diag.x_c[:, 1] + diag.lambda_aux[:, 2]
    qmd = diag.omega[:, 3] + diag.x_c[:, 2] + diag.lambda_aux[:, 3]
    return q, qd, qm, qmd


@pytest.mark.parametrize("approximator", ["bss", "fuzzy"])
def test_logged_weight_norms_equal_numpy_norms_of_the_weights(approximator: str) -> None:
    # log_values takes the norms without building arrays; numpy's norm of the weights is the judge.
    controller = make_controller(ControllerParams(approximator=approximator))
    x = initial_state()
    for k in range(300):
        u = controller.step(k * 1e-3, measurement(x), 1e-3)
        x = rk4(plant_rhs, k * 1e-3, x, np.clip(u, -TORQUE_LIMIT, TORQUE_LIMIT).tolist(), 1e-3)
    diag = controller.diagnostics
    theta1, theta2 = diag.theta1, diag.theta2
    logged = controller.log_values()
    np.testing.assert_allclose(logged[8:10], np.linalg.norm(theta1, axis=1), rtol=1e-14, atol=0)
    np.testing.assert_allclose(logged[10:12], np.linalg.norm(theta2, axis=1), rtol=1e-14, atol=0)
    assert np.linalg.norm(theta1) > 0 and not np.allclose(theta1, theta1[0, 0])  # the weights moved
