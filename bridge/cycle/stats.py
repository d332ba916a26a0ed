"""Frame accounting of one side of the cycle (per stream sent / received / lost / corrupted / late),
and the cycle budget (where a host's cycle time goes)."""

from __future__ import annotations

import time
from array import array
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bridge.protocol import layout
from bridge.results.metrics import FOLD_SAMPLES, SampleHistogram

STREAMS = ("command", "feedback", "status", "sync", "config")

_STREAM_OF_MESSAGE = {
    "TorqueCommand": "command",
    "FeedbackLink": "feedback",
    "FeedbackMotor": "feedback",
    "FeedbackFD": "feedback",
    "FeedbackCompact": "feedback",
    "DriveStatus": "status",
    "DriveCounters": "status",
    "Sync": "sync",
    "TorqueLimitConfig": "config",
    "TorqueLimitAck": "config",
}
_STREAM_OF_FUNCTION = {spec.function_code: _STREAM_OF_MESSAGE[spec.name] for spec in layout.MESSAGE_SPECS}


def stream_of_id(arbitration_id: int) -> str:
    """The stream a drive-protocol arbitration id belongs to ('unknown' for foreign ids)."""
    return _STREAM_OF_FUNCTION.get(arbitration_id >> 7, "unknown")


@dataclass
class StreamStats:
    """Frame accounting of one stream (one direction, one message kind, all joints)."""

    sent: int = 0
    received: int = 0
    lost: int = 0
    corrupted: int = 0
    late: int = 0
    stale: int = 0  # older than the receiver's freshness window: rejected
    duplicated: int = 0  # the same frame again (same alive counter, same cycle): never applied twice
    reordered: int = 0  # overtaken by a later frame of its kind and node: arrived after it, never used
    refused: int = 0  # commands to a drive not configured (after a reboot): received, never applied

    def as_dict(self) -> dict[str, int]:
        return {
            "sent": self.sent,
            "received": self.received,
            "lost": self.lost,
            "corrupted": self.corrupted,
            "late": self.late,
            "stale": self.stale,
            "duplicated": self.duplicated,
            "reordered": self.reordered,
            "refused": self.refused,
        }


