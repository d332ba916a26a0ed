"""The emulated drive's rules (bridge.cycle.drive_unit.DriveUnit) on simulation time.

Expected behaviour is written out from the rules in docs/protocol.md (state machine, watchdog,
clamp), not taken from the implementation.
"""

from __future__ import annotations

import pytest

from bridge.cycle.drive_unit import DriveUnit
from bridge.protocol import DriveState, FaultCode

DT = 0.001


def unit(limit: float = 50.0, watchdog_ms: float = 20.0) -> DriveUnit:
    return DriveUnit(node_id=1, torque_limit_nm=limit, watchdog_s=watchdog_ms / 1000.0)


def test_starts_disabled_and_applies_nothing() -> None:
    drive = unit()
    assert drive.state is DriveState.DISABLED
    assert drive.torque_for_step(0.0) == 0.0


@pytest.mark.parametrize(
    ("command", "applied", "saturated"),
    [(10.0, 10.0, False), (50.0, 50.0, False), (50.001, 50.0, True), (-80.0, -50.0, True), (0.0, 0.0, False)],
)
def test_clamps_to_limit_and_flags_exactly_when_clamping(
    command: float, applied: float, saturated: bool
) -> None:
    drive = unit()
    drive.accept_command(0.0, command, enable=True)
    assert drive.torque_for_step(0.0) == applied
    assert drive.saturated is saturated


def test_watchdog_trips_exactly_at_configured_age_and_latches() -> None:
    drive = unit(watchdog_ms=20.0)
    drive.accept_command(0.100, 5.0, enable=True)
    # Zero-order hold while the command is younger than 20 ms.
    for k in range(1, 20):
        assert drive.torque_for_step(0.100 + k * DT) == 5.0
    assert drive.torque_for_step(0.100 + 20 * DT) == 0.0
    assert drive.state is DriveState.FAULT
    assert drive.fault_code is FaultCode.WATCHDOG_EXPIRED
    assert drive.watchdog_trips == 1
    assert drive.watchdog_trip_times_s == [pytest.approx(0.120, abs=1e-12)]
    # Streaming enable = 1 does not clear the fault: it needs enable = 0 first.
    drive.accept_command(0.121, 5.0, enable=True)
    assert drive.torque_for_step(0.121) == 0.0
    drive.accept_command(0.122, 5.0, enable=False)
    assert drive.torque_for_step(0.122) == 0.0
    assert drive.state is DriveState.FAULT
    drive.accept_command(0.123, 7.0, enable=True)
    assert drive.state is DriveState.ENABLED
    assert drive.torque_for_step(0.123) == 7.0
    assert drive.watchdog_trips == 1


def test_invalid_commands_do_not_feed_the_watchdog() -> None:
    drive = unit(watchdog_ms=5.0)
    drive.accept_command(0.0, 1.0, enable=True)
    for k in range(1, 5):
        drive.reject_command()
        assert drive.torque_for_step(k * DT) == 1.0
    drive.reject_command()
    assert drive.torque_for_step(5 * DT) == 0.0
    assert drive.rx_invalid == 5
    assert drive.rx_ok == 1


def test_enable_zero_disables_without_fault() -> None:
    drive = unit()
    drive.accept_command(0.0, 3.0, enable=True)
    drive.accept_command(0.001, 3.0, enable=False)
    assert drive.state is DriveState.DISABLED
    assert drive.torque_for_step(0.001) == 0.0
    assert drive.fault_code is FaultCode.NONE


def test_torque_limit_configuration_is_capped_by_the_drive_maximum() -> None:
    drive = DriveUnit(node_id=1, torque_limit_nm=50.0, watchdog_s=0.02, max_torque_limit_nm=100.0)
    assert drive.set_torque_limit(30.0) == (30.0, False)
    drive.accept_command(0.0, 40.0, enable=True)
    assert drive.torque_for_step(0.0) == 30.0
    assert drive.set_torque_limit(500.0) == (100.0, True)


def test_a_reboot_forgets_the_state_keeps_the_counts_and_waits_for_a_configuration() -> None:
    drive = DriveUnit(node_id=1, torque_limit_nm=50.0, watchdog_s=0.02, max_torque_limit_nm=100.0)
    drive.set_torque_limit(20.0)
    drive.accept_command(0.0, 30.0, True)
    assert drive.torque_for_step(0.0) == 20.0
    drive.torque_for_step(0.05)  # watchdog: FAULT
    assert drive.state is DriveState.FAULT and drive.watchdog_trips == 1
    drive.reboot()
    assert (drive.state, drive.fault_code, drive.torque_limit_nm) == (
        DriveState.NOT_CONFIGURED,
        FaultCode.NONE,
        50.0,  # the power-on limit, not the configured 20
    )
    assert (drive.rx_ok, drive.watchdog_trips, drive.reboots) == (1, 1, 1)  # the run's counts stay
    assert drive.torque_for_step(0.06) == 0.0
    assert drive.set_torque_limit(30.0) == (30.0, False)
    assert drive.state is DriveState.DISABLED  # configured: a plain enable brings it up, no acknowledge
    drive.accept_command(0.07, 25.0, True)
    assert drive.state is DriveState.ENABLED and drive.torque_for_step(0.07) == 25.0
