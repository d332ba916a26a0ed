"""Parameter validation, reference/disturbance signals, fuzzy basis."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from controller import (
    ControllerError,
    ControllerParams,
    FuzzyBasis,
    OperatorParameterError,
    UnknownSignalError,
    get_disturbance,
    get_reference,
    get_signal,
)


def test_defaults_are_the_papers_values():
    p = ControllerParams()
    assert (p.gains.k1, p.gains.k2, p.gains.k3, p.gains.k4) == (15, 20, 18, 22)
    assert (p.aux.p_aux1, p.aux.p_aux2, p.aux.p_aux3, p.aux.p_aux4) == (5, 6, 7, 8)
    assert p.filters.tau_x2c_s == p.filters.tau_x3c_s == p.filters.tau_x4c_s == 0.02
    assert (
        p.adaptation.gamma1 == p.adaptation.gamma2 == 20
        and p.adaptation.delta1 == p.adaptation.delta2 == 0.01
    )
    assert (p.bss.n_deg, p.bss.p_shift, p.bss.q_par, p.bss.alpha_st, p.bss.beta_st) == (5, 2, 0.95, 0.5, 1.0)
    assert p.torque_limit_nm == 50 and p.step4 == "fix_a" and p.bss.basis == "phillips"
    assert p.input_gain_scaling == "none" and p.n_joint == 2 and p.reference == "paper_q_d"


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        ({"unknown_key": 1}, "Extra inputs"),
        ({"gains": {"k5": 1.0}}, "Extra inputs"),
        ({"gains": {"k1": -1.0}}, "greater than 0"),
        ({"gains": {"k1": [1.0, 2.0, 3.0]}}, "n_joint=2"),
        ({"bss": {"alpha_st": 2.0, "beta_st": 1.0}}, "alpha_st <= beta_st"),
        ({"bss": {"q_par": 0.0}}, "greater than 0"),
        ({"bss": {"n_deg": -1}}, "greater than or equal to 1"),
        ({"bss": {"p_shift": -1}}, "greater than or equal to 0"),
        ({"bss": {"basis": "other"}}, "phillips"),
        ({"reference": "nope"}, "reference must be one of"),
        ({"input_gain_scaling": "nominal"}, "needs nominal_link_input_gain"),
        (
            {
                "input_gain_scaling": "nominal",
                "nominal_link_input_gain": [[1, 2], [2, 4]],
                "nominal_motor_inertia": [1, 1],
            },
            "invertible",
        ),
        (
            {
                "input_gain_scaling": "nominal",
                "nominal_link_input_gain": [1, 2, 3],
                "nominal_motor_inertia": [1, 1],
            },
            "diagonal",
        ),
        ({"torque_limit_nm": float("inf")}, "finite"),
    ],
)
def test_invalid_parameters_rejected(kwargs, fragment):
    with pytest.raises(ValidationError, match=fragment):
        ControllerParams(**kwargs)


def test_per_joint_lists_and_toml_like_tables():
    p = ControllerParams.model_validate({"gains": {"k1": [10.0, 12.0]}, "torque_limit_nm": [40, 30]})
    assert p.per_joint(p.gains.k1) == [10.0, 12.0]
    assert p.per_joint(p.gains.k2) == [20.0, 20.0]


def test_paper_reference_values_and_derivatives():
    ref = get_reference("paper_q_d")
    for t in (0.0, 0.7, 3.3, 12.1):
        q1 = 0.8 * math.sin(0.8 * t) + 0.3 * math.cos(0.4 * t)
        q2 = 0.6 * math.cos(0.6 * t) + 0.2 * math.sin(0.3 * t)
        np.testing.assert_allclose(ref.value(t), [q1, q2], atol=1e-15)
        h = 1e-4  # central differences as an independent check of the analytic derivatives
        np.testing.assert_allclose(ref.first(t), (ref.value(t + h) - ref.value(t - h)) / (2 * h), atol=1e-8)
        np.testing.assert_allclose(
            ref.second(t), (ref.value(t + h) - 2 * ref.value(t) + ref.value(t - h)) / h**2, atol=1e-6
        )
        value, first = ref.value_and_first(t)
        np.testing.assert_allclose(value, ref.value(t), atol=1e-15)
        np.testing.assert_allclose(first, ref.first(t), atol=1e-15)
    np.testing.assert_allclose(ref.value(0.0), [0.3, 0.6])
    np.testing.assert_allclose(ref.first(0.0), [0.64, 0.06])
    np.testing.assert_allclose(ref.second(0.0), [-0.048, -0.216])


def test_paper_disturbance_and_torque_conversion():
    dist = get_signal("paper_disturbance")
    assert dist is not None and dist.name == "paper_disturbance"
    t = 1.3
    np.testing.assert_allclose(dist.d_link(t), [0.5 * math.sin(2 * t)] * 2, atol=1e-15)
    np.testing.assert_allclose(dist.d_motor(t), [0.4 * math.cos(1.5 * t)] * 2, atol=1e-15)
    np.testing.assert_allclose(dist.motor.first(t), [-0.6 * math.sin(1.5 * t)] * 2, atol=1e-15)
    np.testing.assert_allclose(dist.link.second(t), [-2.0 * math.sin(2 * t)] * 2, atol=1e-14)
    inertia = np.array([[2.0, 0.5], [0.5, 1.0]])
    tau_link, tau_motor = dist.torques(t, inertia, np.array([0.1, 0.2]))
    np.testing.assert_allclose(tau_link, inertia @ dist.d_link(t))
    np.testing.assert_allclose(tau_motor, [0.1 * dist.d_motor(t)[0], 0.2 * dist.d_motor(t)[1]])
    zero = get_disturbance("zero", n_joint=3)
    np.testing.assert_array_equal(zero.d_link(2.0), np.zeros(3))


def test_per_joint_disturbance_torques_equal_the_array_form_exactly():
    # The drive's per-cycle path (lists, one pass) against the numpy form, float for float.
    dist = get_disturbance("paper_disturbance")
    link_inertia, motor_inertia, scale = [0.7, 1.3], [0.1, 0.2], 0.5
    for k in range(2000):
        t = k * 1e-3 + 0.1 * (k % 7)
        link, motor = dist.torque_lists(t, link_inertia, motor_inertia, scale)
        a_link, a_motor = dist.torques(t, np.array(link_inertia), np.array(motor_inertia))
        assert link == (a_link * scale).tolist() and motor == (a_motor * scale).tolist()
    assert link == [0.7 * 0.5 * math.sin(2 * t) * 0.5, 1.3 * 0.5 * math.sin(2 * t) * 0.5]
    with pytest.raises(ControllerError, match="per-joint inertia must have 2 entries"):
        dist.torque_lists(0.0, [1.0], [1.0, 2.0])


def test_unknown_signal_names_rejected():
    with pytest.raises(UnknownSignalError, match="unknown signal 'nope'"):
        get_signal("nope")
    with pytest.raises(UnknownSignalError, match="unknown disturbance"):
        get_disturbance("paper_q_d")


def test_fuzzy_basis_normalised_and_matches_direct_formula():
    centres = np.linspace(-1.5, 1.5, 7)
    basis = FuzzyBasis(centres.tolist(), centres.tolist(), 0.5, 0.5)
    x1, x2 = np.array([0.2, -3.0, 40.0]), np.array([1.1, 0.0, -50.0])
    xi = basis.evaluate(x1, x2)
    assert xi.shape == (3, 49)
    np.testing.assert_allclose(xi.sum(axis=-1), 1.0, atol=1e-12)
    mu1 = np.exp(-(((0.2 - centres) / 0.5) ** 2))
    mu2 = np.exp(-(((1.1 - centres) / 0.5) ** 2))
    direct = np.outer(mu1, mu2).ravel()
    np.testing.assert_allclose(xi[0], direct / direct.sum(), atol=1e-15)
    assert np.isfinite(xi).all()  # far-out inputs do not give 0/0
    with pytest.raises(OperatorParameterError, match="width_1"):
        FuzzyBasis([0.0], [0.0], 0.0, 1.0)
