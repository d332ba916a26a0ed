"""The cycle logic across a real python-can bus (``virtual``), against the in-process loop.

The in-process loop with frame quantization (bridge.cycle.loop.run_closed_loop(quantize=True))
is the reference; a lockstep run whose frames cross a python-can bus must reproduce it to 1e-12
(the design makes it bit-identical). Watchdog and malformed-frame behaviour are checked in lockstep
(simulated) time, where they are deterministic.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from bridge_util import STATE_COLUMNS, paper, plant_columns

from bridge.cycle.assembly import make_controller_side, make_drive_side, make_plant, plant_setup
from bridge.cycle.loop import run_closed_loop
from bridge.protocol import DriveState, FaultCode, TorqueCommand
from bridge.run import run_scenario
from bridge.scenario import Scenario
from bridge.transport import Frame, open_transport


@pytest.mark.slow
def test_virtual_lockstep_equals_in_process_loop_bit_for_bit(tmp_path: Path) -> None:
    scenario = paper(1.5, **{"transport.kind": "virtual"})
    outcome = run_scenario(scenario, tmp_path, show_progress=False)
    assert outcome.exit_code == 0, outcome.message
    reference = run_closed_loop(scenario, quantize=True)
    transported = plant_columns(tmp_path / "plant.csv")
    assert len(transported["k"]) == 1500
    for name in STATE_COLUMNS:
        # CSV holds repr() of each float, so it round-trips exactly.
        np.testing.assert_array_equal(transported[name], reference.drive_record.column(name), err_msg=name)
    summary = outcome.summary
    assert summary["frames"]["command"] == {
        "sent": 3000,
        "received": 3000,
        "lost": 0,
        "in_flight": 0,
        "corrupted": 0,
        "late": 0,
        "stale": 0,
        "duplicated": 0,
        "reordered": 0,
        "refused": 0,
        "not_in_time": 0,
    }
    assert summary["watchdog_trips"] == 0
    assert summary["tracking"]["steps"] == 1500


@pytest.mark.slow
def test_lockstep_runs_are_deterministic(tmp_path: Path) -> None:
    scenario = paper(0.5, **{"transport.kind": "virtual"})
    first = run_scenario(scenario, tmp_path / "a", show_progress=False)
    second = run_scenario(scenario, tmp_path / "b", show_progress=False)
    assert first.exit_code == second.exit_code == 0
    a = plant_columns(tmp_path / "a" / "plant.csv")
    b = plant_columns(tmp_path / "b" / "plant.csv")
    for name in STATE_COLUMNS:
        np.testing.assert_array_equal(a[name], b[name])


def test_quantization_changes_tracking_only_slightly() -> None:
    scenario = paper(2.0)
    exact = run_closed_loop(scenario, quantize=False)
    quantized = run_closed_loop(scenario, quantize=True)
    q_exact = exact.drive_record.columns_matching("q")
    q_quant = quantized.drive_record.columns_matching("q")
    difference = np.max(np.abs(q_exact - q_quant))
    # Not identical (the wire rounds), but far below the tracking error (~2e-2 rad).
    assert 0 < difference < 1e-3


def _in_process_pieces(scenario: Scenario):
    setup = plant_setup(scenario)
    plant = make_plant(scenario, setup)
    drive = make_drive_side(scenario, plant, setup)
    ctrl = make_controller_side(scenario, setup.gear_ratio)
    for frame in ctrl.startup_frames():
        for reply in drive.on_frame(frame):
            ctrl.on_frame(reply)
    return plant, drive, ctrl


def _cycle(drive, ctrl, answer: bool = True) -> list[Frame]:
    commands: list[Frame] = []
    for frame in drive.cycle_frames():
        commands += ctrl.on_frame(frame)
    if answer:
        for frame in commands:
            drive.on_frame(frame)
    drive.finish_cycle()
    return commands


def test_watchdog_trips_at_configured_time_in_lockstep_time() -> None:
    scenario = paper(1.0)
    plant, drive, ctrl = _in_process_pieces(scenario)
    try:
        for _ in range(100):
            _cycle(drive, ctrl)
        last_valid_time = drive.units[0].last_valid_time_s
        assert last_valid_time == pytest.approx(0.099, abs=1e-12)
        for _ in range(40):
            _cycle(drive, ctrl, answer=False)
        watchdog_s = scenario.drive.watchdog_ms / 1000.0
        for unit in drive.units:
            assert unit.state is DriveState.FAULT
            assert unit.fault_code is FaultCode.WATCHDOG_EXPIRED
            assert unit.watchdog_trip_times_s == [pytest.approx(last_valid_time + watchdog_s, abs=1e-9)]
        t = drive.record.column("t")
        applied = drive.record.columns_matching("tau_applied")
        tripped = t >= last_valid_time + watchdog_s - 1e-9
        assert np.all(applied[tripped] == 0.0)
        assert np.all(applied[(t > last_valid_time) & ~tripped] == applied[t == last_valid_time])
        assert drive.stats.streams["command"].lost == 2 * 40
    finally:
        plant.close()


def test_malformed_commands_are_counted_and_never_applied() -> None:
    scenario = paper(1.0)
    plant, drive, ctrl = _in_process_pieces(scenario)
    try:
        for _ in range(10):
            _cycle(drive, ctrl)
        commands = []
        for frame in drive.cycle_frames():
            commands += ctrl.on_frame(frame)
        good = commands[0]
        applied_before = drive.units[0].setpoint_nm
        bad_crc = Frame(good.arbitration_id, bytes([good.data[0] ^ 0xFF]) + good.data[1:])
        wrong_dlc = Frame(good.arbitration_id, good.data + b"\x00")
        flipped_torque = Frame(good.arbitration_id, good.data[:3] + bytes([good.data[3] ^ 0x40]))
        unknown = Frame(0x7F0, b"\x00\x01")
        for bad in (bad_crc, wrong_dlc, flipped_torque, unknown):
            assert drive.on_frame(bad) == []
        assert drive.units[0].setpoint_nm == applied_before
        assert drive.units[0].rx_invalid == 3
        assert drive.stats.streams["command"].corrupted == 3
        # A replay of the previous cycle's command (repeated alive counter) is not applied either.
        stale = drive.codec.encode_torque_command(TorqueCommand(1, 33.0, True, (drive.cycle - 1) % 15))
        drive.on_frame(Frame(*stale))
        assert drive.units[0].setpoint_nm == applied_before
        assert drive.stats.streams["command"].late == 1
        for frame in commands:
            drive.on_frame(frame)
        drive.finish_cycle()
        assert drive.units[0].setpoint_nm == drive.codec.decode(good.arbitration_id, good.data).torque_nm
    finally:
        plant.close()


@pytest.mark.slow
def test_malformed_frames_injected_on_the_bus_during_a_run(tmp_path: Path) -> None:
    """A third bus participant injects corrupt commands; the run counts them and is unchanged."""
    channel = f"inject-{time.monotonic_ns()}"
    scenario = paper(1.0, **{"transport.kind": "virtual", "transport.channel": channel})
    injected = 25
    injector = open_transport("virtual", channel)
    done = threading.Event()

    def inject() -> None:
        sent = 0
        deadline = time.monotonic() + 30
        while sent < injected and time.monotonic() < deadline:
            frame = injector.recv(0.5)
            # Wait for the drives to cycle, then corrupt one command CRC per Sync seen.
            if frame is not None and frame.arbitration_id == 0x080:
                injector.send(Frame(0x101, bytes([0x00, 0x05, 0x10, 0x20])))
                sent += 1
        done.set()

    thread = threading.Thread(target=inject)
    thread.start()
    try:
        outcome = run_scenario(scenario, tmp_path, show_progress=False)
    finally:
        thread.join(35)
        injector.close()
    assert done.is_set()
    assert outcome.exit_code == 0, outcome.message
    assert outcome.summary["frames"]["command"]["corrupted"] == injected
    assert outcome.summary["commands_rejected"] == injected
    reference = run_closed_loop(scenario, quantize=True)
    transported = plant_columns(tmp_path / "plant.csv")
    for name in STATE_COLUMNS:
        np.testing.assert_array_equal(transported[name], reference.drive_record.column(name), err_msg=name)


def test_non_finite_controller_output_stops_with_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    # A controller that returns NaN cannot be provoked with valid inputs; patching step() stands in
    # for a faulty controller implementation.
    scenario = paper(0.1)
    plant, drive, ctrl = _in_process_pieces(scenario)
    try:
        monkeypatch.setattr(ctrl.controller, "step_values", lambda t, m, dt: [math.nan, 0.0])
        with pytest.raises(FloatingPointError, match="non-finite torque"):
            _cycle(drive, ctrl)
    finally:
        plant.close()


def test_command_latency_runs_from_the_sync_sent_and_from_the_release() -> None:
    # Clock values given by hand: release at 10.0 s, Sync handed to the transport 150 µs later,
    # the commands back 400 µs after the release; the drive records 250 µs and 400 µs for each.
    plant, drive, ctrl = _in_process_pieces(paper(0.01))
    try:
        commands = []
        for frame in drive.cycle_frames(10.0):
            commands += ctrl.on_frame(frame, 10.0001)
        drive.sync_sent(10.00015)
        for frame in commands:
            drive.on_frame(frame, 10.0004, True)
        # Two samples each; min and max are kept exact (the percentiles within the stated bound).
        for series, expected in ((drive.stats.latency_us, 250.0), (drive.stats.release_to_command_us, 400.0)):
            figures = series.figures()
            assert figures["count"] == 2
            assert figures["min"] == pytest.approx(expected, abs=1e-6)
            assert figures["max"] == pytest.approx(expected, abs=1e-6)
    finally:
        plant.close()
