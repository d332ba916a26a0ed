"""The command-arrival record of a drive (issue 21 §4: bounded memory for runs of days): folded into
ranges once old, it must answer exactly as the byte-a-cycle record it replaced, kept here as the
judge (numpy over one bytearray of the whole run)."""

from __future__ import annotations

import numpy as np
import pytest

from bridge.cycle.drive_side import ArrivalRecord


def _judge(marks: list[int], cycles: int) -> tuple[list[list[int]], int]:
    counts = np.zeros(max(cycles, max(marks, default=0) + 1), dtype=np.int64)
    for cycle in marks:
        counts[cycle] += 1
    flags = counts[:cycles]
    missing = np.flatnonzero(flags == 0)
    ranges: list[list[int]] = []
    for cycle in missing.tolist():
        if ranges and ranges[-1][1] == cycle - 1:
            ranges[-1][1] = cycle
        else:
            ranges.append([cycle, cycle])
    nonzero = np.flatnonzero(counts)
    return ranges, int(nonzero[-1]) if nonzero.size else -1


@pytest.mark.parametrize("seed", range(6))
def test_folded_record_answers_as_the_whole_record(monkeypatch: pytest.MonkeyPatch, seed: int) -> None:
    monkeypatch.setattr(ArrivalRecord, "chunk", 64)  # many folds in a short stream
    rng = np.random.default_rng(seed)
    cycles = int(rng.integers(1, 2000))
    marks = []
    for k in range(cycles):
        roll = rng.random()
        if roll < 0.1:
            continue  # lost
        late = int(rng.integers(0, 15)) if roll < 0.2 else 0  # late, at most 14 cycles
        marks.append(max(0, k - late))
        if roll > 0.97:
            marks.append(k)  # a duplicate
    if seed == 5:
        marks += [cycles + 700]  # a long silence, then one command far ahead
        cycles += 701
    record = ArrivalRecord()
    for cycle in marks:
        record.mark(cycle)
    ranges, last = _judge(marks, cycles)
    assert record.missing_ranges(cycles) == ranges
    assert record.last_arrival() == last
    assert len(record.counts) < 3 * 64 + 1024  # bounded: the recent chunks only


def test_a_day_of_cycles_stays_bounded() -> None:
    record = ArrivalRecord()
    for cycle in range(0, 86_400_000, 997):  # every 997th cycle of a day at 1 kHz, the rest missing
        record.mark(cycle)
    assert len(record.counts) <= 2 * ArrivalRecord.chunk + 1024
    assert record.last_arrival() == (86_400_000 - 1) // 997 * 997
    ranges = record.missing_ranges(86_400_000)
    assert ranges[0] == [1, 996] and ranges[-1][1] == 86_399_999
