"""The ``input_gain_scaling = "nominal_model"`` variant (docs/controller.md §2, "Nominal spring model").

* closed-loop identities (paper-math.md §2.1, unit-gain form in link-acceleration coordinates) on a
  hand-written coupled plant whose springs, gears, motor inertia/damping and constant inertia matrix
  equal the nominal model exactly (RK4 in this file);
* exact reductions: K0 = B0 = 0 is the ``"nominal"`` variant run on transformed motor measurements,
  and with G0 = I literally the ``"nominal"`` variant;
* parameter validation;
* the stiff planar arm (scenarios/planar-arm-scaled.toml) with the real plant FMU, 8 s.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from controller import ControllerParams, Measurement, get_reference, make_controller

ROOT = Path(__file__).resolve().parents[1]

# A coupled 2-link plant with a CONSTANT inertia matrix (so the nominal model can match it exactly).
INERTIA = np.array([[0.81, 0.17], [0.17, 0.0825]])
STIFFNESS = np.array([200.0, 150.0])
GEAR = np.array([0.5, 2.0])  # not 1, so r0 and r0^-1 are exercised
MOTOR_INERTIA = np.array([0.1, 0.05])
MOTOR_DAMPING = np.array([0.05, 0.08])
INERTIA_INV = np.linalg.inv(INERTIA)
# Independent of the controller's (r0 K0)^+ formula: G0 = D0^-1 r0 K0 and H0 = D0^-1 K0.
LINK_GAIN = INERTIA_INV @ np.diag(GEAR * STIFFNESS)
LINK_SPRING = INERTIA_INV @ np.diag(STIFFNESS)


def gravity(q: np.ndarray) -> np.ndarray:
    return np.array([12.0 * math.cos(q[0]) + 2.5 * math.cos(q[0] + q[1]), 2.5 * math.cos(q[0] + q[1])])


def plant_rhs(t: float, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """x = (q, qd, qm, qmd); D q'' + G + 0.2 qd = K (r qm - q) + D d1,
    J qm'' + B qmd + r K (r qm - q) = tau + J d2 (d1, d2 of the paper, at acceleration level)."""
    q, qd, qm, qmd = x[0:2], x[2:4], x[4:6], x[6:8]
    spring = STIFFNESS * (GEAR * qm - q)
    qdd = INERTIA_INV @ (spring - gravity(q) - 0.2 * qd) + 0.5 * math.sin(2 * t)
    qmdd = (tau - MOTOR_DAMPING * qmd - GEAR * spring) / MOTOR_INERTIA + 0.4 * math.cos(1.5 * t)
    return np.concatenate([qd, qdd, qmd, qmdd])


def rk4(t: float, x: np.ndarray, tau: np.ndarray, h: float) -> np.ndarray:
    k1 = plant_rhs(t, x, tau)
    k2 = plant_rhs(t + h / 2, x + h / 2 * k1, tau)
    k3 = plant_rhs(t + h / 2, x + h / 2 * k2, tau)
    k4 = plant_rhs(t + h, x + h * k3, tau)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def measurement(x: np.ndarray) -> Measurement:
    return Measurement(x[0:2].copy(), x[2:4].copy(), x[4:6].copy(), x[6:8].copy())


def initial_state() -> np.ndarray:
    """On the reference, springs carrying gravity, motors moving with the links."""
    ref = get_reference("paper_q_d")
    q, qd = ref.value(0.0), ref.first(0.0)
    qm = (q + gravity(q) / STIFFNESS) / GEAR
    return np.concatenate([q, qd, qm, qd / GEAR])


def model_params(**overrides) -> ControllerParams:
    values = {
        "input_gain_scaling": "nominal_model",
        "nominal_link_input_gain": LINK_GAIN.tolist(),
        "nominal_motor_inertia": MOTOR_INERTIA.tolist(),
        "nominal_spring_stiffness": STIFFNESS.tolist(),
        "nominal_gear_ratio": GEAR.tolist(),
        "nominal_motor_damping": MOTOR_DAMPING.tolist(),
        "gains": {"k3": 100.0, "k4": 100.0},
    }
    values.update(overrides)
    return ControllerParams(**values)


def _probe_derivative(params: ControllerParams, t_probe: float, dt: float = 1e-3):
    """Run the loop to t_probe; dv/dt there by Richardson-extrapolated forward differences."""
    controller = make_controller(params)
    limit = params.torque_limit_nm
    x = initial_state()
    steps = round(t_probe / dt)
    for k in range(steps):
        tau = np.clip(controller.step(k * dt, measurement(x), dt), -limit, limit)
        for j in range(4):
            x = rk4(k * dt + j * dt / 4, x, tau, dt / 4)
    t0 = steps * dt

    def v_after(h: float):
        clone = copy.deepcopy(controller)
        u0 = clone.step(t0, measurement(x), h)
        diag0 = clone.diagnostics
        tau0 = np.clip(u0, -limit, limit)
        x_h = x
        for j in range(8):
            x_h = rk4(t0 + j * h / 8, x_h, tau0, h / 8)
        clone.step(t0 + h, measurement(x_h), h)
        return diag0, tau0, clone.diagnostics.v

    h = 2e-6
    diag0, tau0, v_h = v_after(h)
    _, _, v_h2 = v_after(h / 2)
    vdot = 2 * (v_h2 - diag0.v) / (h / 2) - (v_h - diag0.v) / h
    return vdot, diag0, x, plant_rhs(t0, x, tau0), tau0


@pytest.mark.parametrize("torque_limit", [50.0, 8.0])
def test_closed_loop_identities_of_the_nominal_model_variant(torque_limit):
    """dv/dt from the full loop equals the unit-gain reduced forms of paper-math.md §2.1, with
    x3~ = G0 x3 - H0 x1, x4~ = G0 x4 - H0 x2 and the remainders
    f1 = x2' - x3~,
    f2~ = (G0 x4' - H0 x2') - G0 J0^-1 (tau - B0 x4 - r0 K0 (r0 x3 - x1)) + H0 (x3~ + f1_hat).
    The 8 N·m limit makes the auxiliary system active (the sat(u) - u path through G0 J0^-1)."""
    params = model_params(torque_limit_nm=torque_limit)
    vdot, diag, x, xdot, tau = _probe_derivative(params, t_probe=0.3)
    if torque_limit < 50.0:
        assert np.abs(diag.lambda_aux).max() > 1e-3  # saturation really happened
    q, qm, qmd = x[0:2], x[4:6], x[6:8]
    x3 = LINK_GAIN @ qm - LINK_SPRING @ q
    x4_dot = LINK_GAIN @ xdot[6:8] - LINK_SPRING @ xdot[2:4]
    f1 = xdot[2:4] - x3
    torque_model = tau - MOTOR_DAMPING * qmd - GEAR * STIFFNESS * (GEAR * qm - q)
    f2 = x4_dot - LINK_GAIN @ (torque_model / MOTOR_INERTIA) + LINK_SPRING @ (x3 + diag.f1_hat)
    k1, k2, k3, k4 = 15.0, 20.0, 100.0, 100.0
    v1, v2, v3, v4 = diag.v.T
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
    assert scale > 1.0  # the probe is not at a trivial point
    np.testing.assert_allclose(vdot, reduced, atol=2e-6 * scale)
    # The reported omega_3 is in link-acceleration units: omega3 = x3~ - x3c - lambda3.
    np.testing.assert_allclose(
        diag.omega[:, 2], x3 - diag.x_c[:, 1] - diag.lambda_aux[:, 2], atol=1e-9 * np.abs(x3).max()
    )


def test_torque_is_the_unit_gain_control_plus_the_nominal_model_terms():
    """u = J0 G0^-1 (a4 + H0 (x3~ + f1_hat)) + B0 x4 + r0 K0 (r0 x3 - x1), at every sample of a run."""
    no_spring = model_params(
        nominal_spring_stiffness=[0.0, 0.0], nominal_motor_damping=[0.0, 0.0], torque_limit_nm=1e6
    )
    with_spring = model_params(torque_limit_nm=1e6)
    plain, full = make_controller(no_spring), make_controller(with_spring)
    x = initial_state()
    for k in range(50):
        m = measurement(x)
        q, qd, qm, qmd = x[0:2], x[2:4], x[4:6], x[6:8]
        x3, x4 = LINK_GAIN @ qm - LINK_SPRING @ q, LINK_GAIN @ qmd - LINK_SPRING @ qd
        # The K0 = 0 controller on the shifted measurement computes exactly the chain of the full one.
        shifted = Measurement(q, qd, np.linalg.solve(LINK_GAIN, x3), np.linalg.solve(LINK_GAIN, x4))
        a_part = plain.step(k * 1e-3, shifted, 1e-3)
        u = full.step(k * 1e-3, m, 1e-3)
        feedforward = (
            MOTOR_INERTIA * (np.linalg.solve(LINK_GAIN, LINK_SPRING @ (x3 + full.diagnostics.f1_hat)))
            + MOTOR_DAMPING * qmd
            + GEAR * STIFFNESS * (GEAR * qm - q)
        )
        np.testing.assert_allclose(u, a_part + feedforward, rtol=1e-9, atol=1e-9)
        x = rk4(k * 1e-3, x, np.clip(u, -50, 50), 1e-3)


def _run_pair(first: ControllerParams, second: ControllerParams, transform, steps: int = 300):
    """Step both controllers on the same loop (driven by the first); compare u and the weights."""
    a, b = make_controller(first), make_controller(second)
    limit = first.torque_limit_nm
    x = initial_state()
    for k in range(steps):
        m = measurement(x)
        u_a = a.step(k * 1e-3, m, 1e-3)
        u_b = b.step(k * 1e-3, transform(m), 1e-3)
        np.testing.assert_allclose(u_a, u_b, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(u_a).max()))
        x = rk4(k * 1e-3, x, np.clip(u_a, -limit, limit), 1e-3)
    np.testing.assert_allclose(a.diagnostics.theta2, b.diagnostics.theta2, rtol=1e-8, atol=1e-10)
    return a


def test_without_springs_it_is_the_nominal_variant_in_transformed_coordinates():
    """K0 = B0 = 0: "nominal_model"(G0, J0) on (q, qd, qm, qmd) == "nominal"(G0 = I, J0 G0^-1) on
    (q, qd, G0 qm, G0 qmd), exactly, including the saturation path (limit 20 N·m)."""
    g0 = LINK_GAIN
    model = model_params(
        nominal_spring_stiffness=[0.0, 0.0], nominal_motor_damping=None, torque_limit_nm=20.0
    )
    nominal = ControllerParams(
        input_gain_scaling="nominal",
        nominal_link_input_gain=[1.0, 1.0],
        nominal_motor_inertia=(np.diag(MOTOR_INERTIA) @ np.linalg.inv(g0)).tolist(),
        gains={"k3": 100.0, "k4": 100.0},
        torque_limit_nm=20.0,
    )

    def to_link_acceleration(m: Measurement) -> Measurement:
        return Measurement(m.q, m.qd, g0 @ m.qm, g0 @ m.qmd)

    controller = _run_pair(model, nominal, to_link_acceleration)
    assert np.abs(controller.diagnostics.lambda_aux).max() > 1e-6  # saturation was exercised


def test_without_springs_and_unit_link_gain_it_is_the_nominal_variant():
    """K0 = B0 = 0, G0 = I: "nominal_model" equals "nominal" (G0 = I, same J0) literally."""
    common = {
        "nominal_link_input_gain": [1.0, 1.0],
        "nominal_motor_inertia": [0.1, 0.05],
        "torque_limit_nm": 20.0,
    }
    model = ControllerParams(
        input_gain_scaling="nominal_model",
        nominal_spring_stiffness=[0.0, 0.0],
        nominal_gear_ratio=[0.5, 2.0],
        nominal_motor_damping=[0.0, 0.0],
        **common,
    )
    nominal = ControllerParams(input_gain_scaling="nominal", **common)
    _run_pair(model, nominal, lambda m: m)


@pytest.mark.parametrize(
    ("overrides", "fragment"),
    [
        ({"nominal_spring_stiffness": None}, "'nominal_model' needs nominal_spring_stiffness, found None"),
        ({"nominal_gear_ratio": None}, "'nominal_model' needs nominal_gear_ratio, found None"),
        ({"nominal_link_input_gain": None}, "'nominal_model' needs nominal_link_input_gain, found None"),
        ({"nominal_gear_ratio": [1.0, 0.0]}, "nominal_gear_ratio must be an invertible matrix"),
        ({"nominal_spring_stiffness": [1.0, 2.0, 3.0]}, r"nominal_spring_stiffness must be a list of 2"),
        ({"nominal_motor_damping": [[1.0, 0.0]]}, r"nominal_motor_damping must be a list of 2"),
        (
            {"input_gain_scaling": "nominal"},
            "nominal_spring_stiffness is used only with input_gain_scaling='nominal_model'",
        ),
    ],
)
def test_invalid_nominal_model_parameters_rejected(overrides, fragment):
    with pytest.raises(ValidationError, match=fragment):
        model_params(**overrides)


def test_motor_damping_defaults_to_zero():
    params = model_params(nominal_motor_damping=None)
    controller = make_controller(params)
    np.testing.assert_array_equal(controller.motor_damping, np.zeros((2, 2)))
    np.testing.assert_allclose(controller.link_spring_reaction, LINK_SPRING, rtol=1e-12)


@pytest.mark.slow
def test_stiff_planar_arm_meets_the_acceptance_with_the_real_fmu():
    """scenarios/planar-arm-scaled.toml (K = 200 / 150 N·m/rad, r = 1, coupled) with the plant FMU, 8 s.

    Recomputed here from the drive's plant record and the analytic reference, not from bridge metrics.
    """
    from bridge.cycle.loop import run_closed_loop
    from bridge.scenario import load_scenario

    scenario = load_scenario(ROOT / "scenarios" / "planar-arm-scaled.toml")
    scenario = scenario.model_copy(update={"timing": scenario.timing.model_copy(update={"duration_s": 8.0})})
    result = run_closed_loop(scenario, quantize=False, record_theta=True)
    t = result.drive_record.column("t")
    q = result.drive_record.columns_matching("q")
    tau = result.drive_record.columns_matching("tau_cmd")
    assert len(t) == 8000 and np.isfinite(q).all()
    ref = get_reference("paper_q_d")
    q_d = np.array([ref.value(float(s)) for s in t])
    error = q - q_d
    after_5s, after_1s = t >= 5.0, t >= 1.0
    assert np.abs(error[after_5s]).max() <= 0.05
    assert np.abs(error).max() <= 0.05  # no large initial transient either
    assert np.abs(tau[after_1s]).max() < 50.0
    theta2 = np.linalg.norm(np.array(result.theta2), axis=2)
    assert np.isfinite(theta2).all()
    # Theta2 is in link-acceleration units (docs/controller.md): O(1e4-1e5), but it must not run away.
    assert theta2[-1].max() < 2.0 * theta2[: len(theta2) // 2].max()
