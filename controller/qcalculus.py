"""q-calculus: q-integers, q-factorials and Gaussian q-binomial coefficients.

Definitions (paper-math.md §1.1): ``[k]_q = sum_{j=0}^{k-1} q^j`` (= (1-q^k)/(1-q) for q != 1, = k for
q = 1), ``[k]_q! = [1]_q ... [k]_q`` with ``[0]_q! = 1``, and ``[m choose k]_q = [m]_q! / ([k]_q! [m-k]_q!)``.
The sum form is used because it is exact at q = 1 and has no 0/0 near it.
"""

from __future__ import annotations

import math
import numbers

from controller.errors import OperatorParameterError


def check_q(q: float) -> float:
    """Return q as a float, or raise :class:`OperatorParameterError` unless 0 < q < inf."""
    if isinstance(q, bool) or not isinstance(q, numbers.Real):
        raise OperatorParameterError(f"q must be a real number > 0, found {q!r}")
    q = float(q)
    if not math.isfinite(q) or q <= 0.0:
        raise OperatorParameterError(f"q must be a finite real number > 0, found {q!r}")
    return q


def check_nonnegative_int(value: int, name: str) -> int:
    """Return value as an int, or raise :class:`OperatorParameterError` unless it is an integer >= 0."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise OperatorParameterError(f"{name} must be an integer >= 0, found {value!r}")
    if value < 0:
        raise OperatorParameterError(f"{name} must be an integer >= 0, found {value}")
    return int(value)


def q_integer(k: int, q: float) -> float:
    """q-integer ``[k]_q = 1 + q + ... + q^(k-1)`` (``[0]_q = 0``)."""
    k = check_nonnegative_int(k, "k")
    q = check_q(q)
    return math.fsum(q**j for j in range(k))


def q_factorial(k: int, q: float) -> float:
    """q-factorial ``[k]_q! = [1]_q [2]_q ... [k]_q`` (``[0]_q! = 1``)."""
    k = check_nonnegative_int(k, "k")
    q = check_q(q)
    result = 1.0
    for j in range(1, k + 1):
        result *= q_integer(j, q)
    return result


def q_binomial(m: int, k: int, q: float) -> float:
    """Gaussian q-binomial coefficient ``[m choose k]_q``; 0 when k > m."""
    m = check_nonnegative_int(m, "m")
    k = check_nonnegative_int(k, "k")
    q = check_q(q)
    if k > m:
        return 0.0
    return q_factorial(m, q) / (q_factorial(k, q) * q_factorial(m - k, q))
