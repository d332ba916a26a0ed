"""The emulated servo drive's rules, one instance per joint, on simulation time only.

State machine (docs/protocol.md): DISABLED → ENABLED on a valid command with enable = 1;
ENABLED → DISABLED on enable = 0; any state → FAULT (safe torque off, torque 0) when no valid
command arrived for ``watchdog_ms``; FAULT is latched until a valid command with enable = 0
(acknowledge) followed by enable = 1. Invalid commands are never applied: they are counted and
do not feed the watchdog. A valid command is held (zero-order hold) until the next one. A reboot
(power lost: :meth:`DriveUnit.reboot`) forgets everything but the run's counts and leaves the drive
NOT_CONFIGURED: no torque, commands refused, until a TorqueLimitConfig makes it DISABLED again.

Time is the simulation time of the control cycle, so the watchdog trips at the same cycle in
every run of a lockstep scenario, whatever the wall clock does.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from bridge.protocol.messages import DriveState, FaultCode

# The members the per-cycle rules compare with, as module constants: on Python 3.11 reading an
# enum member off its class costs ~90 ns, a global ~10 ns (measured), and a cycle reads a dozen.
_ENABLED, _DISABLED, _FAULT, _NOT_CONFIGURED = (
    DriveState.ENABLED,
    DriveState.DISABLED,
    DriveState.FAULT,
    DriveState.NOT_CONFIGURED,
)
_NO_FAULT, _WATCHDOG_EXPIRED = FaultCode.NONE, FaultCode.WATCHDOG_EXPIRED

# Half a microsecond of slack so that k * dt reaching watchdog_ms exactly counts as expired.
_TIME_EPS_S = 5e-7


@dataclass(slots=True)
class DriveUnit:
    node_id: int
    torque_limit_nm: float
    watchdog_s: float
    max_torque_limit_nm: float = 1000.0
    state: DriveState = DriveState.DISABLED
    fault_code: FaultCode = FaultCode.NONE
    setpoint_nm: float = 0.0
    last_valid_time_s: float | None = None
    fault_acknowledged: bool = False
    watchdog_trips: int = 0
    watchdog_trip_times_s: list[float] = field(default_factory=list)
    rx_ok: int = 0
    rx_invalid: int = 0
    saturated: bool = False
    applied_nm: float = 0.0
    reboots: int = 0
    power_on_limit_nm: float = field(init=False, default=0.0)

    def __post_init__(self) -> None:
        self.power_on_limit_nm = self.torque_limit_nm  # what a reboot comes back with

    def reboot(self) -> None:
        """Power lost: every state but the run's counts is gone; the drive waits to be configured."""
        self.reboots += 1
        self.state = _NOT_CONFIGURED
        self.fault_code = _NO_FAULT
        self.fault_acknowledged = False
        self.setpoint_nm = 0.0
        self.last_valid_time_s = None
        self.saturated = False
        self.applied_nm = 0.0
        self.torque_limit_nm = self.power_on_limit_nm

    def accept_command(self, time_s: float, torque_nm: float, enable: bool) -> None:
        """A command that passed every check (CRC, counter, range, finite) for the cycle at ``time_s``."""
        self.rx_ok += 1
        self.last_valid_time_s = time_s
        self.setpoint_nm = torque_nm
        if self.state is _FAULT:
            if not enable:
                self.fault_acknowledged = True
            elif self.fault_acknowledged:
                self._clear_fault()
                self.state = _ENABLED
        elif enable:
            self.state = _ENABLED
        else:
            self.state = _DISABLED

    def reject_command(self) -> None:
        self.rx_invalid += 1

    def _clear_fault(self) -> None:
        self.fault_code = _NO_FAULT
        self.fault_acknowledged = False

    def trip(self, time_s: float, code: FaultCode) -> None:
        if self.state is not _FAULT:
            self.state = _FAULT
            self.fault_code = code
            self.fault_acknowledged = False
            if code is _WATCHDOG_EXPIRED:
                self.watchdog_trips += 1
                self.watchdog_trip_times_s.append(time_s)

    def set_torque_limit(self, requested_nm: float) -> tuple[float, bool]:
        """Apply a configured limit; returns (limit in force, whether it was clamped)."""
        clamped = requested_nm > self.max_torque_limit_nm
        self.torque_limit_nm = min(requested_nm, self.max_torque_limit_nm)
        if self.state is _NOT_CONFIGURED:
            self.state = _DISABLED  # configured again after a reboot
        return self.torque_limit_nm, clamped

    def torque_for_step(self, time_s: float) -> float:
        """Torque to apply over the step starting at ``time_s`` (after the watchdog check)."""
        if self.state is _ENABLED:
            age = time_s - (self.last_valid_time_s if self.last_valid_time_s is not None else 0.0)
            if age + _TIME_EPS_S >= self.watchdog_s:
                self.trip(time_s, _WATCHDOG_EXPIRED)
        if self.state is not _ENABLED:
            self.saturated = False
            self.applied_nm = 0.0
            return 0.0
        limit = self.torque_limit_nm
        value = self.setpoint_nm
        # = min(max(value, -limit), limit), written out (the per-cycle path)
        applied = limit if value > limit else (-limit if value < -limit else value)
        self.saturated = value > limit or value < -limit  # = abs(value) > limit
        self.applied_nm = applied
        return applied

    @property
    def watchdog_tripped(self) -> bool:
        return self.state is _FAULT and self.fault_code is _WATCHDOG_EXPIRED


class AdaptedUnit:
    """Another profile's drive seen through DriveUnit's interface, so that the drive end's records,
    health and report read it as they read a native drive. Subclasses give ``state``,
    ``fault_code``, ``applied_nm``, ``torque_limit_nm``, ``watchdog_trips`` and ``torque_for_step``."""

    def __init__(self, node_id: int, gear_ratio: float) -> None:
        self.node_id = node_id
        self.gear_ratio = gear_ratio
        self.rx_ok = 0
        self.rx_invalid = 0
        self.reboots = 0
        self.saturated = False
        self.watchdog_trip_times_s: list[float] = []

    @property
    def watchdog_tripped(self) -> bool:
        return self.fault_code is _WATCHDOG_EXPIRED  # type: ignore[attr-defined]

    def accept_command(self, time_s: float, torque_nm: float, enable: bool) -> None:
        self.rx_ok += 1  # the profile's drive took the command itself, from its frame

    def reject_command(self) -> None:
        self.rx_invalid += 1
