"""Alive-counter checking: ok, repeated, lost N, wrap-around, wrong sequence, typed errors."""

from __future__ import annotations

import pytest

from bridge.protocol import (
    CounterError,
    E2EReceiver,
    E2EStatus,
    OutOfRangeError,
    SyncReceiver,
    counter_for_cycle,
    next_counter,
)


def test_in_order_stream_with_wrap() -> None:
    receiver = E2EReceiver("FeedbackLink_N1")
    statuses = [receiver.check(counter_for_cycle(k)).status for k in range(40)]
    assert statuses[0] is E2EStatus.INITIAL
    assert set(statuses[1:]) == {E2EStatus.OK}
    assert (receiver.received, receiver.ok, receiver.lost, receiver.repeated) == (40, 40, 0, 0)
    assert [next_counter(c) for c in (0, 13, 14)] == [1, 14, 0]


def test_repeated_is_not_usable_and_keeps_reference() -> None:
    receiver = E2EReceiver()
    receiver.check(5)
    result = receiver.check(5)
    assert result.status is E2EStatus.REPEATED and not result.usable
    assert receiver.check(6).status is E2EStatus.OK  # reference stayed at 5
    assert receiver.repeated == 1


@pytest.mark.parametrize(
    ("last", "counter", "lost"), [(3, 5, 1), (13, 1, 2), (14, 0, 0), (0, 14, 13), (7, 6, 13)]
)
def test_lost_frames_counted_modulo_15(last: int, counter: int, lost: int) -> None:
    receiver = E2EReceiver(max_delta_counter=14)
    receiver.check(last)
    result = receiver.check(counter)
    assert result.lost == lost and result.usable
    assert result.status is (E2EStatus.OK_SOME_LOST if lost else E2EStatus.OK)
    assert receiver.lost == lost


def test_wrong_sequence_beyond_max_delta_resynchronises() -> None:
    receiver = E2EReceiver(max_delta_counter=3)
    receiver.check(0)
    assert receiver.check(3).status is E2EStatus.OK_SOME_LOST  # 2 lost, allowed
    result = receiver.check(8)  # delta 5 > 3
    assert result.status is E2EStatus.WRONG_SEQUENCE and result.lost == 4 and not result.usable
    assert receiver.check(9).status is E2EStatus.OK
    assert (receiver.lost, receiver.wrong_sequence) == (6, 1)


def test_require_raises_typed_counter_errors() -> None:
    receiver = E2EReceiver("TorqueCommand_N2")
    receiver.require(4)
    with pytest.raises(
        CounterError, match=r"TorqueCommand_N2\.Counter: expected 5, found repeated 4"
    ) as info:
        receiver.require(4)
    assert info.value.repeated and info.value.lost == 0
    with pytest.raises(CounterError, match="expected 5, found 8 \\(3 frames lost") as info:
        receiver.require(8)
    assert info.value.lost == 3 and not info.value.repeated
    assert receiver.require(9).status is E2EStatus.OK


def test_reset_and_invalid_counter() -> None:
    receiver = E2EReceiver()
    receiver.check(2)
    receiver.reset()
    assert receiver.check(9).status is E2EStatus.INITIAL
    for bad in (15, -1, 1.0, True):
        with pytest.raises(OutOfRangeError, match=r"expected 0\.\.14"):
            receiver.check(bad)
    with pytest.raises(ValueError, match="max_delta_counter"):
        E2EReceiver(max_delta_counter=15)


S = E2EStatus
OK, GAP, REP, WRONG, REORD = S.OK, S.OK_SOME_LOST, S.REPEATED, S.WRONG_SEQUENCE, S.REORDERED


@pytest.mark.parametrize(
    ("counters", "statuses", "lost", "reordered"),
    [
        # overtaken by one: the gap's loss is taken back when it comes
        ([5, 7, 6, 8], [S.INITIAL, WRONG, REORD, OK], 0, 1),
        # two overtaken by a third, arriving in either order
        ([5, 8, 6, 7, 9], [S.INITIAL, WRONG, REORD, REORD, OK], 0, 2),
        ([5, 8, 7, 6], [S.INITIAL, WRONG, REORD, REORD], 0, 2),
        # one lost, one overtaken
        ([5, 8, 7, 9], [S.INITIAL, WRONG, REORD, OK], 1, 1),
        # overtaken, across the wrap of the 4-bit counter
        ([13, 0, 14, 1], [S.INITIAL, WRONG, REORD, OK], 0, 1),
        # the same counter twice after all: the second is not a second reordering (a wrong sequence)
        ([5, 7, 6, 6], [S.INITIAL, WRONG, REORD, WRONG], 13, 1),
        # a frame further behind than the window (7) aliases as before: a wrong sequence
        ([0, 9, 1], [S.INITIAL, WRONG, WRONG], 8 + 6, 0),
    ],
)
def test_an_overtaken_frame_is_reordered_not_lost(
    counters: list[int], statuses: list[E2EStatus], lost: int, reordered: int
) -> None:
    receiver = E2EReceiver("FeedbackLink_N1", max_delta_counter=1)
    got = [receiver.check(counter) for counter in counters]
    assert [check.status for check in got] == statuses
    assert not any(check.usable for check in got if check.status is REORD)
    assert (receiver.lost, receiver.reordered) == (lost, reordered)


def test_a_gap_usable_under_max_delta_and_its_late_frame_reordered() -> None:
    receiver = E2EReceiver(max_delta_counter=3)
    assert [receiver.check(c).status for c in (2, 4, 3, 5)] == [S.INITIAL, GAP, REORD, OK]
    assert receiver.lost == 0 and receiver.last_counter == 5


@pytest.mark.parametrize(
    ("wrapped", "statuses", "cycles", "lost"),
    [
        ([0, 1, 2], [S.INITIAL, OK, OK], [0, 1, 2], 0),
        ([0, 2, 1, 3], [S.INITIAL, GAP, REORD, OK], [0, 2, 1, 3], 1),  # lost 1, taken back by the REORD
        ([0, 1, 1], [S.INITIAL, OK, REP], [0, 1, 1], 0),
        ([254, 255, 1, 0, 2], [S.INITIAL, OK, GAP, REORD, OK], [254, 255, 257, 256, 258], 1),
        ([10, 11, 12, 11], [S.INITIAL, OK, OK, REP], [10, 11, 12, 11], 0),  # behind, never missing: a copy
    ],
)
def test_the_sync_counter_unwraps_and_tells_overtaken_syncs_from_lost_ones(
    wrapped: list[int], statuses: list[E2EStatus], cycles: list[int], lost: int
) -> None:
    receiver = SyncReceiver(256)
    got = [receiver.check(value) for value in wrapped]
    assert [check.status for check in got] == statuses
    assert [check.cycle for check in got] == cycles
    assert sum(check.lost for check in got) == lost
