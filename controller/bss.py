"""The q-Bernstein–Schurer–Stancu (BSS) operator and the regressor the controller uses.

Two bases of degree ``m = n_deg + p_shift`` are offered (paper-math.md §1.2, §1.6):

* ``"phillips"`` (default): ``b_{m,k}(x) = [m choose k]_q x^k prod_{s=0}^{m-k-1} (1 - q^s x)``,
  the Phillips q-Bernstein basis. It is a partition of unity for every x and nonnegative on [0, 1].
* ``"paper"``: the paper's printed eq. (5), ``[m choose k]_q x^k (1-x)^{m-k}``. For q != 1 this is NOT a
  partition of unity (for m = 7, q = 0.95 the sum is 0.772278... at x = 0.5). Kept only as a variant.

The operator (for approximating a known f) uses the Stancu nodes ``([k]_q + alpha)/([n]_q + beta)``:
``S(f; q, x) = sum_k f(node_k) b_{m,k}(x)``. In the adaptive controller the node values are replaced by
free weights, so the regressor ``Phi(x) = (b_{m,0}(x), ..., b_{m,m}(x))`` does not depend on alpha, beta.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable
from typing import Literal

import numpy as np

from controller.errors import OperatorParameterError
from controller.qcalculus import check_nonnegative_int, check_q, q_binomial, q_integer

BasisName = Literal["phillips", "paper"]
BASIS_NAMES: tuple[str, ...] = ("phillips", "paper")


def _check_basis(basis: str) -> str:
    if basis not in BASIS_NAMES:
        raise OperatorParameterError(f"basis must be one of {BASIS_NAMES}, found {basis!r}")
    return basis


def _check_stancu(alpha_st: float, beta_st: float) -> tuple[float, float]:
    for name, value in (("alpha_st", alpha_st), ("beta_st", beta_st)):
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
            raise OperatorParameterError(f"{name} must be a finite real number, found {value!r}")
    if not 0.0 <= alpha_st <= beta_st:
        raise OperatorParameterError(
            f"Stancu parameters must satisfy 0 <= alpha_st <= beta_st, found alpha_st={alpha_st}, "
            f"beta_st={beta_st}"
        )
    return float(alpha_st), float(beta_st)


def q_binomial_row(m: int, q: float) -> np.ndarray:
    """All Gaussian coefficients ``[m choose k]_q`` for k = 0..m."""
    return np.array([q_binomial(m, k, q) for k in range(m + 1)])


def phillips_basis(m: int, q: float, x: float | np.ndarray) -> np.ndarray:
    """Phillips q-Bernstein basis of degree m at x; shape ``x.shape + (m+1,)``.

    ``b_{m,k}(x) = [m choose k]_q x^k prod_{s=0}^{m-k-1} (1 - q^s x)``.
    """
    m = check_nonnegative_int(m, "m")
    q = check_q(q)
    x = np.asarray(x, dtype=float)
    coeffs = q_binomial_row(m, q)
    # partial[..., j] = prod_{s<j} (1 - q^s x), j = 0..m
    factors = 1.0 - np.power(q, np.arange(m))[None, :] * x.reshape(-1, 1)
    partial = np.ones((x.size, m + 1))
    if m > 0:
        np.cumprod(factors, axis=1, out=partial[:, 1:])
    powers = x.reshape(-1, 1) ** np.arange(m + 1)
    basis = coeffs * powers * partial[:, ::-1]
    return basis.reshape((*x.shape, m + 1))


def paper_basis(m: int, q: float, x: float | np.ndarray) -> np.ndarray:
    """The paper's printed eq. (5) basis ``[m choose k]_q x^k (1-x)^{m-k}``; not a partition of unity."""
    m = check_nonnegative_int(m, "m")
    q = check_q(q)
    x = np.asarray(x, dtype=float)
    k = np.arange(m + 1)
    xx = x.reshape(-1, 1)
    basis = q_binomial_row(m, q) * xx**k * (1.0 - xx) ** (m - k)
    return basis.reshape((*x.shape, m + 1))


def stancu_nodes(n_deg: int, p_shift: int, q_par: float, alpha_st: float, beta_st: float) -> np.ndarray:
    """Nodes ``([k]_q + alpha)/([n]_q + beta)``, k = 0..n+p, at which the operator samples f."""
    n_deg, p_shift, q_par = _check_degree(n_deg, p_shift, q_par)
    alpha_st, beta_st = _check_stancu(alpha_st, beta_st)
    denominator = q_integer(n_deg, q_par) + beta_st
    return np.array([(q_integer(k, q_par) + alpha_st) / denominator for k in range(n_deg + p_shift + 1)])


def _check_degree(n_deg: int, p_shift: int, q_par: float) -> tuple[int, int, float]:
    n_deg = check_nonnegative_int(n_deg, "n_deg")
    if n_deg < 1:
        raise OperatorParameterError(f"n_deg must be an integer >= 1, found {n_deg}")
    p_shift = check_nonnegative_int(p_shift, "p_shift")
    return n_deg, p_shift, check_q(q_par)


