"""Alive-counter checking per E2E stream (AUTOSAR E2E Profile 1 receiver semantics, simplified).

One ``E2EReceiver`` per stream (message type x node). The counter runs 0..14 and wraps to 0; delta is
``(counter - last) % 15``:

=========  ==============  ===================================================================
delta      status          meaning
=========  ==============  ===================================================================
(first)    INITIAL         first frame seen, nothing to compare with
0          REPEATED        same counter again: stale data, must not be used
1          OK              the next frame
2..max     OK_SOME_LOST    ``delta - 1`` frames lost; this frame is fresh and usable
>max       WRONG_SEQUENCE  too many lost (or a reordering); resynchronises to this counter
=========  ==============  ===================================================================

``max_delta_counter`` is Profile 1's MaxDeltaCounter (1 = every gap is an error). Because the counter
wraps every 15 frames, a loss of 15·m + n frames looks like a loss of n: pair with a timeout.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from .errors import CounterError, OutOfRangeError
from .layout import COUNTER_MODULUS


class E2EStatus(Enum):
    """Result of one counter check."""

    INITIAL = "initial"
    OK = "ok"
    OK_SOME_LOST = "ok_some_lost"
    REPEATED = "repeated"
    WRONG_SEQUENCE = "wrong_sequence"


@dataclass(frozen=True, slots=True)
class E2ECheck:
    """Status of one frame and the number of frames lost just before it (0 unless a gap)."""

    status: E2EStatus
    lost: int = 0

    @property
    def usable(self) -> bool:
        """True if the frame carries fresh data (INITIAL, OK, OK_SOME_LOST)."""
        return self.status in _USABLE


_USABLE = frozenset((E2EStatus.INITIAL, E2EStatus.OK, E2EStatus.OK_SOME_LOST))
# The results without a loss count are values: built once, not per frame (the hot path).
_INITIAL = E2ECheck(E2EStatus.INITIAL)
_OK = E2ECheck(E2EStatus.OK)
_REPEATED = E2ECheck(E2EStatus.REPEATED)


def next_counter(counter: int) -> int:
    """The alive counter that follows ``counter`` (0..14, wrapping)."""
    return (counter + 1) % COUNTER_MODULUS


def counter_for_cycle(cycle: int) -> int:
    """Counter convention for streams sent once per cycle: ``cycle % 15``."""
    return cycle % COUNTER_MODULUS


class E2EReceiver:
    """Tracks the alive counter of one stream and keeps running counts.

    Counts: ``received`` (frames checked), ``ok`` (usable), ``repeated``, ``lost`` (frames inferred
    missing from gaps, including those behind WRONG_SEQUENCE), ``wrong_sequence``.
    """

    def __init__(self, name: str = "stream", max_delta_counter: int = 1) -> None:
        if not 1 <= max_delta_counter < COUNTER_MODULUS:
            raise ValueError(
                f"max_delta_counter: expected 1..{COUNTER_MODULUS - 1}, found {max_delta_counter}"
            )
        self.name = name
        self.max_delta_counter = max_delta_counter
        self.last_counter: int | None = None
        self.received = 0
        self.ok = 0
        self.repeated = 0
        self.lost = 0
        self.wrong_sequence = 0

    def reset(self) -> None:
        """Forget the last counter (next frame is INITIAL); keeps the counts."""
        self.last_counter = None

    def check(self, counter: int) -> E2ECheck:
        """Classify ``counter`` against the previous one and update state and counts."""
        if type(counter) is not int or not 0 <= counter < COUNTER_MODULUS:  # bool is not int here
            raise OutOfRangeError(
                f"{self.name}.Counter: expected 0..{COUNTER_MODULUS - 1}, found {counter!r}"
            )
        self.received += 1
        last, self.last_counter = self.last_counter, counter
        if last is None:
            self.ok += 1
            return _INITIAL
        delta = (counter - last) % COUNTER_MODULUS
        if delta == 0:
            self.last_counter = last
            self.repeated += 1
            return _REPEATED
        if delta == 1:
            self.ok += 1
            return _OK
        lost = delta - 1
        self.lost += lost
        if delta <= self.max_delta_counter:
            self.ok += 1
            return E2ECheck(E2EStatus.OK_SOME_LOST, lost)
        self.wrong_sequence += 1
        return E2ECheck(E2EStatus.WRONG_SEQUENCE, lost)

    def require(self, counter: int) -> E2ECheck:
        """Like ``check`` but raises CounterError unless the frame is usable under max_delta_counter."""
        last = self.last_counter
        result = self.check(counter)
        if result.status is E2EStatus.REPEATED:
            raise CounterError(
                f"{self.name}.Counter: expected {next_counter(last)}, found repeated {counter}", repeated=True
            )
        if result.status is E2EStatus.WRONG_SEQUENCE:
            raise CounterError(
                f"{self.name}.Counter: expected {next_counter(last)}, found {counter} "
                f"({result.lost} frames lost, more than {self.max_delta_counter - 1} allowed)",
                lost=result.lost,
            )
        return result
