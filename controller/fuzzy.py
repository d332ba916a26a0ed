"""Normalised Gaussian fuzzy basis functions (the paper's comparison approximator).

Singleton fuzzifier, product inference, centre-average defuzzifier (Wang-type fuzzy basis functions,
paper-math.md §5): with membership functions ``mu_a(x_a) = exp(-((x_a - c_a)/w_a)^2)`` on each of two
inputs, rule l = (j, k) fires with ``mu_1j(x_1) mu_2k(x_2)`` and
``xi_l(x) = mu_1j(x_1) mu_2k(x_2) / sum_{j,k} mu_1j(x_1) mu_2k(x_2)``.
The normaliser factorises: ``sum_{j,k} mu_1j mu_2k = (sum_j mu_1j)(sum_k mu_2k)``.
7 sets per input give 49 rules, i.e. 49 weights per approximator.
"""

from __future__ import annotations

import math

import numpy as np

from controller.errors import OperatorParameterError


class FuzzyBasis:
    """Gaussian fuzzy basis on two inputs; centres and widths per input.

    Args:
        centres_1, centres_2: membership-function centres of input 1 and input 2.
        width_1, width_2: Gaussian widths w (> 0) of input 1 and input 2.
    """

    def __init__(self, centres_1: list[float], centres_2: list[float], width_1: float, width_2: float):
        for name, centres in (("centres_1", centres_1), ("centres_2", centres_2)):
            if len(centres) < 1 or not all(math.isfinite(c) for c in centres):
                raise OperatorParameterError(
                    f"{name} must be a non-empty list of finite numbers, found {centres}"
                )
        for name, width in (("width_1", width_1), ("width_2", width_2)):
            if not (math.isfinite(width) and width > 0.0):
                raise OperatorParameterError(f"{name} must be a finite number > 0, found {width}")
        self.centres_1 = np.asarray(centres_1, dtype=float)
        self.centres_2 = np.asarray(centres_2, dtype=float)
        self.width_1 = float(width_1)
        self.width_2 = float(width_2)
        self.size = self.centres_1.size * self.centres_2.size

    def evaluate(self, x1: float | np.ndarray, x2: float | np.ndarray) -> np.ndarray:
        """xi at inputs (x1, x2) (arrays of equal shape), shape ``x1.shape + (size,)``."""
        x1 = np.asarray(x1, dtype=float)
        x2 = np.asarray(x2, dtype=float)
        d_1 = ((x1[..., None] - self.centres_1) / self.width_1) ** 2
        d_2 = ((x2[..., None] - self.centres_2) / self.width_2) ** 2
        # Shifting by the smallest distance cancels in the normalisation and keeps far-out inputs
        # from underflowing every membership to 0 (which would give 0/0).
        mu_1 = np.exp(-(d_1 - d_1.min(axis=-1, keepdims=True)))
        mu_2 = np.exp(-(d_2 - d_2.min(axis=-1, keepdims=True)))
        rules = mu_1[..., :, None] * mu_2[..., None, :]
        rules = rules.reshape((*x1.shape, self.size))
        return rules / rules.sum(axis=-1, keepdims=True)
