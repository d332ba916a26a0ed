"""Column recorders: one row per control step, preallocated, written as CSV even after a failure.

Every row is keyed by the cycle number ``k`` and the simulation time ``t``; wall-clock stamps are
extra columns, never the key (docs/results.md).

In memory (the in-process loop, ``fjr compare``) a recorder keeps every row. Streamed
(:meth:`ColumnRecorder.stream_to`, the hosts) it keeps only the block being filled: full blocks —
and at least every second a partial one — go to a record-writing process (bridge.results.spool)
that appends them to the CSV as whole lines, so memory stays flat over hours and a killed process
loses at most the last second.
"""

from __future__ import annotations

import csv
import queue
import struct
import threading
import time
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from bridge.results.spool import Spool

#: A streamed recorder hands its rows to the writer at least this often (seconds of wall time).
STREAM_FLUSH_S = 1.0
#: How many appends pass between two looks at the clock (a clock read per row would be waste).
_CLOCK_EVERY_ROWS = 64


class _CsvStream:
    """Hands blocks of rows to a :class:`~bridge.results.spool.Spool` from a thread of its own.

    The spool process formats them and appends whole lines to the CSV; the pipe write of the raw
    floats is all this process pays (and it releases the interpreter lock while it waits).
    """

    def __init__(self, path: Path, columns: Sequence[str], spool: Spool | None) -> None:
        self.path = path
        self.own_spool = spool is None
        self.spool = spool if spool is not None else Spool()
        self.key = self.spool.new_key()
        self.spool.send(("csv_open", self.key, str(path), list(columns)))
        self._blocks: queue.Queue[np.ndarray | None] = queue.Queue()
        # Blocks come back once sent: reused, a fresh 0.7 MB block (and its page faults) is not paid
        # in the cycle loop every second. get_nowait only: no timed wait on a SimpleQueue.
        self.free: queue.SimpleQueue[np.ndarray] = queue.SimpleQueue()
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._send, name=f"csv-{path.name}", daemon=True)
        self._thread.start()

    def put(self, rows: np.ndarray) -> None:
        self._blocks.put(rows)

    def _send(self) -> None:
        try:
            while (rows := self._blocks.get()) is not None:
                block = np.ascontiguousarray(rows, dtype=np.float64)
                self.spool.send(("csv_rows", self.key), memoryview(block).cast("B"))
                if rows.base is not None and rows.base.shape[0] > 0:
                    self.free.put(rows.base)
        except BaseException as exc:  # reported by close(), never lost silently
            self.error = exc

    def close(self) -> None:
        self._blocks.put(None)
        self._thread.join()
        if self.error is not None:
            raise OSError(f"{self.path}: writing the record failed: {self.error}") from self.error
        self.spool.send(("csv_close", self.key))
        if self.own_spool:
            self.spool.close()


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
        # A row goes into the block as raw doubles (struct.pack_into: ~2x cheaper than assigning a
        # list to a numpy row, which converts it element by element through numpy's machinery).
        self._row = struct.Struct(f"={len(self.columns)}d")
        self._blocks = [self._new_block()]
        self._use(self._blocks[0])
        self._used = 0  # rows filled in the current (last) block
        self.rows = 0
        self._stream: _CsvStream | None = None
        self._handed_at = 0.0

    def stream_to(self, path: Path, spool: Spool | None = None) -> ColumnRecorder:
        """Write rows to ``path`` as they come and keep none in memory (call before the first row).

        ``spool``: the record-writing process to use (a host's); default: one of its own.
        """
        if self.rows:
            raise ValueError(f"stream_to({path}): the recorder already holds {self.rows} rows")
        self._stream = _CsvStream(path, self.columns, spool)
        self._handed_at = time.monotonic()
        return self

    @property
    def stream_key(self) -> int:
        """The key of this record's CSV in its spool (a recording subscribes to it)."""
        if self._stream is None:
            raise RuntimeError("the record is not streamed")
        return self._stream.key

    @property
    def streaming(self) -> bool:
        return self._stream is not None

    def _hand_over(self) -> None:
        """Streamed: give the filled rows to the writer and go on in a sent (or a fresh) block."""
        if self._used:
            self._stream.put(self._current[: self._used])
            try:
                self._use(self._stream.free.get_nowait())
            except queue.Empty:
                self._use(self._new_block())
        self._blocks = [self._current]
        self._used = 0
        self._handed_at = time.monotonic()

    def close(self) -> Path | None:
        """Streamed: write what is left, wait for the writer, close the file; returns its path."""
        if self._stream is None:
            return None
        stream, self._stream = self._stream, None
        if self._used:
            stream.put(self._current[: self._used])
        self._used = 0
        stream.close()
        return stream.path

    def _new_block(self) -> np.ndarray:
        return np.full((self._block_rows, len(self.columns)), np.nan)

    def _use(self, block: np.ndarray) -> None:
        """Append into ``block`` from now on (C-contiguous float64, ``columns`` wide)."""
        self._current = block
        self._current_bytes = memoryview(block).cast("B")

    def append(self, values: Iterable[float]) -> None:
        if self._used == len(self._current):  # full (a joined block may be longer than capacity)
            if self._stream is not None:
                self._hand_over()
            else:
                self._use(self._new_block())
                self._blocks.append(self._current)
                self._used = 0
        try:
            self._row.pack_into(self._current_bytes, self._used * self._row.size, *values)
        except struct.error as exc:
            raise ValueError(f"a row of {len(self.columns)} numbers was expected: {exc}") from None
        self._used += 1
        self.rows += 1
        if (
            self._stream is not None
            and self.rows % _CLOCK_EVERY_ROWS == 0
            and time.monotonic() - self._handed_at >= STREAM_FLUSH_S
        ):
            self._hand_over()

    def _joined(self) -> np.ndarray:
        """All blocks as one array (joined once; appending afterwards continues in it or new blocks)."""
        if self._stream is not None:
            raise RuntimeError(f"the rows are streamed to {self._stream.path}; read that file")
        if len(self._blocks) > 1:
            joined = np.concatenate(self._blocks)
            self._blocks = [joined]
            self._use(joined)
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
    """Columns and a float array back from a CSV written by :meth:`ColumnRecorder.write_csv`.

    A last line cut short (the disk filled up, or power went, in the middle of a write) is left out;
    any other malformed line is an error naming the file and the line.
    """
    with path.open(newline="") as handle:
        text = handle.read()
    # A line without its line end was cut in its write, even if its numbers parse ("0.12" of "0.125").
    lines = list(csv.reader(text.splitlines() if text.endswith("\n") else text.splitlines()[:-1]))
    if not lines:
        raise ValueError(f"{path}: empty record (no header)")
    header, body = lines[0], lines[1:]
    rows = []
    for number, row in enumerate(body, start=2):
        try:
            values = [float(v) for v in row]
        except ValueError:
            values = []
        if len(values) != len(header):
            if number == len(lines):
                break  # torn last line
            raise ValueError(f"{path} line {number}: expected {len(header)} numbers, found {row[:4]}...")
        rows.append(values)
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
