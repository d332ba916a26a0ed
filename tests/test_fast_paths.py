"""The per-frame paths (compiled decode or packing, no message objects) take only the frames they
can take exactly as the general path takes them, and leave everything else to it untouched.

The judge is the general path itself, run on the same frames with the per-frame paths switched off:
the counter checks state for state, and the two sides record for record and count for count, on a
seeded stream of lost, repeated, swapped and corrupted frames in lockstep and in realtime."""

from __future__ import annotations

import copy
import random
from typing import Any

import numpy as np
import pytest
from bridge_util import paper

from bridge.cycle.assembly import make_controller_side, make_drive_side, make_plant, plant_setup
from bridge.cycle.loop import exchange_startup
from bridge.protocol import COUNTER_MODULUS, E2EReceiver, E2EStatus, SyncReceiver
from bridge.transport.frame import trusted_frame


def _receivers() -> list[E2EReceiver]:
    """E2E receivers in every kind of state: fresh, in sequence, after gaps, repeats, reorders."""
    rng = random.Random(7)
    found = [E2EReceiver("fresh")]
    for _trial in range(300):
        receiver = E2EReceiver("r", max_delta_counter=rng.choice([1, 3, 14]))
        counter = rng.randrange(COUNTER_MODULUS)
        for _ in range(rng.randrange(1, 12)):
            counter = (counter + rng.choice([0, 1, 1, 1, 2, 3, -1, -2, 7])) % COUNTER_MODULUS
            receiver.check(counter)
        found.append(receiver)
    return found


@pytest.mark.parametrize("receiver", _receivers())
def test_e2e_take_next_is_check_where_it_takes_and_nothing_where_it_does_not(receiver: E2EReceiver) -> None:
    for counter in [*range(COUNTER_MODULUS + 1), True, False]:
        fast, general = copy.deepcopy(receiver), copy.deepcopy(receiver)
        if fast.take_next(counter):
            assert general.check(counter).status is E2EStatus.OK
            assert vars_of(fast) == vars_of(general)
        else:
            assert vars_of(fast) == vars_of(receiver)
            if type(counter) is int and 0 <= counter < COUNTER_MODULUS:
                general.check(counter)  # what the general path then does (fine: no exception)


def _sync_receivers() -> list[SyncReceiver]:
    rng = random.Random(11)
    found = [SyncReceiver(256)]
    for _ in range(200):
        receiver = SyncReceiver(256)
        wrapped = rng.randrange(256)
        for _ in range(rng.randrange(1, 10)):
            wrapped = (wrapped + rng.choice([0, 1, 1, 1, 2, 5, -1, -3])) % 256
            receiver.check(wrapped)
        found.append(receiver)
    return found


@pytest.mark.parametrize("receiver", _sync_receivers())
def test_sync_take_next_is_check_where_it_takes_and_nothing_where_it_does_not(receiver: SyncReceiver) -> None:
    for wrapped in range(256):
        fast, general = copy.deepcopy(receiver), copy.deepcopy(receiver)
        cycle = fast.take_next(wrapped)
        if cycle is not None:
            check = general.check(wrapped)
            assert (check.status, check.cycle, check.lost) == (E2EStatus.OK, cycle, 0)
            assert vars_of(fast) == vars_of(general)
        else:
            assert vars_of(fast) == vars_of(receiver)


def vars_of(receiver: Any) -> dict[str, Any]:
    return {name: getattr(receiver, name) for name in dir(receiver) if not name.startswith("__")
            and not callable(getattr(receiver, name))}  # fmt: skip


def _pair(scenario: Any, fast: bool) -> tuple[Any, Any, Any]:
    setup = plant_setup(scenario)
    plant = make_plant(scenario, setup)
    drive = make_drive_side(scenario, plant, setup)
    ctrl = make_controller_side(scenario, setup.gear_ratio)
    if not fast:  # the general path only
        drive._fast_feedback = [None] * drive.n
        drive._fast_commands = {}
        drive._fast_sync = None
        ctrl._fast_feedback = {}
        ctrl._fast_commands = [None] * ctrl.n
    return plant, drive, ctrl


def _count_taken(side: Any, name: str, taken: dict[str, int], key: str) -> None:
    method = getattr(side, name)

    def counted(*args: Any) -> bool:
        took = method(*args)
        taken[key] += took
        return took

    setattr(side, name, counted)


def _perturbed(frames: list[Any], rng: random.Random, crc_ids: set[int]) -> list[Any]:
    """Frames lost, repeated, swapped with their neighbour, or with one bit flipped where a CRC
    protects them (a flipped Sync would announce another cycle: the faults refuse that, seeded)."""
    out: list[Any] = []
    for frame in frames:
        roll = rng.random()
        if roll < 0.04:
            continue  # lost
        if roll < 0.07 and frame.arbitration_id in crc_ids:
            data = bytearray(frame.data)
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
            frame = trusted_frame(frame.arbitration_id, bytes(data), frame.is_fd)
        out.append(frame)
        if rng.random() < 0.03:
            out.append(frame)  # repeated
    if len(out) > 1 and rng.random() < 0.05:
        i = rng.randrange(len(out) - 1)
        out[i], out[i + 1] = out[i + 1], out[i]
    return out


