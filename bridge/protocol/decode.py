"""Frames as named signals in SI units, by a profile's source of truth, for recordings (run.mcap).

A profile's :meth:`~bridge.protocol.profiles.DriveProfile.frame_decoder` returns a
:class:`FrameDecoder`; the default reads the profile's DBC with cantools. Decoding here never
touches a run: a frame it cannot read (a corrupted one, an unknown id) is None, and the raw frame is
recorded all the same.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

#: DBC units that are not SI, and what they become: factor, unit.
SI_UNITS: dict[str, tuple[float, str]] = {
    "rev": (2.0 * math.pi, "rad"),
    "rev/s": (2.0 * math.pi, "rad/s"),
    "Nm": (1.0, "N.m"),
}


@dataclass(frozen=True, slots=True)
class Decoded:
    """One frame read: the message's name, its signals (SI), their units, and an event it reports
    (an EMCY, an error) as one line, or None."""

    message: str
    signals: dict[str, float | int | str]
    units: dict[str, str] = field(default_factory=dict)
    event: str | None = None
    level: str = "warning"


class FrameDecoder(Protocol):
    def decode(self, arbitration_id: int, data: bytes, remote: bool) -> Decoded | None: ...


def si_signals(message: Any, values: dict[str, Any]) -> tuple[dict[str, float | int | str], dict[str, str]]:
    """cantools values with their DBC units turned into SI (rev → rad); named values stay numbers."""
    signals: dict[str, float | int | str] = {}
    units: dict[str, str] = {}
    for name, factor, unit in si_plan(message):
        if name not in values:
            continue  # a multiplexed signal of another page
        value = values[name]
        signals[name] = value * factor if factor != 1.0 else value
        if unit:
            units[name] = unit
    return signals, units


_PLANS: dict[int, list[tuple[str, float, str]]] = {}


def si_plan(message: Any) -> list[tuple[str, float, str]]:
    """(signal, factor to SI, SI unit) of each signal of a cantools message, worked out once."""
    plan = _PLANS.get(id(message))
    if plan is None:
        plan = _PLANS[id(message)] = [
            (signal.name, *SI_UNITS.get(signal.unit or "", (1.0, signal.unit or "")))
            for signal in message.signals
        ]
    return plan


class DbcDecoder:
    """Every message of a DBC by its frame id (cantools; scaled, choices as numbers)."""

    def __init__(self, path: str | Path) -> None:
        import cantools

        self.database = cantools.database.load_file(str(path), strict=False)
        self._by_id: dict[int, Any] = {}

    def decode(self, arbitration_id: int, data: bytes, remote: bool) -> Decoded | None:
        if remote:
            return None  # a request carries no signals
        message = self._by_id.get(arbitration_id)
        try:
            if message is None:
                message = self._by_id[arbitration_id] = self.database.get_message_by_frame_id(arbitration_id)
            values = message.decode(data, decode_choices=False, scaling=True)
        except Exception:  # unknown id, wrong length: the raw frame says what it was
            return None
        signals, units = si_signals(message, values)
        return Decoded(message.name, signals, units)
