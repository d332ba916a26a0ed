"""The two adaptive approximators the controller can use, with exact-ZOH weight updates.

Each joint i has two approximators: Theta_1i for f_1i (used in x3d, (18)) and Theta_2i for f_2i (used in
u, (40)). Weights follow ``dTheta/dt = gamma (v Phi - delta Theta)`` with ``v = v_2`` for Theta_1 and
``v = v_4`` for Theta_2 (paper-math.md §2 item 9). Over one control interval h, with v and Phi held, the
exact solution is ``Theta(t+h) = a Theta(t) + c v Phi`` with ``a = exp(-gamma delta h)`` and
``c = (1 - a)/delta`` (``c = gamma h`` when delta = 0).

The BSS approximator runs on plain floats (8 weights; faster than numpy for 2 joints); the fuzzy one on
numpy arrays (49 weights; numpy is its fastest form). Both were timed, see bench/bench_controller.py.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from controller.bss import BssOperator, BssRegressor
from controller.errors import OperatorParameterError
from controller.fuzzy import FuzzyBasis
from controller.params import ControllerParams


def _norm(row: list[float]) -> float:
    """sqrt of the sum of squares, summed left to right from 0.0 (controller/_native.c: norm).

    Not math.hypot: its extended-precision algorithm is CPython's own, and the compiled step must
    log the same float. For these few weights the plain sum agrees with numpy's norm to 1e-14
    (tests/test_controller_loop.py).
    """
    acc = 0.0
    for value in row:
        acc += value * value
    return math.sqrt(acc)


def _zoh_weight_coefficients(gamma: list[float], delta: list[float], h: float) -> tuple[list, list]:
    decay, gain = [], []
    for g, d in zip(gamma, delta, strict=True):
        a = math.exp(-g * d * h)
        decay.append(a)
        gain.append((1.0 - a) / d if d > 0.0 else g * h)
    return decay, gain


class _AdaptationSchedule:
    """Per-joint gamma, delta and the cached (a, c) for the last interval length."""

    def __init__(self, params: ControllerParams):
        adaptation = params.adaptation
        self.enabled = adaptation.enabled
        self.gamma1 = params.per_joint(adaptation.gamma1)
        self.gamma2 = params.per_joint(adaptation.gamma2)
        self.delta1 = params.per_joint(adaptation.delta1)
        self.delta2 = params.per_joint(adaptation.delta2)
        self._h: float | None = None
        self.coefficients: tuple[list, list, list, list] = ([], [], [], [])

    def for_interval(self, h: float) -> tuple[list, list, list, list]:
        if h != self._h:
            a1, c1 = _zoh_weight_coefficients(self.gamma1, self.delta1, h)
            a2, c2 = _zoh_weight_coefficients(self.gamma2, self.delta2, h)
            self.coefficients = (a1, c1, a2, c2)
            self._h = h
        return self.coefficients


class BssApproximator:
    """BSS regressor Phi(xbar_i) per joint, shared by Theta_1i and Theta_2i."""

    kind = "bss"

    def __init__(self, params: ControllerParams):
        bss = params.bss
        arg = params.regressor_argument
        self.operator = BssOperator(bss.n_deg, bss.p_shift, bss.q_par, bss.alpha_st, bss.beta_st, bss.basis)
        self.regressor = BssRegressor(self.operator, arg.offset, arg.scale, arg.clip)
        self.size = self.regressor.size
        self._use_reference = arg.source == "reference"
        self._n = params.n_joint
        self._schedule = _AdaptationSchedule(params)
        self._theta_init = (params.adaptation.theta1_init, params.adaptation.theta2_init)
        self.reset()

    def reset(self) -> None:
        n, m = self._n, self.size
        self.theta1 = [[self._theta_init[0]] * m for _ in range(n)]
        self.theta2 = [[self._theta_init[1]] * m for _ in range(n)]
        self._phi: list[list[float]] = [[0.0] * m for _ in range(n)]

    def estimates(self, q, qd, qm, qmd, q_ref) -> tuple[list[float], list[float]]:
        """``(Theta_1i^T Phi_i, Theta_2i^T Phi_i)`` for every joint; keeps Phi for the next update."""
        source = q_ref if self._use_reference else q
        basis_list = self.regressor.basis_list
        f1_hat, f2_hat = [], []
        for i in range(self._n):
            phi = basis_list(source[i])
            self._phi[i] = phi
            t1 = self.theta1[i]
            t2 = self.theta2[i]
            s1 = 0.0
            s2 = 0.0
            for k, phi_k in enumerate(phi):
                s1 += t1[k] * phi_k
                s2 += t2[k] * phi_k
            f1_hat.append(s1)
            f2_hat.append(s2)
        return f1_hat, f2_hat

    def advance(self, h: float, v2: list[float], v4: list[float]) -> None:
        """Exact ZOH update of the weights over h with the held v2, v4 and Phi."""
        if not self._schedule.enabled:
            return
        a1, c1, a2, c2 = self._schedule.for_interval(h)
        for i in range(self._n):
            phi = self._phi[i]
            t1 = self.theta1[i]
            t2 = self.theta2[i]
            decay1, step1 = a1[i], c1[i] * v2[i]
            decay2, step2 = a2[i], c2[i] * v4[i]
            for k, phi_k in enumerate(phi):
                t1[k] = decay1 * t1[k] + step1 * phi_k
                t2[k] = decay2 * t2[k] + step2 * phi_k

    def theta_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array(self.theta1), np.array(self.theta2)

    def zoh_coefficients(self, h: float) -> tuple[list, list, list, list]:
        """(a1, c1, a2, c2) per joint of the exact weight update over an interval h."""
        return self._schedule.for_interval(h)

    def native_kernel(self, kernel_type: Any, joint_constants: list[tuple], fix_a: bool) -> Any:
        """The compiled step (controller/_native.c) set up with this approximator's constants."""
        regressor = self.regressor
        return kernel_type(
            self._n,
            regressor._coeffs,
            regressor._q_powers,
            joint_constants,
            regressor.offset,
            regressor.scale,
            regressor.clip,
            regressor._phillips,
            self._use_reference,
            fix_a,
            self._schedule.enabled,
            float(self._theta_init[0]),
            float(self._theta_init[1]),
        )

    def theta_norms(self) -> tuple[list[float], list[float]]:
        """‖Θ̂₁ᵢ‖, ‖Θ̂₂ᵢ‖ per joint (the per-cycle log), as the compiled step computes them."""
        return [_norm(row) for row in self.theta1], [_norm(row) for row in self.theta2]

    def regressors(self) -> tuple[np.ndarray, np.ndarray]:
        phi = np.array(self._phi)
        return phi, phi.copy()


