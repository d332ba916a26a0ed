"""The one percentile definition (nearest rank, docs/results.md), checked on hand-worked tables."""

from __future__ import annotations

import numpy as np
import pytest

from bridge.results.metrics import percentile, percentiles


@pytest.mark.parametrize(
    ("values", "p", "expected"),
    [
        (list(range(1, 101)), 99, 99),  # rank ceil(0.99 * 100) = 99
        (list(range(1, 101)), 50, 50),
        (list(range(1, 11)), 99, 10),  # rank ceil(9.9) = 10: the largest sample
        (list(range(1, 11)), 50, 5),
        ([3.0, 1.0, 2.0], 50, 2.0),  # unsorted input; rank ceil(1.5) = 2
        ([7.5], 99, 7.5),
        ([10.0, 20.0], 50, 10.0),  # never an interpolated 15
        (list(range(1, 201)), 99, 198),  # rank 198
        ([0.0, 0.0, 0.0, 100.0], 99, 100.0),
        ([1.0, 2.0, 3.0, 4.0], 0, 1.0),  # rank floored at 1: the smallest
    ],
)
def test_nearest_rank(values: list[float], p: float, expected: float) -> None:
    assert percentile(values, p) == expected


def test_percentile_is_an_observed_sample() -> None:
    rng = np.random.default_rng(7)
    values = rng.exponential(50.0, size=997)
    for p in (50, 90, 99, 99.9):
        assert percentile(values, p) in set(values.tolist())
        # numpy's own nearest-rank method ("inverted_cdf") is the independent reference
        assert percentile(values, p) == float(np.percentile(values, p, method="inverted_cdf"))


def test_percentiles_of_nothing_are_null() -> None:
    assert percentiles([]) == {"p50": None, "p99": None, "p99.9": None, "max": None, "count": 0}
    assert percentiles([2.0, 1.0]) == {"p50": 1.0, "p99": 2.0, "p99.9": 2.0, "max": 2.0, "count": 2}
