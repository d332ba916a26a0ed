"""Frame accounting of one side of the cycle (per stream sent / received / lost / corrupted / late),
and the cycle budget (where a host's cycle time goes)."""

from __future__ import annotations

import math
import time
from array import array
from dataclasses import dataclass, field
from typing import Any

from bridge.protocol import layout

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
    # 8 bytes a sample (a list costs 32): the one per-frame series a host keeps in memory.
    latency_us: array = field(default_factory=lambda: array("d"))
    release_to_command_us: array = field(default_factory=lambda: array("d"))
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
    """

    def __init__(self, stride: int = 7) -> None:
        self.stride = stride
        self._clock = time.perf_counter
        self._acc = [0.0] * len(BUDGET_PARTS)
        self._mark = self._clock()
        self._cycle_start: float | None = None
        self._measuring = True
        self.cycles = 0
        # 8 bytes per part per kept cycle: ~5 bytes a cycle at stride 10.
        self.samples = [array("d") for _ in BUDGET_PARTS]
        self.wall_us = array("d")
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
                for samples, seconds in zip(self.samples, self._acc, strict=True):
                    samples.append(seconds * 1e6)
                self.wall_us.append((now - self._cycle_start) * 1e6)
            self.cycles += 1
        self._measuring = self.cycles % self.stride == 0
        if self._measuring:
            self._acc = [0.0] * len(BUDGET_PARTS)
            self.lap = self._lap
        else:
            self.lap = _skip_lap
        self._cycle_start = now
        self._mark = now

    def as_dict(self) -> dict[str, Any]:
        """Per part p50 / p99 / mean / min (µs), the CPU total (all parts but the wait), the wall time."""

        def figures(values: Any) -> dict[str, float | None]:
            if not len(values):
                return {"p50": None, "p99": None, "mean": None, "min": None}
            ordered = sorted(values)
            pick = lambda q: ordered[min(len(ordered) - 1, max(0, math.ceil(q * len(ordered)) - 1))]  # noqa: E731
            mean = math.fsum(ordered) / len(ordered)
            return {"p50": pick(0.50), "p99": pick(0.99), "mean": mean, "min": ordered[0]}

        n = len(self.wall_us)
        cpu = [sum(self.samples[p][i] for p in range(len(BUDGET_PARTS)) if p != WAIT) for i in range(n)]
        attributed = [cpu[i] + self.samples[WAIT][i] for i in range(n)]
        return {
            "stride": self.stride,
            "cycles_sampled": n,
            "parts_us": {name: figures(self.samples[i]) for i, name in enumerate(BUDGET_PARTS)},
            "cpu_us": figures(cpu),
            "cpu_beyond_physics_us": figures([cpu[i] - self.samples[PHYSICS][i] for i in range(n)]),
            "wall_us": figures(self.wall_us),
            "unattributed_us": figures([self.wall_us[i] - attributed[i] for i in range(n)]),
        }


def _skip_lap(part: int) -> None:
    """:meth:`CycleBudget.lap` on a cycle that is not measured."""
