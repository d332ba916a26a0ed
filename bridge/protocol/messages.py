"""Decoded drive-protocol messages (plain frozen dataclasses) and their enums.

Physical units are SI: rad, rad/s, N·m. Motor quantities are in motor units (``qm_rad`` = motor shaft
angle); on the wire they travel referred to the link side (``r * qm``), see docs/protocol.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum


class DriveState(IntEnum):
    """Drive state reported in DriveStatus.State."""

    DISABLED = 0  # no torque; waits for enable = 1
    ENABLED = 1  # applies valid torque commands
    FAULT = 2  # safe torque off, latched until a valid command with enable = 0, then enable = 1
    NOT_CONFIGURED = 3  # after a reboot: no torque, commands refused until a TorqueLimitConfig


class FaultCode(IntEnum):
    """Latched fault cause reported in DriveStatus.FaultCode (NONE unless State is FAULT)."""

    NONE = 0
    WATCHDOG_EXPIRED = 1  # no valid command for watchdog_ms
    INVALID_COMMANDS = 2  # too many consecutive invalid commands
    FMU_ERROR = 3  # the plant FMU failed
    FEEDBACK_RANGE = 4  # plant state outside the encodable feedback range
    INTERNAL = 5  # any other emulator error


class LimitResult(IntEnum):
    """Outcome of a TorqueLimitConfig, reported in TorqueLimitAck.Result."""

    ACCEPTED = 0
    CLAMPED = 1  # the drive applied its own maximum instead
    REJECTED = 2  # not applied (e.g. invalid in the current state); the old limit stays


@dataclass(frozen=True, slots=True)
class TorqueCommand:
    """Controller -> drive, every cycle: link-side torque setpoint."""

    node_id: int
    torque_nm: float
    enable: bool
    counter: int


@dataclass(frozen=True, slots=True)
class Feedback:
    """Drive -> controller, every cycle: link and motor state.

    On the wire: one FeedbackCompact (classic CAN default), one FeedbackFD (CAN FD), or FeedbackLink +
    FeedbackMotor (classic CAN, full resolution; decoded separately, see ``join_feedback``).
    """

    node_id: int
    q_rad: float
    qd_rad_s: float
    qm_rad: float
    qmd_rad_s: float
    counter: int


@dataclass(frozen=True, slots=True)
class FeedbackLink:
    """Classic-CAN half of Feedback: link state."""

    node_id: int
    q_rad: float
    qd_rad_s: float
    counter: int


@dataclass(frozen=True, slots=True)
class FeedbackMotor:
    """Classic-CAN half of Feedback: motor state (motor units; link-referred on the wire)."""

    node_id: int
    qm_rad: float
    qmd_rad_s: float
    counter: int


@dataclass(frozen=True, slots=True)
class DriveStatus:
    """Drive -> controller, every ``status_divider``-th cycle."""

    node_id: int
    state: DriveState
    fault_code: FaultCode
    saturated: bool
    watchdog_tripped: bool
    tau_applied_nm: float
    torque_limit_nm: float
    counter: int


@dataclass(frozen=True, slots=True)
class DriveCounters:
    """Drive -> controller, every ``counters_divider``-th cycle: command reception counts (wrapping)."""

    node_id: int
    rx_ok_count: int  # modulo 2**24
    rx_error_count: int  # modulo 2**12
    rx_lost_count: int  # modulo 2**12
    counter: int


@dataclass(frozen=True, slots=True)
class TorqueLimitConfig:
    """Controller -> drive, on demand: set the symmetric torque limit; answered by TorqueLimitAck."""

    node_id: int
    torque_limit_nm: float
    counter: int


@dataclass(frozen=True, slots=True)
class TorqueLimitAck:
    """Drive -> controller, once per TorqueLimitConfig received."""

    node_id: int
    result: LimitResult
    torque_limit_nm: float
    counter: int


@dataclass(frozen=True, slots=True)
class Sync:
    """Broadcast once per control cycle by the cycle owner (the drive emulator): carries cycle k.

    Encoding takes any k >= 0 and sends the one byte k % 256 (as the CiA 301 SYNC counter); a decoded
    Sync has ``cycle = k % 256``. Receivers unwrap it: ``k = k_prev + (c - c_prev) % 256``.
    """

    cycle: int


Message = (
    TorqueCommand
    | Feedback
    | FeedbackLink
    | FeedbackMotor
    | DriveStatus
    | DriveCounters
    | TorqueLimitConfig
    | TorqueLimitAck
    | Sync
)