@dataclass
class SideStats:
    """Everything one side counts: its streams, command latencies and decode errors by type."""

    streams: dict[str, StreamStats] = field(default_factory=lambda: {s: StreamStats() for s in STREAMS})
    # Per command frame, in bounded memory (a buffer of samples folded into a histogram). Appended
    # together: the second folds half a buffer apart from the first, never in the same call.
    latency_us: SampleHistogram = field(default_factory=SampleHistogram)
    release_to_command_us: SampleHistogram = field(
        default_factory=lambda: SampleHistogram(first_fold_at=FOLD_SAMPLES // 2)
    )
    errors: dict[str, int] = field(default_factory=dict)

    def count_corrupted(self, arbitration_id: int, exc: Exception) -> str:
        """Count a frame that failed to decode, by error type and by stream; returns the stream."""
        name = type(exc).__name__
        self.errors[name] = self.errors.get(name, 0) + 1
        stream = stream_of_id(arbitration_id)
        if stream in self.streams:
            self.streams[stream].corrupted += 1
        return stream

    def streams_dict(self) -> dict[str, dict[str, int]]:
        return {name: stream.as_dict() for name, stream in self.streams.items()}


#: The parts of a cycle's CPU time (indices into CycleBudget's accumulators), then the wait.
BUDGET_PARTS = ("physics", "codec", "transport", "bookkeeping", "recording", "wait")
PHYSICS, CODEC, TRANSPORT, BOOKKEEPING, RECORDING, WAIT = range(len(BUDGET_PARTS))


#: What CycleBudget reports per sampled cycle: the parts, then the figures derived from them.
BUDGET_SERIES = (*BUDGET_PARTS, "cpu", "cpu_beyond_physics", "wall", "unattributed")
_ROW = len(BUDGET_PARTS) + 1  # a sampled cycle's row: each part's seconds, then its wall seconds


class CycleBudget:
    """Where one host's cycles go: wall time per part, every ``stride``-th cycle kept for percentiles.

    The host and the two sides call :meth:`lap` at each boundary of their work ("the time since the
    last lap went to this part"); :meth:`end_cycle` closes a cycle. A cycle's ``wall`` is measured on
    its own (cycle start to cycle start), so ``unattributed`` = wall − Σ parts is what no lap covered
    (the loop itself) and can be checked to be ≥ 0. It reads :func:`time.perf_counter` for this
    measurement only; the simulation never sees it. Only every ``stride``-th cycle is measured: on
    the others :meth:`lap` is a no-op function (the ~10 laps of a measured cycle cost ≈ 1-3 µs). The
    stride is 7, prime to the status divider (20) and the counters' 100: a stride of 10 measured the
    status frames' cycles in every other sample and put them into the p50.

    Memory is bounded however long the run: a measured cycle appends one row (its parts and its
    wall time) to a buffer of ``fold_rows`` rows. A full buffer becomes one column per series in
    one numpy batch, each cycle's CPU sum, CPU beyond physics and unattributed time computed from
    its own row (as they were per cycle before); the next measured cycles then fold one column
    each into its :class:`~bridge.results.metrics.SampleHistogram` (≈ 50 µs a cycle, not the
    ≈ 0.5 ms of all ten at once inside one cycle).
    """

    def __init__(self, stride: int = 7, fold_rows: int = 1024) -> None:
        self.stride = stride
        self._clock = time.perf_counter
        self._acc = [0.0] * len(BUDGET_PARTS)
        self._mark = self._clock()
        self._cycle_start: float | None = None
        self._measuring = True
        self.cycles = 0
        self._rows = array("d")  # 56 bytes a measured cycle, at most fold_rows (+ 10) of them
        self._fold_at = fold_rows * _ROW
        self._columns: list[tuple[str, np.ndarray]] = []  # taken from the rows, not folded yet
        self.series = {name: SampleHistogram() for name in BUDGET_SERIES}
        self.lap = self._lap

    def _lap(self, part: int) -> None:
        """The time since the last lap went to ``part`` (one of the BUDGET_PARTS indices)."""
        now = self._clock()
        self._acc[part] += now - self._mark
        self._mark = now

    def end_cycle(self) -> None:
        if not self._measuring and self._cycle_start is not None:
            # An unmeasured cycle ended: only count it, unless the next one is measured (then it
            # starts now, below). Its start and laps were never read.
            self.cycles += 1
            if self.cycles % self.stride:
                return
            self.cycles -= 1  # (counted again below, as for any cycle)
        now = self._clock()
        if self._cycle_start is not None:
            if self._measuring:
                rows = self._rows
                rows.extend(self._acc)
                rows.append(now - self._cycle_start)
                if self._columns:
                    name, values = self._columns.pop()
                    self.series[name].record_block(values)
                elif len(rows) >= self._fold_at:
                    self._take_columns()
            self.cycles += 1
        self._measuring = self.cycles % self.stride == 0
        if self._measuring:
            self._acc = [0.0] * len(BUDGET_PARTS)
            self.lap = self._lap
        else:
            self.lap = _skip_lap
        self._cycle_start = now
        self._mark = now

    def _take_columns(self) -> None:
        """The buffered rows as one column per series, queued for folding."""
        rows = self._rows
        block = np.array(rows, dtype=np.float64).reshape(-1, _ROW) * 1e6
        del rows[:]
        parts = [block[:, i] for i in range(len(BUDGET_PARTS))]
        wall = block[:, len(BUDGET_PARTS)]
        # Summed in the parts' order, as sum() over one cycle's parts did: the same floats.
        cpu = parts[PHYSICS].copy()
        for i in range(len(BUDGET_PARTS)):
            if i not in (PHYSICS, WAIT):
                cpu += parts[i]
        self._columns += [
            *zip(BUDGET_PARTS, parts, strict=True),
            ("cpu", cpu),
            ("cpu_beyond_physics", cpu - parts[PHYSICS]),
            ("wall", wall),
            ("unattributed", wall - (cpu + parts[WAIT])),
        ]

    def fold(self) -> None:
        """Every row and column not folded yet into the series (:meth:`as_dict` does it first)."""
        if self._rows:
            self._take_columns()
        while self._columns:
            name, values = self._columns.pop()
            self.series[name].record_block(values)

    @property
    def cycles_sampled(self) -> int:
        pending = sum(len(values) for name, values in self._columns if name == "wall")
        return len(self.series["wall"]) + pending + len(self._rows) // _ROW

    def as_dict(self) -> dict[str, Any]:
        """Per part p50 / p99 / mean / min (µs), the CPU total (all parts but the wait), the wall time.

        p50 and p99 within the bound of :class:`~bridge.results.metrics.SampleHistogram`; mean and
        min exact.
        """
        self.fold()

        def figures(name: str) -> dict[str, float | None]:
            every = self.series[name].figures()
            return {"p50": every["p50"], "p99": every["p99"], "mean": every["mean"], "min": every["min"]}

        return {
            "stride": self.stride,
            "cycles_sampled": self.cycles_sampled,
            "parts_us": {name: figures(name) for name in BUDGET_PARTS},
            "cpu_us": figures("cpu"),
            "cpu_beyond_physics_us": figures("cpu_beyond_physics"),
            "wall_us": figures("wall"),
            "unattributed_us": figures("unattributed"),
        }


def _skip_lap(part: int) -> None:
    """:meth:`CycleBudget.lap` on a cycle that is not measured."""
