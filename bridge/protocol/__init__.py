"""The fjr-hil servo-drive CAN protocol: DBC, typed messages, E2E-protected codec, counter checking.

``bridge/protocol/fjr_drive.dbc`` is the single source of truth for the wire format; see docs/protocol.md.

>>> codec = DriveCodec()
>>> command = TorqueCommand(1, torque_nm=-1.0, enable=True, counter=3)
>>> arbitration_id, data = codec.encode_torque_command(command)
>>> hex(arbitration_id), len(data)
('0x101', 4)
>>> codec.decode(arbitration_id, data)
TorqueCommand(node_id=1, torque_nm=-1.0, enable=True, counter=3)
"""

from __future__ import annotations

from .codec import BACKENDS, DriveCodec, FeedbackLayout, Frame, RangeViolation, join_feedback
from .dbc import DBC_NAME, dbc_path, load_database
from .e2e import (
    E2ECheck,
    E2EReceiver,
    E2EStatus,
    SyncCheck,
    SyncReceiver,
    counter_for_cycle,
    next_counter,
)
from .errors import (
    CounterError,
    CrcMismatchError,
    FrameError,
    NonFiniteError,
    OutOfRangeError,
    ProtocolDefinitionError,
    UnknownFrameError,
    WrongDlcError,
)
from .layout import (
    COUNTER_MODULUS,
    FEEDBACK_LAYOUTS,
    MESSAGE_SPECS,
    NODE_IDS,
    SYNC_MODULUS,
    verify_layout,
)
from .messages import (
    DriveCounters,
    DriveState,
    DriveStatus,
    FaultCode,
    Feedback,
    FeedbackLink,
    FeedbackMotor,
    LimitResult,
    Message,
    Sync,
    TorqueCommand,
    TorqueLimitAck,
    TorqueLimitConfig,
)
from .quantize import WireValues, quantize_feedback, quantize_torque, quantize_torque_limit

__all__ = [
    "BACKENDS",
    "COUNTER_MODULUS",
    "DBC_NAME",
    "FEEDBACK_LAYOUTS",
    "MESSAGE_SPECS",
    "NODE_IDS",
    "SYNC_MODULUS",
    "CounterError",
    "CrcMismatchError",
    "DriveCodec",
    "DriveCounters",
    "DriveState",
    "DriveStatus",
    "E2ECheck",
    "E2EReceiver",
    "E2EStatus",
    "FaultCode",
    "Feedback",
    "FeedbackLayout",
    "FeedbackLink",
    "FeedbackMotor",
    "Frame",
    "FrameError",
    "LimitResult",
    "Message",
    "NonFiniteError",
    "OutOfRangeError",
    "ProtocolDefinitionError",
    "RangeViolation",
    "Sync",
    "SyncCheck",
    "SyncReceiver",
    "TorqueCommand",
    "TorqueLimitAck",
    "TorqueLimitConfig",
    "UnknownFrameError",
    "WireValues",
    "WrongDlcError",
    "counter_for_cycle",
    "dbc_path",
    "join_feedback",
    "load_database",
    "next_counter",
    "quantize_feedback",
    "quantize_torque",
    "quantize_torque_limit",
    "verify_layout",
]