@pytest.mark.parametrize("lockstep", [True, False])
@pytest.mark.parametrize("layout", ["compact", "fd", "split"])
def test_the_sides_with_their_per_frame_paths_equal_the_general_path_frame_for_frame(
    lockstep: bool, layout: str
) -> None:
    scenario = paper(0.6, **{"drive.feedback_layout": layout, "drive.watchdog_ms": 1000.0})
    pairs = [_pair(scenario, fast) for fast in (True, False)]
    taken = {"feedback": 0, "command": 0}
    _count_taken(pairs[0][2], "_take_feedback", taken, "feedback")
    _count_taken(pairs[0][1], "_take_command", taken, "command")
    try:
        for _plant, drive, ctrl in pairs:
            exchange_startup(ctrl, drive)
        rng_up, rng_down = random.Random(5), random.Random(6)
        crc_ids = {
            arbitration_id for arbitration_id, entry in pairs[0][1].codec._rx.items() if entry[3] is not None
        }
        for k in range(scenario.timing.n_steps):
            now = 1.0 + k * 1e-3
            up = [drive.cycle_frames(now) for _plant, drive, _ctrl in pairs]
            assert up[0] == up[1], f"cycle {k}: the drives sent different frames"
            # Faults in every other 100 cycles: the general path's cases there, the way back after.
            faulty = (k // 100) % 2 == 1
            to_controller = _perturbed(up[0], rng_up, crc_ids) if faulty else up[0]
            down = []
            for _plant, _drive, ctrl in pairs:
                down.append([reply for frame in to_controller for reply in ctrl.on_frame(frame, now)])
            assert down[0] == down[1], f"cycle {k}: the controllers answered differently"
            to_drive = _perturbed(down[0], rng_down, crc_ids) if faulty else down[0]
            for _plant, drive, _ctrl in pairs:
                for frame in to_drive:
                    drive.on_frame(frame, now + 2e-4, lockstep)
                drive.finish_cycle(now, lockstep)
        (_, fast_drive, fast_ctrl), (_, general_drive, general_ctrl) = pairs
        np.testing.assert_array_equal(fast_drive.record.data, general_drive.record.data)
        np.testing.assert_array_equal(fast_ctrl.record.data, general_ctrl.record.data)
        assert fast_drive.stats.streams_dict() == general_drive.stats.streams_dict()
        assert fast_ctrl.stats.streams_dict() == general_ctrl.stats.streams_dict()
        every = (0.0, 50.0, 99.0, 100.0)  # the same latencies: equal figures, exact mean, min, max
        assert fast_drive.stats.latency_us.figures(every) == general_drive.stats.latency_us.figures(every)
        assert fast_drive.summary() == general_drive.summary()
        assert fast_ctrl.summary() == general_ctrl.summary()
        for fast_rx, general_rx in zip(
            fast_drive._command_rx + fast_ctrl._link_rx + fast_ctrl._motor_rx,
            general_drive._command_rx + general_ctrl._link_rx + general_ctrl._motor_rx,
            strict=True,
        ):
            assert vars_of(fast_rx) == vars_of(general_rx)
        # The run met what it must have met for the comparison to mean something.
        streams = fast_ctrl.stats.streams_dict()
        assert streams["feedback"]["lost"] > 0 and streams["feedback"]["duplicated"] > 0
        assert fast_drive.stats.errors and fast_ctrl.stats.errors  # corrupted where a CRC catches it
        assert fast_drive.stats.streams["command"].received > 0.5 * scenario.timing.n_steps * fast_drive.n
        # ... and the per-frame paths took most frames (none of split feedback: two frames a joint).
        assert taken["command"] > 0.5 * fast_drive.stats.streams["command"].received
        if layout == "split":
            assert taken["feedback"] == 0
        else:
            assert taken["feedback"] > 0.5 * fast_ctrl.stats.streams["feedback"].received
    finally:
        for plant, _drive, _ctrl in pairs:
            plant.close()


def test_the_per_frame_paths_are_in_use_where_the_codec_is_compiled() -> None:
    scenario = paper(0.01)
    plant, drive, ctrl = _pair(scenario, True)
    try:
        if drive.codec.implementation != "native":
            pytest.skip("the compiled codec is not built in this installation (the general path runs)")
        assert all(entry is not None for entry in drive._fast_feedback) and drive._fast_sync is not None
        assert len(drive._fast_commands) == drive.n and len(ctrl._fast_feedback) == ctrl.n
        assert all(entry is not None for entry in ctrl._fast_commands)
    finally:
        plant.close()
