"""Frame accounting of one side of the cycle: per stream sent / received / lost / corrupted / late."""

from __future__ import annotations

from array import array
from dataclasses import dataclass, field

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

    def as_dict(self) -> dict[str, int]:
        return {
            "sent": self.sent,
            "received": self.received,
            "lost": self.lost,
            "corrupted": self.corrupted,
            "late": self.late,
            "stale": self.stale,
        }


@dataclass
class SideStats:
    """Everything one side counts: its streams, command latencies and decode errors by type."""

    streams: dict[str, StreamStats] = field(default_factory=lambda: {s: StreamStats() for s in STREAMS})
    # 8 bytes a sample (a list costs 32): the one per-frame series a host keeps in memory.
    latency_us: array = field(default_factory=lambda: array("d"))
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