class FuzzyApproximator:
    """7x7 Gaussian fuzzy basis per approximator: Theta_1 on (q, qdot), Theta_2 on (q_m, qdot_m)."""

    kind = "fuzzy"

    def __init__(self, params: ControllerParams):
        fz = params.fuzzy
        self.basis_f1 = FuzzyBasis(
            fz.link_position.centres, fz.link_velocity.centres, fz.link_position.width, fz.link_velocity.width
        )
        self.basis_f2 = FuzzyBasis(
            fz.motor_position.centres,
            fz.motor_velocity.centres,
            fz.motor_position.width,
            fz.motor_velocity.width,
        )
        if self.basis_f1.centres_1.size != self.basis_f2.centres_1.size or (
            self.basis_f1.centres_2.size != self.basis_f2.centres_2.size
        ):
            raise OperatorParameterError(
                "fuzzy link and motor inputs must have the same number of membership functions, found "
                f"{self.basis_f1.centres_1.size}/{self.basis_f1.centres_2.size} vs "
                f"{self.basis_f2.centres_1.size}/{self.basis_f2.centres_2.size}"
            )
        self.size = self.basis_f1.size
        self._n = params.n_joint
        self._n1 = self.basis_f1.centres_1.size
        self._n2 = self.basis_f1.centres_2.size
        # Stacked constants: axis 1 = approximator (f1, f2).
        self._centres_1 = np.stack([self.basis_f1.centres_1, self.basis_f2.centres_1])
        self._centres_2 = np.stack([self.basis_f1.centres_2, self.basis_f2.centres_2])
        self._inv_width_1 = np.array([[1.0 / self.basis_f1.width_1], [1.0 / self.basis_f2.width_1]])
        self._inv_width_2 = np.array([[1.0 / self.basis_f1.width_2], [1.0 / self.basis_f2.width_2]])
        self._schedule = _AdaptationSchedule(params)
        self._theta_init = (params.adaptation.theta1_init, params.adaptation.theta2_init)
        self.reset()

    def reset(self) -> None:
        self.theta = np.empty((self._n, 2, self.size))
        self.theta[:, 0, :] = self._theta_init[0]
        self.theta[:, 1, :] = self._theta_init[1]
        self._xi = np.zeros((self._n, 2, self.size))

    def estimates(self, q, qd, qm, qmd, q_ref) -> tuple[list[float], list[float]]:
        first = np.array((q, qm)).T  # (n, 2): first input of (f1, f2)
        second = np.array((qd, qmd)).T
        d_1 = ((first[:, :, None] - self._centres_1) * self._inv_width_1) ** 2
        d_2 = ((second[:, :, None] - self._centres_2) * self._inv_width_2) ** 2
        mu_1 = np.exp(d_1.min(axis=2, keepdims=True) - d_1)
        mu_2 = np.exp(d_2.min(axis=2, keepdims=True) - d_2)
        norm = mu_1.sum(axis=2) * mu_2.sum(axis=2)
        xi = (mu_1[:, :, :, None] * mu_2[:, :, None, :]).reshape(self._n, 2, self.size)
        xi /= norm[:, :, None]
        self._xi = xi
        f_hat = np.einsum("ijk,ijk->ij", self.theta, xi).T.tolist()
        return f_hat[0], f_hat[1]

    def advance(self, h: float, v2: list[float], v4: list[float]) -> None:
        if not self._schedule.enabled:
            return
        a1, c1, a2, c2 = self._schedule.for_interval(h)
        decay = np.array((a1, a2)).T[:, :, None]
        step = (np.array((c1, c2)) * np.array((v2, v4))).T[:, :, None]
        self.theta *= decay
        self.theta += step * self._xi

    def theta_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return self.theta[:, 0, :].copy(), self.theta[:, 1, :].copy()

    def theta_norms(self) -> tuple[list[float], list[float]]:
        """‖Θ̂₁ᵢ‖, ‖Θ̂₂ᵢ‖ per joint (the per-cycle log), both in one pass over the weights."""
        norms = np.sqrt(np.einsum("ijk,ijk->ji", self.theta, self.theta)).tolist()
        return norms[0], norms[1]

    def regressors(self) -> tuple[np.ndarray, np.ndarray]:
        return self._xi[:, 0, :].copy(), self._xi[:, 1, :].copy()
