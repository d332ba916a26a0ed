"""The FMU against an independent plain-Python/scipy model of the same equations.

The reference below is written from the equations in docs/fmu.md (issue 2), not from the C code:
it builds D, C q', G, F as matrices/vectors and solves with numpy, integrated by scipy's DOP853
at rtol = 1e-12 over each interval of constant inputs.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from fmu_plant.fastio import open_plant

G0 = 9.81
# the physical defaults of the FMU, restated here so a silent change of a default fails the tests
DEFAULTS = {
    "m": (2.0, 1.0),
    "l": (0.5, 0.5),
    "lc": (0.25, 0.25),
    "I": (0.04, 0.02),
    "g": G0,
    "K": (200.0, 150.0),
    "J": (0.1, 0.05),
    "B": (0.05, 0.05),
    "r": (1.0, 1.0),
    "fv": (0.02, 0.02),
    "fc": (0.05, 0.05),
    "fc_eps": 0.05,
    "tau_max": 50.0,
    "coupling": 1,
    "q0": (0.3, 0.6),
}


class ReferencePlant:
    """x = [q1, q2, qd1, qd2, qm1, qm2, qmd1, qmd2]; inputs frozen per call of ``rhs``."""

    def __init__(self, **overrides: object) -> None:
        p = {**DEFAULTS, **overrides}
        self.m, self.l, self.lc, self.I = (np.array(p[k], float) for k in ("m", "l", "lc", "I"))
        self.K, self.J, self.B, self.r = (np.array(p[k], float) for k in ("K", "J", "B", "r"))
        self.fv, self.fc = np.array(p["fv"], float), np.array(p["fc"], float)
        self.g, self.fc_eps, self.tau_max = float(p["g"]), float(p["fc_eps"]), float(p["tau_max"])
        self.coupling = int(p["coupling"])

    def inertia(self, q: np.ndarray) -> np.ndarray:
        m1, m2 = self.m
        l1 = self.l[0]
        lc1, lc2 = self.lc
        I1, I2 = self.I
        if self.coupling == 0:
            return np.diag(self.I + self.m * self.lc**2)
        c2 = np.cos(q[1])
        d11 = I1 + I2 + m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2)
        d12 = I2 + m2 * (lc2**2 + l1 * lc2 * c2)
        d22 = I2 + m2 * lc2**2
        return np.array([[d11, d12], [d12, d22]])

    def coriolis_times_qd(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        if self.coupling == 0:
            return np.zeros(2)
        h = self.m[1] * self.l[0] * self.lc[1] * np.sin(q[1])
        return np.array([-h * (2 * qd[0] * qd[1] + qd[1] ** 2), h * qd[0] ** 2])

    def gravity(self, q: np.ndarray) -> np.ndarray:
        m1, m2 = self.m
        if self.coupling == 0:
            return self.m * self.g * self.lc * np.cos(q)
        g12 = m2 * self.lc[1] * self.g * np.cos(q[0] + q[1])
        return np.array([(m1 * self.lc[0] + m2 * self.l[0]) * self.g * np.cos(q[0]) + g12, g12])

    def potential_gravity(self, q: np.ndarray) -> float:
        m1, m2 = self.m
        if self.coupling == 0:
            return float(np.sum(self.m * self.g * self.lc * np.sin(q)))
        return float(
            m1 * self.g * self.lc[0] * np.sin(q[0])
            + m2 * self.g * (self.l[0] * np.sin(q[0]) + self.lc[1] * np.sin(q[0] + q[1]))
        )

    def energy(self, x: np.ndarray) -> float:
        q, qd, qm, qmd = x[0:2], x[2:4], x[4:6], x[6:8]
        kinetic = 0.5 * qd @ self.inertia(q) @ qd + 0.5 * np.sum(self.J * qmd**2)
        spring = 0.5 * np.sum(self.K * (self.r * qm - q) ** 2)
        return float(kinetic + spring + self.potential_gravity(q))

    def rhs(self, x: np.ndarray, tau: np.ndarray, d_link: np.ndarray, d_motor: np.ndarray) -> np.ndarray:
        q, qd, qm, qmd = x[0:2], x[2:4], x[4:6], x[6:8]
        tau_applied = np.clip(tau, -self.tau_max, self.tau_max)
        spring = self.K * (self.r * qm - q)
        friction = self.fv * qd + self.fc * np.tanh(qd / self.fc_eps)
        link_torque = spring + d_link - self.coriolis_times_qd(q, qd) - self.gravity(q) - friction
        qdd = np.linalg.solve(self.inertia(q), link_torque)
        qmdd = (tau_applied + d_motor - self.B * qmd - self.r * spring) / self.J
        return np.concatenate([qd, qdd, qmd, qmdd])

    def simulate(
        self,
        x0: np.ndarray,
        segments: list[tuple[float, float, np.ndarray]],
        grid: np.ndarray,
        rtol: float = 1e-12,
    ) -> np.ndarray:
        """State at every ``grid`` time; ``segments`` = (t_start, t_end, [tau1, tau2, dl1, dl2, dm1, dm2])."""
        out = np.empty((len(grid), 8))
        x = np.array(x0, float)
        for t_start, t_end, u in segments:
            mask = (grid >= t_start - 1e-12) & (grid <= t_end + 1e-12)
            sol = solve_ivp(
                lambda _t, y, u=u: self.rhs(y, u[0:2], u[2:4], u[4:6]),
                (t_start, t_end),
                x,
                method="DOP853",
                rtol=rtol,
                atol=rtol * 1e-2,
                t_eval=grid[mask],
            )
            assert sol.success, sol.message
            out[mask] = sol.y.T
            x = sol.y[:, -1]
        return out

    def equilibrium_motor_angle(self, q0: np.ndarray) -> np.ndarray:
        return (q0 + self.gravity(q0) / self.K) / self.r


def random_torque_segments(
    rng: np.random.Generator, plant: ReferencePlant, q0: np.ndarray, stop_time: float, dt: float
) -> list[tuple[float, float, np.ndarray]]:
    """Piecewise-constant torques on a 1 ms grid: hold torque r G(q0) plus a random part, held 50-300 ms.

    Open loop, a torque-held arm above the horizontal is unstable, so the arm topples and swings
    through large angles: a demanding comparison (large velocities, full Coriolis terms).
    """
    hold = plant.r * plant.gravity(q0)
    segments = []
    k = 0
    n_total = round(stop_time / dt)
    while k < n_total:
        length = int(rng.integers(50, 300))
        k_end = min(n_total, k + length)
        u = np.zeros(6)
        u[0:2] = hold + rng.uniform(-1.5, 1.5, 2)
        u[2:4] = rng.uniform(-0.5, 0.5, 2)
        u[4:6] = rng.uniform(-0.5, 0.5, 2)
        segments.append((k * dt, k_end * dt, u))
        k = k_end
    return segments


def run_fmu(parameters: dict, segments, dt: float) -> tuple[np.ndarray, np.ndarray]:
    plant = open_plant(parameters=parameters)
    try:
        stepper = plant.stepper()
        x_initial = np.array(list(stepper.get_outputs())[:8])
        rows = []
        t = 0.0
        for t_start, t_end, u in segments:
            for _ in range(round((t_end - t_start) / dt)):
                rows.append(list(stepper.step(t, dt, u))[:8])
                t += dt
        return x_initial, np.array(rows)
    finally:
        plant.close()


@pytest.mark.parametrize("coupling", [1, 0])
@pytest.mark.slow
def test_fmu_matches_scipy_reference(coupling: int) -> None:
    stop_time, dt = 10.0, 1e-3
    rng = np.random.default_rng(20240 + coupling)
    reference = ReferencePlant(coupling=coupling)
    q0 = np.array(DEFAULTS["q0"])
    segments = random_torque_segments(rng, reference, q0, stop_time, dt)

    x0_fmu, x_fmu = run_fmu({"coupling": coupling}, segments, dt)
    x0 = np.concatenate([q0, [0, 0], reference.equilibrium_motor_angle(q0), [0, 0]])
    np.testing.assert_allclose(x0_fmu, x0, rtol=0, atol=1e-14)

    grid = dt * np.arange(1, round(stop_time / dt) + 1)
    x_ref = reference.simulate(x0, segments, grid)
    q_error = np.max(np.abs(x_fmu[:, 0:2] - x_ref[:, 0:2]))
    print(f"coupling={coupling}: max |dq| = {q_error:.3g} rad, max |q| = {np.max(np.abs(x_ref[:, :2])):.3g}")
    # the motion must be non-trivial for the comparison to mean something
    assert np.ptp(x_ref[:, 0]) > 0.05
    assert q_error <= 1e-6
