"""Column recorders: one row per control step, preallocated, written as CSV even after a failure.

Every row is keyed by the cycle number ``k`` and the simulation time ``t``; wall-clock stamps are
extra columns, never the key (docs/results.md).
"""

from __future__ import annotations

import csv
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np


class ColumnRecorder:
    """Fixed columns, rows appended into a preallocated float array that grows by doubling."""

    def __init__(self, columns: Sequence[str], capacity: int = 1024) -> None:
        if len(set(columns)) != len(columns):
            raise ValueError(f"duplicate column names in {list(columns)}")
        self.columns = list(columns)
        self._index = {name: i for i, name in enumerate(self.columns)}
        self._data = np.full((max(capacity, 1), len(self.columns)), np.nan)
        self.rows = 0

    def append(self, values: Iterable[float]) -> None:
        if self.rows == self._data.shape[0]:
            grown = np.full((2 * self._data.shape[0], len(self.columns)), np.nan)
            grown[: self.rows] = self._data
            self._data = grown
        self._data[self.rows] = values if type(values) is list else list(values)
        self.rows += 1

    def column(self, name: str) -> np.ndarray:
        return self._data[: self.rows, self._index[name]]

    def columns_matching(self, prefix: str) -> np.ndarray:
        """The (rows, n) block of columns named ``prefix[1]``, ``prefix[2]``, …"""
        names = [c for c in self.columns if c.startswith(prefix + "[")]
        return self._data[: self.rows, [self._index[c] for c in names]]

    @property
    def data(self) -> np.ndarray:
        return self._data[: self.rows]

    def write_csv(self, path: Path) -> Path:
        with path.open("w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(self.columns)
            for row in self._data[: self.rows]:
                writer.writerow(repr(float(v)) for v in row)
        return path


def joint_columns(prefix: str, n_joint: int) -> list[str]:
    return [f"{prefix}[{i}]" for i in range(1, n_joint + 1)]


def read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    """Columns and a float array back from a CSV written by :meth:`ColumnRecorder.write_csv`."""
    with path.open(newline="") as handle:
        reader = csv.reader(handle)
        header = next(reader)
        rows = [[float(v) for v in row] for row in reader]
    return header, np.asarray(rows, dtype=float).reshape(len(rows), len(header))
