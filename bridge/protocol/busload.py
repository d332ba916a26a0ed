"""Worst-case CAN bus load of the drive protocol for N joints at a control rate.

Frame lengths (bits, 11-bit identifiers, interframe space included):

* classic CAN: ``47 + 8n`` without stuffing; worst case adds ``floor((34 + 8n - 1) / 4)`` stuff bits over
  the 34 + 8n stuffable bits (SOF..CRC), i.e. ``55 + 10n`` for n = 0 and n = 8
  (Davis et al., Real-Time Systems 35 (2007); the formula used by linux-can canframelen.h).
* CAN FD with bit-rate switch (ISO 11898-1:2015 frame layout):
  arbitration phase at the nominal rate: SOF, ID 11, RRS, IDE, FDF, res, BRS = 17 bits + up to 4 dynamic
  stuff bits, and the tail CRC delimiter, ACK 2, EOF 7, IFS 3 = 13 bits;
  data phase at the data rate: ESI, DLC 4, 8n data, the remaining dynamic stuff bits
  ``floor((22 + 8n - 1) / 4) - 4``, stuff count 4, CRC 17 (n <= 16) or 21, and the fixed stuff bits
  ``ceil((4 + crc) / 4)``. Payloads are padded to the next valid FD length (12, 16, 20, ...).

Message rates per control cycle: Sync once, TorqueCommand and Feedback once per joint (the feedback
layout decides the frames: one FeedbackCompact, FeedbackLink + FeedbackMotor, or one FeedbackFD),
DriveStatus once per joint every ``status_divider`` cycles (default 20: a 50 Hz heartbeat at 1 kHz) and
DriveCounters every ``counters_divider`` cycles. TorqueLimitConfig/Ack are event-driven and not counted.
All DLCs come from the DBC-verified layout in bridge.protocol.layout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from . import layout

warn_threshold_percent = 70.0
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def classic_frame_bits(payload_bytes: int, worst_case: bool = True) -> int:
    """Bits on the wire of one classic CAN frame with an 11-bit id (IFS included)."""
    if not 0 <= payload_bytes <= 8:
        raise ValueError(f"payload_bytes: expected 0..8 for classic CAN, found {payload_bytes}")
    stuffable = 34 + 8 * payload_bytes
    return 47 + 8 * payload_bytes + ((stuffable - 1) // 4 if worst_case else 0)


def fd_padded_length(payload_bytes: int) -> int:
    """Smallest valid CAN FD payload length >= ``payload_bytes``."""
    for length in FD_LENGTHS:
        if length >= payload_bytes:
            return length
    raise ValueError(f"payload_bytes: expected 0..64 for CAN FD, found {payload_bytes}")


def fd_frame_bits(payload_bytes: int, worst_case: bool = True) -> tuple[int, int]:
    """(arbitration-phase bits, data-phase bits) of one CAN FD frame with BRS and an 11-bit id."""
    n = fd_padded_length(payload_bytes)
    crc_bits = 17 if n <= 16 else 21
    fixed_stuff = math.ceil((4 + crc_bits) / 4)
    arbitration_stuff = (17 - 1) // 4 if worst_case else 0
    data_stuff = ((17 + 5 + 8 * n - 1) // 4 - (17 - 1) // 4) if worst_case else 0
    nominal = 17 + arbitration_stuff + 13
    data = 1 + 4 + 8 * n + data_stuff + 4 + crc_bits + fixed_stuff
    return nominal, data


@dataclass(frozen=True, slots=True)
class FrameLoad:
    """Contribution of one message type to the bus load."""

    name: str
    payload_bytes: int
    frames_per_cycle: float
    bits_per_frame: int  # nominal-phase + data-phase bits (classic: all nominal)
    time_per_frame_s: float
    percent: float


@dataclass(frozen=True, slots=True)
class BusLoad:
    """Bus load of one configuration; ``percent`` is the share of bus time, worst-case stuffing."""

    n_joints: int
    rate_hz: float
    bitrate: int
    data_bitrate: int
    fd: bool
    worst_case: bool
    percent: float
    bits_per_cycle: float
    time_per_cycle_s: float
    breakdown: tuple[FrameLoad, ...]
    feedback_layout: str = "compact"

    @property
    def percent_without_stuffing(self) -> float:
        """The same frames with no stuff bits: the least they can take (the worst case, ``percent``,
        is what the data cannot exceed)."""
        seconds = 0.0
        for item in self.breakdown:
            if self.fd:
                nominal, data = fd_frame_bits(item.payload_bytes, False)
                seconds += item.frames_per_cycle * (nominal / self.bitrate + data / self.data_bitrate)
            else:
                bits = classic_frame_bits(item.payload_bytes, False)
                seconds += item.frames_per_cycle * bits / self.bitrate
        return 100.0 * seconds * self.rate_hz

    @property
    def warn(self) -> bool:
        """True above ``warn_threshold_percent``."""
        return self.percent > warn_threshold_percent

    @property
    def warning(self) -> str | None:
        """A one-line warning if the load exceeds the threshold, else None."""
        if not self.warn:
            return None
        return (
            f"CAN bus load {self.percent:.1f} % exceeds {warn_threshold_percent:.0f} % "
            f"({self.n_joints} joints at {self.rate_hz:g} Hz, {self.describe_bus()}; worst-case bit "
            f"stuffing, {self.percent_without_stuffing:.1f} % without)"
        )

    @property
    def fastest_rate_hz(self) -> float:
        """The highest cycle rate this bus carries these frames at (100 % of its time)."""
        return self.rate_hz * 100.0 / self.percent if self.percent > 0 else math.inf

    def overload(self, what: str) -> str | None:
        """One line when the frames need more than the whole bus (``what``: whose frames), else None."""
        if self.percent <= 100.0:
            return None
        frames = ", ".join(
            f"{item.name} {item.payload_bytes} B × {item.frames_per_cycle:g}" for item in self.breakdown
        )
        fastest = self.fastest_rate_hz
        return (
            f"{what}: {self.n_joints} joints at {self.rate_hz:g} Hz need {self.percent:.1f} % of a "
            f"{self.describe_bus()} bus, which cannot carry them (per cycle: {frames}); at most "
            f"{math.floor(fastest):d} Hz fits (timing.step_s >= {1.0 / fastest:.6g}), or a faster bus"
        )

    def describe_bus(self) -> str:
        if self.fd:
            return f"CAN FD {self.bitrate / 1e6:g}/{self.data_bitrate / 1e6:g} Mbit/s"
        return f"classic CAN {self.bitrate / 1e6:g} Mbit/s"

    def summary(self) -> str:
        """Multi-line table: per-message frames/cycle, bits/frame, share of the bus."""
        lines = [
            f"bus load {self.percent:.2f} % ({'worst-case' if self.worst_case else 'no'} stuffing): "
            f"{self.n_joints} joints at {self.rate_hz:g} Hz on {self.describe_bus()}, "
            f"{self.feedback_layout} feedback, "
            f"{self.time_per_cycle_s * 1e6:.1f} us of bus time per cycle",
            f"  {'message':<16} {'bytes':>5} {'frames/cycle':>12} {'bits/frame':>10} {'share %':>8}",
        ]
        for item in self.breakdown:
            lines.append(
                f"  {item.name:<16} {item.payload_bytes:>5} {item.frames_per_cycle:>12.3f} "
                f"{item.bits_per_frame:>10} {item.percent:>8.2f}"
            )
        if self.warning:
            lines.append(f"  WARNING: {self.warning}")
        return "\n".join(lines)


def bus_load(
    n_joints: int,
    rate_hz: float,
    bitrate: int = 1_000_000,
    fd: bool | None = None,
    data_bitrate: int | None = None,
    status_divider: int = 20,
    counters_divider: int = 100,
    include_sync: bool = True,
    worst_case: bool = True,
    feedback_layout: str | None = None,
) -> BusLoad:
    """Bus load of the drive protocol for ``n_joints`` joints at ``rate_hz`` control cycles per second.

    Parameters:
        n_joints          number of drives (1..8)
        rate_hz           control rate (cycles per second)
        bitrate           nominal (arbitration) bit rate, bit/s
        fd                older spelling: True means feedback_layout="fd"
        data_bitrate      CAN FD data-phase bit rate (None: same as ``bitrate``, i.e. no speed-up)
        status_divider    DriveStatus every this many cycles per joint (0: not sent)
        counters_divider  DriveCounters every this many cycles per joint (0: not sent)
        include_sync      count the per-cycle Sync frame
        worst_case        worst-case bit stuffing (True) or none (False)
        feedback_layout   "compact" (default; classic CAN), "split" (classic CAN) or "fd" (every frame
                          is a CAN FD frame with bit-rate switch)
    """
    if feedback_layout is None:
        feedback_layout = "fd" if fd else "compact"
    if feedback_layout not in layout.FEEDBACK_LAYOUTS:
        raise ValueError(
            f"feedback_layout: expected one of {layout.FEEDBACK_LAYOUTS}, found {feedback_layout!r}"
        )
    if fd is not None and bool(fd) != (feedback_layout == "fd"):
        raise ValueError(
            f"fd={fd!r} contradicts feedback_layout={feedback_layout!r}: "
            "expected fd=True only with feedback_layout='fd'"
        )
    fd = feedback_layout == "fd"
    if not 1 <= n_joints <= len(layout.NODE_IDS):
        raise ValueError(f"n_joints: expected 1..{len(layout.NODE_IDS)}, found {n_joints}")
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise ValueError(f"rate_hz: expected a finite number > 0, found {rate_hz}")
    if bitrate <= 0 or (data_bitrate is not None and data_bitrate <= 0):
        raise ValueError(f"bitrate: expected > 0, found {bitrate} / {data_bitrate}")
    for name, divider in (("status_divider", status_divider), ("counters_divider", counters_divider)):
        if divider < 0:
            raise ValueError(f"{name}: expected >= 0 (0 = not sent), found {divider}")
    data_rate = data_bitrate if (fd and data_bitrate is not None) else bitrate

    schedule: list[tuple[layout.MessageSpec, float]] = []
    if include_sync:
        schedule.append((layout.SYNC, 1.0))
    schedule.append((layout.TORQUE_COMMAND, float(n_joints)))
    schedule += [(spec, float(n_joints)) for spec in layout.FEEDBACK_SPECS[feedback_layout]]
    if status_divider:
        schedule.append((layout.DRIVE_STATUS, n_joints / status_divider))
    if counters_divider:
        schedule.append((layout.DRIVE_COUNTERS, n_joints / counters_divider))

    items = []
    for spec, per_cycle in schedule:
        if fd:
            nominal, data = fd_frame_bits(spec.dlc, worst_case)
            frame_time = nominal / bitrate + data / data_rate
            bits = nominal + data
        else:
            bits = classic_frame_bits(spec.dlc, worst_case)
            frame_time = bits / bitrate
        items.append((spec, per_cycle, bits, frame_time))
    time_per_cycle = sum(per_cycle * frame_time for _, per_cycle, _, frame_time in items)
    breakdown = tuple(
        FrameLoad(
            spec.name,
            fd_padded_length(spec.dlc) if fd else spec.dlc,
            per_cycle,
            bits,
            frame_time,
            100.0 * per_cycle * frame_time * rate_hz,
        )
        for spec, per_cycle, bits, frame_time in items
    )
    return BusLoad(
        n_joints,
        rate_hz,
        bitrate,
        data_rate,
        fd,
        worst_case,
        100.0 * time_per_cycle * rate_hz,
        sum(per_cycle * bits for _, per_cycle, bits, _ in items),
        time_per_cycle,
        breakdown,
        feedback_layout,
    )


def classic_bus_load(
    schedule: list[tuple[str, int, float]],
    n_joints: int,
    rate_hz: float,
    bitrate: int,
    worst_case: bool,
    name: str,
) -> BusLoad:
    """BusLoad of a schedule of (message, payload bytes, frames per cycle) on classic CAN."""
    if n_joints < 1 or not (rate_hz > 0 and math.isfinite(rate_hz)) or bitrate <= 0:
        raise ValueError(
            f"expected n_joints >= 1, rate_hz > 0, bitrate > 0; found {n_joints}, {rate_hz}, {bitrate}"
        )
    items = []
    for message, payload, per_cycle in schedule:
        bits = classic_frame_bits(payload, worst_case)
        share = 100.0 * per_cycle * bits / bitrate * rate_hz
        items.append(FrameLoad(message, payload, float(per_cycle), bits, bits / bitrate, share))
    time_per_cycle = sum(item.frames_per_cycle * item.time_per_frame_s for item in items)
    bits_per_cycle = sum(item.frames_per_cycle * item.bits_per_frame for item in items)
    return BusLoad(
        n_joints, rate_hz, bitrate, bitrate, False, worst_case, 100.0 * time_per_cycle * rate_hz,
        bits_per_cycle, time_per_cycle, tuple(items), name,
    )  # fmt: skip
