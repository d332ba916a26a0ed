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
(gap)      REORDERED       a counter a gap counted as lost arrives after all (overtaken by a later
                           frame): ``lost`` is taken back, the frame is stale and never used
=========  ==============  ===================================================================

``max_delta_counter`` is Profile 1's MaxDeltaCounter (1 = every gap is an error). Because the counter
wraps every 15 frames, a loss of 15·m + n frames looks like a loss of n: pair with a timeout.
REORDERED (not in Profile 1, which only sees a wrong sequence): the counters of a gap are remembered
while they lie at most :data:`REORDER_WINDOW` behind the latest, so a frame that was overtaken is told
from a loss; a frame delayed further than that aliases.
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
    REORDERED = "reordered"


#: How far behind the latest counter a frame a gap counted as lost is still told apart as overtaken
#: (half the counter's range: beyond it, a counter behind is indistinguishable from one ahead).
REORDER_WINDOW = (COUNTER_MODULUS - 1) // 2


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
_REORDERED = E2ECheck(E2EStatus.REORDERED)


def next_counter(counter: int) -> int:
    """The alive counter that follows ``counter`` (0..14, wrapping)."""
    return (counter + 1) % COUNTER_MODULUS


def counter_for_cycle(cycle: int) -> int:
    """Counter convention for streams sent once per cycle: ``cycle % 15``."""
    return cycle % COUNTER_MODULUS


class E2EReceiver:
    """Tracks the alive counter of one stream and keeps running counts.

    Counts: ``received`` (frames checked), ``ok`` (usable), ``repeated``, ``lost`` (frames inferred
    missing from gaps, including those behind WRONG_SEQUENCE, less those that came after all),
    ``wrong_sequence``, ``reordered``.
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
        self.reordered = 0
        # Counters a gap counted as lost, while within REORDER_WINDOW of the latest (bit i: counter i).
        self._missing = 0

    def reset(self) -> None:
        """Forget the last counter (next frame is INITIAL); keeps the counts."""
        self.last_counter = None
        self._missing = 0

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
        missing = self._missing
        if missing:
            if missing >> counter & 1:  # counted lost by a gap, and here it is: overtaken, not lost
                self.last_counter = last
                self._missing = missing & ~(1 << counter)
                self.lost -= 1
                self.reordered += 1
                return _REORDERED
            # The window moves with the latest counter: what falls out of it can no longer be told.
            for stale in range(COUNTER_MODULUS):
                if missing >> stale & 1 and (counter - stale) % COUNTER_MODULUS > REORDER_WINDOW:
                    missing &= ~(1 << stale)
            self._missing = missing
        if delta == 0:
            self.last_counter = last
            self.repeated += 1
            return _REPEATED
        if delta == 1:
            self.ok += 1
            return _OK
        lost = delta - 1
        self.lost += lost
        for step in range(1, min(delta, REORDER_WINDOW + 1)):
            self._missing |= 1 << (counter - step) % COUNTER_MODULUS
        if delta <= self.max_delta_counter:
            self.ok += 1
            return E2ECheck(E2EStatus.OK_SOME_LOST, lost)
        self.wrong_sequence += 1
        return E2ECheck(E2EStatus.WRONG_SEQUENCE, lost)

    def take_next(self, counter: int) -> bool:
        """The per-frame path: if ``counter`` is the one after the last, with no gap pending, count it
        as :meth:`check` counts an OK frame and return True; otherwise change nothing and return
        False (then call :meth:`check`). Equal to ``check(counter) is OK`` in every case it takes."""
        last = self.last_counter
        if last is None or self._missing or counter != (last + 1) % COUNTER_MODULUS:
            return False
        if type(counter) is not int:  # (True == 1: a bool is checked, and refused, by check())
            return False
        self.received += 1
        self.ok += 1
        self.last_counter = counter
        return True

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


@dataclass(frozen=True, slots=True)
class SyncCheck:
    """One Sync's cycle (unwrapped), its status, and how many Syncs a gap before it says were lost."""

    status: E2EStatus
    cycle: int
    lost: int = 0


class SyncReceiver:
    """The Sync counter (k modulo ``modulus``, CiA 301's counter byte) unwrapped into the cycle k.

    A gap counts the Syncs missing as lost; one of those that arrives after all (overtaken by a
    later one: a delay) is REORDERED (the receiver takes its loss back); a counter behind the latest that no
    gap counted (a copy of one already seen) is REPEATED, as the same counter again is. Behind means
    within half the modulus: a Sync is never more than that late, a run aborts long before.
    """

    def __init__(self, modulus: int) -> None:
        self.modulus = modulus
        self.last_cycle: int | None = None
        self._missing: set[int] = set()

    def take_next(self, wrapped: int) -> int | None:
        """The per-cycle path: if ``wrapped`` is the Sync after the last, with no gap pending, take it
        as :meth:`check` takes an OK one and return its cycle; otherwise change nothing and return
        None (then call :meth:`check`)."""
        last = self.last_cycle
        if last is None or self._missing or (wrapped - last) % self.modulus != 1:
            return None
        self.last_cycle = last + 1
        return last + 1

    def check(self, wrapped: int) -> SyncCheck:
        last, modulus = self.last_cycle, self.modulus
        if last is None:
            self.last_cycle = wrapped
            return SyncCheck(E2EStatus.INITIAL, wrapped)
        delta = (wrapped - last) % modulus
        if delta == 0:
            return SyncCheck(E2EStatus.REPEATED, last)
        if delta > modulus // 2:  # behind the latest
            cycle = last - (modulus - delta)
            if cycle in self._missing:
                self._missing.discard(cycle)
                return SyncCheck(E2EStatus.REORDERED, cycle)
            return SyncCheck(E2EStatus.REPEATED, cycle)
        cycle = last + delta
        self.last_cycle = cycle
        if self._missing:
            self._missing = {c for c in self._missing if cycle - c <= modulus // 2}
        if delta > 1:
            self._missing.update(range(cycle - delta + 1, cycle))
            return SyncCheck(E2EStatus.OK_SOME_LOST, cycle, delta - 1)
        return SyncCheck(E2EStatus.OK, cycle)
