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
    """Fixed columns, rows appended into preallocated float blocks.

    Storage grows by whole blocks of ``capacity`` rows and never copies what is already recorded
    while rows are appended: a run that doubled (and copied) one array stalled the realtime loop
    for milliseconds at rows 4096, 8192, 16384, … (16384 rows × 23 columns is a 3 MB copy plus
    the page faults of a fresh 6 MB array), enough to trip the 20 ms drive watchdog. The blocks are
    joined into one array the first time the data is read.
    """

    def __init__(self, columns: Sequence[str], capacity: int = 1024) -> None:
        if len(set(columns)) != len(columns):
            raise ValueError(f"duplicate column names in {list(columns)}")
        self.columns = list(columns)
        self._index = {name: i for i, name in enumerate(self.columns)}
        self._block_rows = max(capacity, 1)
        self._blocks = [self._new_block()]
        self._current = self._blocks[0]
        self._used = 0  # rows filled in the current (last) block
        self.rows = 0

    def _new_block(self) -> np.ndarray:
        return np.full((self._block_rows, len(self.columns)), np.nan)

    def append(self, values: Iterable[float]) -> None:
        if self._used == self._current.shape[0]:
            self._current = self._new_block()
            self._blocks.append(self._current)
            self._used = 0
        self._current[self._used] = values if type(values) is list else list(values)
        self._used += 1
        self.rows += 1

    def _joined(self) -> np.ndarray:
        """All blocks as one array (joined once; appending afterwards continues in it or new blocks)."""
        if len(self._blocks) > 1:
            joined = np.concatenate(self._blocks)
            self._blocks = [joined]
            self._current = joined
            self._used = self.rows
        return self._blocks[0]

    def column(self, name: str) -> np.ndarray:
        return self._joined()[: self.rows, self._index[name]]

    def columns_matching(self, prefix: str) -> np.ndarray:
        """The (rows, n) block of columns named ``prefix[1]``, ``prefix[2]``, …"""
        names = [c for c in self.columns if c.startswith(prefix + "[")]
        return self._joined()[: self.rows, [self._index[c] for c in names]]

    @property
    def data(self) -> np.ndarray:
        return self._joined()[: self.rows]

    def write_csv(self, path: Path) -> Path:
        with path.open("w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(self.columns)
            for row in self.data:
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


def load_record(path: Path) -> ColumnRecorder | None:
    """A recorder back from its CSV, or None when the file was never written."""
    if not path.is_file():
        return None
    header, data = read_csv(path)
    record = ColumnRecorder(header, capacity=max(1, len(data)))
    for row in data:
        record.append(row.tolist())
    return record
