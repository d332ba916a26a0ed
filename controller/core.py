"""The paper's command-filtered adaptive backstepping controller, eqs. (6)-(46), vectorised over joints.

Per joint i (the paper's unit-gain design; ``G0 = J0 = I`` unless ``input_gain_scaling = "nominal"``):

* errors: ``w1 = x1 - x1d - l1``, ``wj = xj - xjc - lj`` (j = 2..4), compensated ``vj = wj - zj``   (7), (12)
* virtual controls:
  ``x2d = -k1 w1 + x1d' - p1 l1``                                                               (8)
  ``x3d = G0^-1 (-Theta1^T Phi1 - k2 w2 - w1 + x2c' - p2 l2)``                                   (18)
  ``x4d = -k3 w3 - G0^T w2 + x3c' - p3 l3``                                                      (30)
  ``u   = J0 (-Theta2^T Phi2 - k4 w4 - w3 + x4c' - p4 l4)`` (Fix A; ``-v3`` for fix_b/printed)   (40)
* command filters ``tau_j xjc' + xjc = xjd``, with ``xjc' = (xjd - xjc)/tau_j``                (9), (19), (31)
* compensating signals (11), (21), (33), (42)
  ``z1' = -k1 z1 + z2 + (x2c - x2d)``, ``z2' = -k2 z2 - z1 + G0 z3 + G0 (x3c - x3d)``,
  ``z3' = -k3 z3 + z4 - G0^T z2 + (x4c - x4d)``, ``z4' = -k4 z4 - z3`` (fix_b: ``-k4 z4``)
* auxiliary system ``l1' = l2 - p1 l1``, ``l2' = G0 l3 - p2 l2``, ``l3' = l4 - p3 l3``,
  ``l4' = J0^-1 (sat(u) - u) - p4 l4``                                                          (6)
* weights ``Theta1' = gamma1 (v2 Phi1 - delta1 Theta1)``, ``Theta2' = gamma2 (v4 Phi2 - delta2 Theta2)``

Discretisation (sampled-data, zero-order hold): at sample k the algebraic signals (x_jd, sat(u) - u,
v Phi) are held over the interval; all controller ODEs are linear in their own state given those, so
each is advanced EXACTLY over the interval: the 11*n_joint linear states (lambda, z, x_c together) by
one precomputed matrix exponential, the weights by ``a Theta + c v Phi``. The advance of interval k is
done at the start of step k+1, when the torque the drive actually applied over it is known.

Implementations: for the BSS approximator with unit input gains (the paper's configuration) the
step runs compiled (controller/_native.c) when the installation has it; that path and the Python
path are the same operations in the same order (the state advance as a left-to-right sum over the
transition's nonzeros, in Python a written-out sum), so they agree bit for bit. Other
configurations run in Python.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import scipy.linalg

from controller.approximators import BssApproximator, FuzzyApproximator
from controller.errors import ControllerError, ControllerInputError
from controller.native import kernel_type
from controller.params import ControllerParams, as_matrix
from controller.signals import get_reference

#: isinstance tuple built once (``float | int`` in a hot isinstance call builds a union per call).
_NUMBER = (float, int)
# Block indices of the linear state vector (each block has n_joint entries).
_L1, _L2, _L3, _L4, _Z1, _Z2, _Z3, _Z4, _C2, _C3, _C4 = range(11)
_N_STATE_BLOCKS = 11
# Block indices of the held inputs.
_D2, _D3, _D4, _DU = range(4)
_N_INPUT_BLOCKS = 4


@dataclass(frozen=True)
class Measurement:
    """One sample of the plant as the controller sees it (SI units, shape (n_joint,) each).

    ``q``, ``qd``: link angle [rad] and velocity [rad/s]; ``qm``, ``qmd``: motor angle and velocity.
    ``tau_applied``: optional torque [N m] the drive actually applied over the control interval that
    ENDS at this sample (i.e. the drive's saturation of the previous command). When given, the
    auxiliary system uses it as sat(u); otherwise sat(u) = clip(u, -torque_limit_nm, torque_limit_nm).
    """

    q: np.ndarray
    qd: np.ndarray
    qm: np.ndarray
    qmd: np.ndarray
    tau_applied: np.ndarray | None = None

    @classmethod
    def of(cls, q: Any, qd: Any, qm: Any, qmd: Any) -> Measurement:
        """``Measurement(q, qd, qm, qmd)`` without the frozen ``__init__``'s five object.__setattr__
        calls (the per-cycle path): it fills the instance dict as that ``__init__`` does; the
        instance is equal to, and as frozen as, one built the usual way."""
        measurement = _new_object(cls)
        measurement.__dict__.update(q=q, qd=qd, qm=qm, qmd=qmd, tau_applied=None)
        return measurement


_new_object = object.__new__


@dataclass(frozen=True)
class Diagnostics:
    """Controller signals at the last sample (read-only arrays). Columns of (n_joint, 4) arrays are j=1..4.

    ``e = q - q_d`` is the true tracking error (= v1 + z1 + lambda1); the paper's theorem bounds v1 only.
    """

    t: float
    q_d: np.ndarray
    q_d_dot: np.ndarray
    e: np.ndarray
    omega: np.ndarray
    v: np.ndarray
    z: np.ndarray
    lambda_aux: np.ndarray
    x_d: np.ndarray
    x_c: np.ndarray
    f1_hat: np.ndarray
    f2_hat: np.ndarray
    u: np.ndarray
    sat_u: np.ndarray
    theta1: np.ndarray
    theta2: np.ndarray
    theta1_norm: np.ndarray
    theta2_norm: np.ndarray

    def as_dict(self) -> dict[str, Any]:
        """Plain dict of the fields; ``lambda_aux`` also under the key ``"lambda"``."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["lambda"] = self.lambda_aux
        return out


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def _floats(values: Any, name: str, n_joint: int) -> list[float]:
    """Measurement entry as a list of finite floats of length n_joint, else ControllerInputError."""
    try:
        out = values.tolist() if isinstance(values, np.ndarray) else [float(v) for v in values]
        # One sum catches NaN and +-inf (and absurd magnitudes that overflow, which are rejected too).
        total = sum(out)
    except (TypeError, ValueError):  # not numbers ("a" reaches float() as a ValueError)
        raise ControllerInputError(
            f"measurement.{name} must be a sequence of {n_joint} numbers, found {values!r}"
        ) from None
    if isinstance(out, float) or len(out) != n_joint:
        raise ControllerInputError(
            f"measurement.{name} must have shape ({n_joint},), found {np.shape(values)}"
        )
    if not math.isfinite(total):
        raise ControllerInputError(f"measurement.{name} must be finite numbers, found {out}")
    return out


def _unrolled_matvec(rows: list[tuple[list[int], list[float]]]) -> Any:
    """A function ``x -> [row · x for each row]`` written out term by term, each row summed left to
    right from 0.0 with its nonzeros as literals.

    Why generated code: a loop over ~120 nonzeros costs ~13 µs in CPython, the written-out sum ~3 µs
    (numpy's matvec ~3 µs, but BLAS sums in its own order, which the compiled step cannot match).
    ``repr`` of a float reads back exactly, so the literals are the matrix's values bit for bit.
    """
    lines = ["def advance(x):", "    return ["]
    for cols, vals in rows:
        terms = "".join(f" + {v!r} * x[{j}]" for j, v in zip(cols, vals, strict=True))
        lines.append(f"        0.0{terms},")
    lines.append("    ]")
    namespace: dict[str, Any] = {}
    exec("\n".join(lines), namespace)  # our own numbers, formatted above
    return namespace["advance"]


def _matvec(matrix: list[list[float]], vector: list[float]) -> list[float]:
    return [sum(m * x for m, x in zip(row, vector, strict=True)) for row in matrix]


class Controller:
    """Command-filtered adaptive backstepping (BSS or fuzzy approximator); see the module docstring.

    Build it with :func:`make_controller`. ``step`` is deterministic: the same sequence of inputs gives
    bit-identical outputs.
    """

    def __init__(self, params: ControllerParams, native: bool | None = None):
        self.params = params
        n = params.n_joint
        self.n_joint = n
        pj = params.per_joint
        self._k1, self._k2 = pj(params.gains.k1), pj(params.gains.k2)
        self._k3, self._k4 = pj(params.gains.k3), pj(params.gains.k4)
        self._p1, self._p2 = pj(params.aux.p_aux1), pj(params.aux.p_aux2)
        self._p3, self._p4 = pj(params.aux.p_aux3), pj(params.aux.p_aux4)
        self._tau2 = pj(params.filters.tau_x2c_s)
        self._tau3 = pj(params.filters.tau_x3c_s)
        self._tau4 = pj(params.filters.tau_x4c_s)
        self._inv_tau2 = [1.0 / v for v in self._tau2]
        self._inv_tau3 = [1.0 / v for v in self._tau3]
        self._inv_tau4 = [1.0 / v for v in self._tau4]
        self._limit = pj(params.torque_limit_nm)
        # Per-joint constants, unpacked in one go in the hot loop.
        self._joint_constants = list(
            zip(
                self._k1,
                self._k2,
                self._k3,
                self._k4,
                self._p1,
                self._p2,
                self._p3,
                self._p4,
                self._inv_tau2,
                self._inv_tau3,
                self._inv_tau4,
                self._limit,
                strict=True,
            )
        )
        self._fix_a = params.step4 == "fix_a"
        self._fix_b = params.step4 == "fix_b"
        try:
            self._reference = get_reference(params.reference, n)
        except ControllerError as exc:
            raise ControllerError(f"reference {params.reference!r}: {exc}") from None

        if params.approximator == "bss":
            self._approx: BssApproximator | FuzzyApproximator = BssApproximator(params)
        else:
            self._approx = FuzzyApproximator(params)

        eye = np.eye(n)
        self._scaled = params.input_gain_scaling == "nominal"
        self._model = params.input_gain_scaling == "nominal_model"
        if self._scaled or self._model:
            g0 = as_matrix(params.nominal_link_input_gain, n, "nominal_link_input_gain")
            j0 = as_matrix(params.nominal_motor_inertia, n, "nominal_motor_inertia")
        else:
            g0, j0 = eye, eye
        self.link_input_gain = g0
        self.motor_inertia = j0
        self._g0_inv = np.linalg.inv(g0).tolist()
        self._g0_t = g0.T.tolist()
        self._j0 = j0.tolist()
        if self._model:
            self._setup_nominal_model(params, g0, j0)
            # Unit-gain chain in link-acceleration coordinates; sat(u) - u enters through G0 J0^-1.
            self._a_matrix, self._b_matrix = self._continuous_system(eye, g0 @ np.linalg.inv(j0))
        else:
            self._a_matrix, self._b_matrix = self._continuous_system(g0, np.linalg.inv(j0))
        self._transition_h: float | None = None
        self._transition = np.zeros((_N_STATE_BLOCKS * n, (_N_STATE_BLOCKS + _N_INPUT_BLOCKS) * n))
        self._rows_h: float | None = None
        self._rows: list[tuple[list[int], list[float]]] = []
        self._advance_rows: Any = None
        self._kernel, self._kernel_h = self._make_kernel(native), None
        self.reset()

    def _kernel_eligible(self) -> str:
        """Empty if the compiled step covers this configuration, else why not."""
        if self.params.approximator != "bss":
            return "the compiled step covers the BSS approximator only"
        if self._scaled or self._model:
            return "the compiled step covers input_gain_scaling = 'none' only"
        if self._approx.size > 64:
            return "the compiled step takes at most 64 weights per approximator"
        return ""

    def _make_kernel(self, native: bool | None) -> Any:
        if native is False:
            return None
        why = self._kernel_eligible()
        kernel_class, missing = kernel_type()
        if kernel_class is None or why:
            if native:
                raise ControllerError(f"native controller step requested, but {why or missing}")
            return None
        return self._approx.native_kernel(kernel_class, self._joint_constants, self._fix_a)

    @property
    def implementation(self) -> str:
        """``"native"`` (the compiled step runs) or ``"python"``."""
        return "native" if self._kernel is not None else "python"

    # ----------------------------------------------------------------------------------------- setup
    def _setup_nominal_model(self, params: ControllerParams, g0: np.ndarray, j0: np.ndarray) -> None:
        """Constant matrices of ``input_gain_scaling = "nominal_model"`` (docs/controller.md §2).

        Link-acceleration coordinates ``x3~ = G0 x3 - H0 x1``, ``x4~ = G0 x4 - H0 x2`` with the nominal
        link spring reaction ``H0 = D0^-1 K0 = G0 (r0 K0)^+ K0`` (``= G0 r0^-1`` for invertible K0, 0 for
        K0 = 0); torque ``u = J0 G0^-1 (a4 + H0 (x3~ + f1_hat)) + B0 x4 + r0 K0 (r0 x3 - x1)``.
        """
        n = self.n_joint
        k0 = as_matrix(params.nominal_spring_stiffness, n, "nominal_spring_stiffness")
        r0 = as_matrix(params.nominal_gear_ratio, n, "nominal_gear_ratio")
        if params.nominal_motor_damping is None:
            b0 = np.zeros((n, n))
        else:
            b0 = as_matrix(params.nominal_motor_damping, n, "nominal_motor_damping")
        h0 = g0 @ np.linalg.pinv(r0 @ k0) @ k0
        torque_of_control = j0 @ np.linalg.inv(g0)
        self.spring_stiffness, self.gear_ratio, self.motor_damping = k0, r0, b0
        self.link_spring_reaction = h0
        self._g0 = g0.tolist()
        self._h0 = h0.tolist()
        self._torque_of_control = torque_of_control.tolist()
        self._torque_of_accel = (torque_of_control @ h0).tolist()
        self._r0 = r0.tolist()
        self._r0_k0 = (r0 @ k0).tolist()
        self._b0 = b0.tolist()

    def _continuous_system(self, g0: np.ndarray, j0_inv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``s' = A s + B w`` of s = (lambda1..4, z1..4, x2c..x4c), w = (x2d, x3d, x4d, sat(u) - u)."""
        n = self.n_joint
        eye = np.eye(n)
        a = np.zeros((_N_STATE_BLOCKS * n, _N_STATE_BLOCKS * n))
        b = np.zeros((_N_STATE_BLOCKS * n, _N_INPUT_BLOCKS * n))

        def put(matrix: np.ndarray, row: int, col: int, block: np.ndarray) -> None:
            matrix[row * n : (row + 1) * n, col * n : (col + 1) * n] += block

        diag = np.diag
        put(a, _L1, _L1, -diag(self._p1))
        put(a, _L1, _L2, eye)
        put(a, _L2, _L2, -diag(self._p2))
        put(a, _L2, _L3, g0)
        put(a, _L3, _L3, -diag(self._p3))
        put(a, _L3, _L4, eye)
        put(a, _L4, _L4, -diag(self._p4))
        put(b, _L4, _DU, j0_inv)
        put(a, _Z1, _Z1, -diag(self._k1))
        put(a, _Z1, _Z2, eye)
        put(a, _Z1, _C2, eye)
        put(b, _Z1, _D2, -eye)
        put(a, _Z2, _Z2, -diag(self._k2))
        put(a, _Z2, _Z1, -eye)
        put(a, _Z2, _Z3, g0)
        put(a, _Z2, _C3, g0)
        put(b, _Z2, _D3, -g0)
        put(a, _Z3, _Z3, -diag(self._k3))
        put(a, _Z3, _Z4, eye)
        put(a, _Z3, _Z2, -g0.T)
        put(a, _Z3, _C4, eye)
        put(b, _Z3, _D4, -eye)
        put(a, _Z4, _Z4, -diag(self._k4))
        if not self._fix_b:
            put(a, _Z4, _Z3, -eye)
        for block, input_block, inv_tau in (
            (_C2, _D2, self._inv_tau2),
            (_C3, _D3, self._inv_tau3),
            (_C4, _D4, self._inv_tau4),
        ):
            put(a, block, block, -diag(inv_tau))
            put(b, block, input_block, diag(inv_tau))
        return a, b

    def _transition_for(self, h: float) -> np.ndarray:
        """``[Ad | Bd]`` for interval h (exact ZOH discretisation), cached for the last h."""
        if h != self._transition_h:
            n_s = self._a_matrix.shape[0]
            n_w = self._b_matrix.shape[1]
            augmented = np.zeros((n_s + n_w, n_s + n_w))
            augmented[:n_s, :n_s] = self._a_matrix
            augmented[:n_s, n_s:] = self._b_matrix
            self._transition = np.ascontiguousarray(scipy.linalg.expm(augmented * h)[:n_s, :])
            self._transition_h = h
        return self._transition

    def _rows_for(self, h: float) -> list[tuple[list[int], list[float]]]:
        """The nonzeros of ``[Ad | Bd]`` row by row (columns ascending), cached for the last h."""
        if h != self._rows_h:
            transition = self._transition_for(h)
            self._rows = [
                (np.flatnonzero(row).tolist(), row[row != 0.0].tolist()) for row in transition
            ]
            self._rows_h = h
            self._advance_rows = _unrolled_matvec(self._rows)
        return self._rows

    def _advance_sequential(self, h: float, x: list[float]) -> list[float]:
        """``[Ad | Bd] x`` with each row summed left to right from 0.0 (the compiled step's order)."""
        self._rows_for(h)
        return self._advance_rows(x)

    def _load_interval(self, h: float) -> None:
        """Hand the kernel the transition and the weights' coefficients for interval h."""
        rows = self._rows_for(h)
        row_start = [0]
        cols: list[int] = []
        vals: list[float] = []
        for row_cols, row_vals in rows:
            cols += row_cols
            vals += row_vals
            row_start.append(len(cols))
        self._kernel.set_interval(row_start, cols, vals, *self._approx.zoh_coefficients(h))
        self._kernel_h = h

    # --------------------------------------------------------------------------------------- public
    @property
    def approximator_kind(self) -> str:
        """``"bss"`` or ``"fuzzy"``."""
        return self._approx.kind

    @property
    def weights_per_approximator(self) -> int:
        """Weights of one approximator: 8 for BSS (n_deg + p_shift + 1), 49 for the 7x7 fuzzy system."""
        return self._approx.size

    @property
    def adaptive_parameter_count(self) -> int:
        """All adapted weights: 2 approximators (f1, f2) per joint x n_joint x weights_per_approximator."""
        return 2 * self.n_joint * self._approx.size

    def reset(self) -> None:
        """Back to the state before the first step (weights at their initial values)."""
        n = self.n_joint
        self._state = [0.0] * (_N_STATE_BLOCKS * n)
        self._initialised = False
        self._held_dt = 0.0
        self._held_inputs = [0.0] * (_N_INPUT_BLOCKS * n)
        self._held_u = [0.0] * n
        self._held_v2 = [0.0] * n
        self._held_v4 = [0.0] * n
        self._last: tuple | None = None
        self._last_reference: tuple | None = None  # (t, q_ref, q_ref_dot) of the compiled step
        self._approx.reset()
        if self._kernel is not None:
            self._kernel.reset()

    def step(self, t: float, measurement: Measurement, dt: float) -> np.ndarray:
        """Torque command [N m] at time t, shape (n_joint,), NOT clamped (the drive clamps).

        See :meth:`step_values` (the same, as a list of floats)."""
        return np.array(self.step_values(t, measurement, dt))

    def step_values(self, t: float, measurement: Measurement, dt: float) -> list[float]:
        """Torque command [N m] at time t as n_joint floats, NOT clamped (the drive clamps).

        ``dt`` is the interval the command will be held for; the controller's states are advanced over
        it at the next call. The first call initialises the command filters at their inputs
        (``x_jc = x_jd``), lambda = z = 0.

        Raises:
            ControllerInputError: non-finite t, dt <= 0 or non-finite, or a measurement entry that is
                non-finite or not of shape (n_joint,).
        """
        if not (isinstance(dt, _NUMBER) and math.isfinite(dt) and dt > 0.0):
            raise ControllerInputError(f"dt must be a finite number > 0, found {dt!r}")
        if not (isinstance(t, _NUMBER) and math.isfinite(t)):
            raise ControllerInputError(f"t must be a finite number, found {t!r}")
        if self._kernel is not None:
            return self._step_native(t, measurement, float(dt))
        n = self.n_joint
        q = _floats(measurement.q, "q", n)
        qd = _floats(measurement.qd, "qd", n)
        qm = _floats(measurement.qm, "qm", n)
        qmd = _floats(measurement.qmd, "qmd", n)
        tau_applied = measurement.tau_applied

        if self._initialised:
            held = self._held_inputs
            if tau_applied is not None:
                tau_applied = _floats(tau_applied, "tau_applied", n)
                u_prev = self._held_u
                du = _DU * n
                for i in range(n):
                    held[du + i] = tau_applied[i] - u_prev[i]
            self._state = self._advance_sequential(self._held_dt, self._state + held)
            self._approx.advance(self._held_dt, self._held_v2, self._held_v4)
        first = not self._initialised
        s = self._state

        q_ref, q_ref_dot = self._reference.value_and_first(t)
        f1_hat, f2_hat = self._approx.estimates(q, qd, qm, qmd, q_ref)
        if self._scaled:
            u, held, v2, v4, record = self._chain_scaled(
                s, first, q, qd, qm, qmd, q_ref, q_ref_dot, f1_hat, f2_hat
            )
        elif self._model:
            u, held, v2, v4, record = self._chain_nominal_model(
                s, first, q, qd, qm, qmd, q_ref, q_ref_dot, f1_hat, f2_hat
            )
        else:
            u, held, v2, v4, record = self._chain_unit_gain(
                s, first, q, qd, qm, qmd, q_ref, q_ref_dot, f1_hat, f2_hat
            )
        if first:
            # Filters start at their inputs (paper-math.md §0 item 7).
            s[_C2 * n : (_C4 + 1) * n] = record[1]
            self._initialised = True
        self._held_inputs = held
        self._held_dt = float(dt)
        self._held_u = u
        self._held_v2 = v2
        self._held_v4 = v4
        self._last = (t, q_ref, q_ref_dot, q, f1_hat, f2_hat, u, s, record)
        return u

    def _step_native(self, t: float, measurement: Measurement, dt: float) -> list[float]:
        """:meth:`step_values` by the compiled kernel (same operations, same order)."""
        kernel = self._kernel
        if self._initialised and self._kernel_h != self._held_dt:
            self._load_interval(self._held_dt)
        q_ref, q_ref_dot = self._reference.value_and_first(t)
        u = kernel.step(
            not self._initialised,
            measurement.q,
            measurement.qd,
            measurement.qm,
            measurement.qmd,
            measurement.tau_applied,
            q_ref,
            q_ref_dot,
        )
        if u is None:  # an entry the kernel cannot take: the Python checks name it
            n = self.n_joint
            for name in ("q", "qd", "qm", "qmd"):
                _floats(getattr(measurement, name), name, n)
            if self._initialised and measurement.tau_applied is not None:
                _floats(measurement.tau_applied, "tau_applied", n)
            raise ControllerInputError(f"measurement must hold {n} finite numbers per entry")
        self._initialised = True
        self._held_dt = dt
        self._last_reference = (t, q_ref, q_ref_dot)
        return u

    def _last_signals(self) -> tuple:
        """(t, q_ref, q_ref_dot, q, f1_hat, f2_hat, u, s, (w, x_c, v), held, theta1, theta2)."""
        if self._kernel is not None:
            if self._last_reference is None:
                raise ControllerError("diagnostics are available only after the first step()")
            t, q_ref, q_ref_dot = self._last_reference
            snap = self._kernel.snapshot()
            q = snap["q"]
            theta1, theta2 = (np.array(rows) for rows in self._kernel.theta())
            return (t, q_ref, q_ref_dot, q, snap["f1_hat"], snap["f2_hat"], snap["u"], snap["state"],
                    (snap["w"], snap["x_c"], snap["v"]), snap["held"], theta1, theta2)
        if self._last is None:
            raise ControllerError("diagnostics are available only after the first step()")
        theta1, theta2 = self._approx.theta_arrays()
        return (*self._last, self._held_inputs, theta1, theta2)

    def _chain_unit_gain(self, s, first, q, qd, qm, qmd, q_ref, q_ref_dot, f1_hat, f2_hat):
        """Steps 1-4 for G0 = J0 = I: one pass per joint (the hot path)."""
        n = self.n_joint
        fix_a = self._fix_a
        held = [0.0] * (4 * n)  # (x2d, x3d, x4d, sat(u) - u) blocks
        x_c = [0.0] * (3 * n)
        w = [0.0] * (4 * n)
        v = [0.0] * (4 * n)
        u = [0.0] * n
        for i, (k1, k2, k3, k4, p1, p2, p3, p4, it2, it3, it4, limit) in enumerate(self._joint_constants):
            l1, l2, l3, l4 = s[i], s[n + i], s[2 * n + i], s[3 * n + i]
            w1 = q[i] - q_ref[i] - l1
            x2d = -k1 * w1 + q_ref_dot[i] - p1 * l1
            x2c = x2d if first else s[8 * n + i]
            w2 = qd[i] - x2c - l2
            x3d = -f1_hat[i] - k2 * w2 - w1 + (x2d - x2c) * it2 - p2 * l2
            x3c = x3d if first else s[9 * n + i]
            w3 = qm[i] - x3c - l3
            x4d = -k3 * w3 - w2 + (x3d - x3c) * it3 - p3 * l3
            x4c = x4d if first else s[10 * n + i]
            w4 = qmd[i] - x4c - l4
            v3 = w3 - s[6 * n + i]
            u_i = -f2_hat[i] - k4 * w4 - (w3 if fix_a else v3) + (x4d - x4c) * it4 - p4 * l4
            sat_u = limit if u_i > limit else (-limit if u_i < -limit else u_i)
            u[i] = u_i
            held[i], held[n + i], held[2 * n + i], held[3 * n + i] = x2d, x3d, x4d, sat_u - u_i
            x_c[i], x_c[n + i], x_c[2 * n + i] = x2c, x3c, x4c
            w[i], w[n + i], w[2 * n + i], w[3 * n + i] = w1, w2, w3, w4
            v[i], v[n + i], v[2 * n + i], v[3 * n + i] = (
                w1 - s[4 * n + i],
                w2 - s[5 * n + i],
                v3,
                w4 - s[7 * n + i],
            )
        return u, held, v[n : 2 * n], v[3 * n :], (w, x_c, v)

    def _chain_scaled(self, s, first, q, qd, qm, qmd, q_ref, q_ref_dot, f1_hat, f2_hat):
        """Steps 1-4 with nominal input gains G0, J0 (matrices: staged passes over the joints)."""
        n = self.n_joint
        consts = self._joint_constants
        held = [0.0] * (4 * n)
        x_c = [0.0] * (3 * n)
        w = [0.0] * (4 * n)
        v = [0.0] * (4 * n)
        a3 = [0.0] * n
        for i, (k1, k2, _k3, _k4, p1, p2, _p3, _p4, it2, _it3, _it4, _lim) in enumerate(consts):
            l1, l2 = s[i], s[n + i]
            w1 = q[i] - q_ref[i] - l1
            x2d = -k1 * w1 + q_ref_dot[i] - p1 * l1
            x2c = x2d if first else s[8 * n + i]
            w2 = qd[i] - x2c - l2
            a3[i] = -f1_hat[i] - k2 * w2 - w1 + (x2d - x2c) * it2 - p2 * l2
            held[i], x_c[i], w[i], w[n + i] = x2d, x2c, w1, w2
        x3d = _matvec(self._g0_inv, a3)
        g0t_w2 = _matvec(self._g0_t, w[n : 2 * n])
        a4 = [0.0] * n
        for i, (_k1, _k2, k3, k4, _p1, _p2, p3, p4, _it2, it3, it4, _lim) in enumerate(consts):
            l3, l4 = s[2 * n + i], s[3 * n + i]
            x3c = x3d[i] if first else s[9 * n + i]
            w3 = qm[i] - x3c - l3
            x4d = -k3 * w3 - g0t_w2[i] + (x3d[i] - x3c) * it3 - p3 * l3
            x4c = x4d if first else s[10 * n + i]
            w4 = qmd[i] - x4c - l4
            v3 = w3 - s[6 * n + i]
            a4[i] = -f2_hat[i] - k4 * w4 - (w3 if self._fix_a else v3) + (x4d - x4c) * it4 - p4 * l4
            held[n + i], held[2 * n + i] = x3d[i], x4d
            x_c[n + i], x_c[2 * n + i] = x3c, x4c
            w[2 * n + i], w[3 * n + i] = w3, w4
            v[i], v[n + i], v[2 * n + i], v[3 * n + i] = (
                w[i] - s[4 * n + i],
                w[n + i] - s[5 * n + i],
                v3,
                w4 - s[7 * n + i],
            )
        u = _matvec(self._j0, a4)
        for i, limit in enumerate(self._limit):
            u_i = u[i]
            held[3 * n + i] = (limit if u_i > limit else (-limit if u_i < -limit else u_i)) - u_i
        return u, held, v[n : 2 * n], v[3 * n :], (w, x_c, v)

    def _chain_nominal_model(self, s, first, q, qd, qm, qmd, q_ref, q_ref_dot, f1_hat, f2_hat):
        """Steps 1-4 of ``"nominal_model"``: the unit-gain chain on x3~ = G0 x3 - H0 x1, x4~ = G0 x4 - H0 x2.

        In these coordinates the nominal plant is x2' = x3~ + f1, x3~' = x4~,
        x4~' = G0 J0^-1 (sat u - B0 x4 - r0 K0 (r0 x3 - x1)) - H0 x2' + G0 f2, so the printed unit-gain
        steps apply unchanged; the torque adds the nominal spring reaction, damping and the motor
        acceleration H0 (x3~ + f1_hat) that keeps the springs' link acceleration (docs/controller.md).
        """
        n = self.n_joint
        g0_qm, h0_q = _matvec(self._g0, qm), _matvec(self._h0, q)
        g0_qmd, h0_qd = _matvec(self._g0, qmd), _matvec(self._h0, qd)
        x3 = [g0_qm[i] - h0_q[i] for i in range(n)]
        x4 = [g0_qmd[i] - h0_qd[i] for i in range(n)]
        a4, held, v2, v4, record = self._chain_unit_gain(
            s, first, q, qd, x3, x4, q_ref, q_ref_dot, f1_hat, f2_hat
        )
        link_accel = [x3[i] + f1_hat[i] for i in range(n)]
        deflection = _matvec(self._r0, qm)
        deflection = [deflection[i] - q[i] for i in range(n)]
        from_control = _matvec(self._torque_of_control, a4)
        from_accel = _matvec(self._torque_of_accel, link_accel)
        damping = _matvec(self._b0, qmd)
        spring = _matvec(self._r0_k0, deflection)
        u = [from_control[i] + from_accel[i] + damping[i] + spring[i] for i in range(n)]
        for i, limit in enumerate(self._limit):
            u_i = u[i]
            held[3 * n + i] = (limit if u_i > limit else (-limit if u_i < -limit else u_i)) - u_i
        return u, held, v2, v4, record

    def log_values(self) -> list[float]:
        """The per-cycle logging subset of :attr:`diagnostics`, flat and cheap to build.

        Per joint, in this order: q_d, e = q − q_d, λ₁, v₁, ‖Θ̂₁‖, ‖Θ̂₂‖ (6·n_joint values).
        """
        if self._kernel is not None:
            if self._last_reference is None:
                raise ControllerError("log values are available only after the first step()")
            return self._kernel.log_values()
        if self._last is None:
            raise ControllerError("log values are available only after the first step()")
        _t, q_ref, _q_ref_dot, q, _f1, _f2, _u, s, (_w, _x_c, v) = self._last
        n = self.n_joint
        norm1, norm2 = self._approx.theta_norms()
        return [
            *q_ref,
            *(q[i] - q_ref[i] for i in range(n)),
            *s[_L1 * n : (_L1 + 1) * n],
            *v[:n],
            *norm1,
            *norm2,
        ]

    @property
    def diagnostics(self) -> Diagnostics:
        """Signals at the last sample (built on access, so logging costs nothing when not used)."""
        t, q_ref, q_ref_dot, q, f1_hat, f2_hat, u, s, (w, x_c, v), held, theta1, theta2 = (
            self._last_signals()
        )
        n = self.n_joint

        def by_joint(flat: list[float], blocks: int) -> np.ndarray:
            return _read_only(np.array(flat, dtype=float).reshape(blocks, n).T.copy())

        x_d = held[: 3 * n]
        sat_u = [held[3 * n + i] + u[i] for i in range(n)]
        return Diagnostics(
            t=float(t),
            q_d=_read_only(np.array(q_ref)),
            q_d_dot=_read_only(np.array(q_ref_dot)),
            e=_read_only(np.array(q) - np.array(q_ref)),
            omega=by_joint(w, 4),
            v=by_joint(v, 4),
            z=by_joint(s[_Z1 * n : (_Z4 + 1) * n], 4),
            lambda_aux=by_joint(s[: (_L4 + 1) * n], 4),
            x_d=by_joint(x_d, 3),
            x_c=by_joint(x_c, 3),
            f1_hat=_read_only(np.array(f1_hat)),
            f2_hat=_read_only(np.array(f2_hat)),
            u=_read_only(np.array(u)),
            sat_u=_read_only(np.array(sat_u)),
            theta1=_read_only(theta1),
            theta2=_read_only(theta2),
            theta1_norm=_read_only(np.linalg.norm(theta1, axis=1)),
            theta2_norm=_read_only(np.linalg.norm(theta2, axis=1)),
        )


def make_controller(params: ControllerParams | None = None, native: bool | None = None) -> Controller:
    """Build a :class:`Controller` from validated parameters (defaults: the paper's values).

    ``native``: None uses the compiled step where it covers the configuration and is installed;
    True requires it (ControllerError if it cannot run); False runs Python.
    """
    return Controller(params if params is not None else ControllerParams(), native=native)