class BssOperator:
    """The q-Bernstein–Schurer–Stancu operator ``S^{(alpha,beta)}_{n,p}(f; q, x)``.

    Args:
        n_deg: degree n (>= 1).
        p_shift: Schurer shift p (>= 0); the basis degree is ``m = n_deg + p_shift``.
        q_par: q-parameter (> 0); q = 1 gives the classical Bernstein–Schurer–Stancu operator.
        alpha_st, beta_st: Stancu parameters, ``0 <= alpha_st <= beta_st``.
        basis: ``"phillips"`` (default, partition of unity) or ``"paper"`` (printed eq. (5)).

    Raises:
        OperatorParameterError: on any invalid parameter.
    """

    def __init__(
        self,
        n_deg: int = 5,
        p_shift: int = 2,
        q_par: float = 0.95,
        alpha_st: float = 0.5,
        beta_st: float = 1.0,
        basis: BasisName = "phillips",
    ) -> None:
        self.n_deg, self.p_shift, self.q_par = _check_degree(n_deg, p_shift, q_par)
        self.alpha_st, self.beta_st = _check_stancu(alpha_st, beta_st)
        self.basis_name = _check_basis(basis)
        self.degree = self.n_deg + self.p_shift
        self.nodes = stancu_nodes(self.n_deg, self.p_shift, self.q_par, self.alpha_st, self.beta_st)

    @property
    def size(self) -> int:
        """Number of basis functions (= weights of one approximator), ``n_deg + p_shift + 1``."""
        return self.degree + 1

    def basis(self, x: float | np.ndarray) -> np.ndarray:
        """Basis values at x, shape ``x.shape + (size,)``."""
        if self.basis_name == "phillips":
            return phillips_basis(self.degree, self.q_par, x)
        return paper_basis(self.degree, self.q_par, x)

    def apply(self, f: Callable[[np.ndarray], np.ndarray], x: float | np.ndarray) -> np.ndarray:
        """``S(f; q, x) = sum_k f(node_k) b_{m,k}(x)``; f is called once on the node array."""
        node_values = np.asarray(f(self.nodes), dtype=float)
        if node_values.shape != self.nodes.shape:
            raise OperatorParameterError(
                f"f must map the node array of shape {self.nodes.shape} to the same shape, "
                f"found {node_values.shape}"
            )
        return self.basis(x) @ node_values


class BssRegressor:
    """The controller's regressor Phi, vectorised over joints, with constants precomputed.

    The argument of Phi is mapped into [0, 1]: ``xbar = (s + offset) / scale``, clipped to [0, 1] when
    ``clip`` is true (paper-math.md §0 item 2, §2 item 12). ``evaluate`` is the array API; the
    controller's hot path uses :meth:`basis_list` (plain floats, no allocation of numpy arrays).
    """

    def __init__(self, operator: BssOperator, offset: float = 1.2, scale: float = 2.4, clip: bool = True):
        if not (math.isfinite(offset) and math.isfinite(scale)) or scale == 0.0:
            raise OperatorParameterError(
                f"regressor argument mapping needs finite offset and nonzero finite scale, "
                f"found offset={offset}, scale={scale}"
            )
        self.operator = operator
        self.offset = float(offset)
        self.scale = float(scale)
        self.clip = bool(clip)
        self.size = operator.size
        m = operator.degree
        self._m = m
        self._coeffs = q_binomial_row(m, operator.q_par).tolist()
        self._q_powers = [operator.q_par**s for s in range(m)]
        self._phillips = operator.basis_name == "phillips"

    def argument(self, s: float | np.ndarray) -> np.ndarray:
        """The mapped argument ``xbar`` in [0, 1] (if clipping)."""
        xbar = (np.asarray(s, dtype=float) + self.offset) / self.scale
        return np.clip(xbar, 0.0, 1.0) if self.clip else xbar

    def evaluate(self, s: float | np.ndarray) -> np.ndarray:
        """Phi at the (unmapped) signal values s (one per joint), shape ``s.shape + (size,)``."""
        return self.operator.basis(self.argument(s))

    def basis_list(self, s: float) -> list[float]:
        """Phi at one unmapped scalar s as a list of floats (hot path of the controller)."""
        x = (s + self.offset) / self.scale
        if self.clip:
            x = 0.0 if x < 0.0 else (1.0 if x > 1.0 else x)
        m = self._m
        coeffs = self._coeffs
        tail = [1.0] * (m + 1)  # tail[j] = prod_{s<j}(1 - q^s x) (phillips) or (1-x)^j (paper)
        acc = 1.0
        if self._phillips:
            q_powers = self._q_powers
            for j in range(m):
                acc *= 1.0 - q_powers[j] * x
                tail[j + 1] = acc
        else:
            one_minus_x = 1.0 - x
            for j in range(m):
                acc *= one_minus_x
                tail[j + 1] = acc
        out = [0.0] * (m + 1)
        x_power = 1.0
        for k in range(m + 1):
            out[k] = coeffs[k] * x_power * tail[m - k]
            x_power *= x
        return out
