"""The fast codec's copy of the frame layout, and its check against the DBC.

The DBC (protocol/fjr_drive.dbc) is the source of truth. This module restates its layout as constants so
that the hot path can pack bits with integer operations instead of cantools; ``verify_layout(db)``
compares every constant with the DBC and raises ProtocolDefinitionError on any difference, and
DriveCodec calls it on construction, so the two cannot drift apart silently.

Arbitration id (11 bit) = function_code << 7 | node_id (CiA 301 style: the function code gives the
priority, the low 7 bits the node). Node ids 1..8 are defined in the DBC; 0 is the broadcast Sync.

Most messages carry the E2E Profile 1 header (CRC at bits 0-7, alive counter at bits 8-11). Two do not:
Sync (one byte, the cycle counter k mod 256, like the CiA 301 SYNC counter) and FeedbackCompact (alive
counter at bits 0-3, no CRC, so that four values fit in 60 bits). ``MessageSpec.crc`` and
``MessageSpec.counter_start`` say which header a message has.
"""

from __future__ import annotations

from dataclasses import dataclass

from .errors import ProtocolDefinitionError

NODE_IDS = tuple(range(1, 9))
COUNTER_MODULUS = 15  # E2E Profile 1: counter 0..14, 15 is invalid
CRC_SIGNAL = "CRC"
COUNTER_SIGNAL = "Counter"


@dataclass(frozen=True, slots=True)
class FieldSpec:
    """One signal: little-endian (Intel) bit field at ``start`` (LSB) of ``length`` bits."""

    signal: str
    start: int
    length: int
    signed: bool
    scale: float  # 1 for integer/enum/bool fields
    minimum: float
    maximum: float

    @property
    def is_integer(self) -> bool:
        return self.scale == 1 and isinstance(self.scale, int)


@dataclass(frozen=True, slots=True)
class MessageSpec:
    """One message type: function code, DLC, FD flag, its data fields and its E2E header.

    ``crc``: byte 0 is the E2E Profile 1 CRC-8. ``counter_start``: LSB of the 4-bit alive counter, or
    None if the message has no counter (Sync).
    """

    name: str
    function_code: int
    dlc: int
    fd: bool
    fields: tuple[FieldSpec, ...]
    crc: bool = True
    counter_start: int | None = 8

    @property
    def e2e_fields(self) -> tuple[FieldSpec, ...]:
        """The CRC and Counter signals this message has (in the DBC like any other signal)."""
        crc = (FieldSpec(CRC_SIGNAL, 0, 8, False, 1, 0, 255),) if self.crc else ()
        if self.counter_start is None:
            return crc
        return crc + (FieldSpec(COUNTER_SIGNAL, self.counter_start, 4, False, 1, 0, COUNTER_MODULUS - 1),)

    def arbitration_id(self, node_id: int) -> int:
        return self.function_code << 7 | node_id

    def dbc_name(self, node_id: int) -> str:
        return self.name if self.function_code == SYNC_FUNCTION else f"{self.name}_N{node_id}"


SYNC_FUNCTION = 1
TORQUE_NM = dict(scale=0.002, minimum=-524.288, maximum=524.286)
TORQUE_LIMIT_NM = dict(scale=0.002, minimum=0, maximum=524.286)
POSITION_RAD = dict(scale=2e-06, minimum=-16.777216, maximum=16.777214)  # 24 bit (split, FD)
VELOCITY_RAD_S = dict(scale=5e-05, minimum=-26.2144, maximum=26.21435)  # 20 bit (split, FD)
# FeedbackCompact: the controller amplifies noise on the link state far more than on the motor state
# (docs/protocol.md, "Why these ranges and resolutions"), so the link values get most of the 60 bits
COMPACT_LINK_POSITION_RAD = dict(scale=4e-06, minimum=-4.194304, maximum=4.1943)  # 21 bit
COMPACT_LINK_VELOCITY_RAD_S = dict(scale=0.0002, minimum=-6.5536, maximum=6.5534)  # 16 bit
COMPACT_MOTOR_POSITION_RAD = dict(scale=0.001, minimum=-4.096, maximum=4.095)  # 13 bit, r*qm
COMPACT_MOTOR_VELOCITY_RAD_S = dict(scale=0.02, minimum=-10.24, maximum=10.22)  # 10 bit, r*qmd
SYNC_MODULUS = 256  # Sync carries k mod 256 (CiA 301 SYNC counter byte)

SYNC = MessageSpec(
    "Sync",
    SYNC_FUNCTION,
    1,
    False,
    (FieldSpec("Cycle", 0, 8, False, 1, 0, SYNC_MODULUS - 1),),
    crc=False,
    counter_start=None,
)
TORQUE_COMMAND = MessageSpec(
    "TorqueCommand",
    2,
    4,
    False,
    (
        FieldSpec("Enable", 12, 1, False, 1, 0, 1),
        FieldSpec("Torque", 13, 19, True, **TORQUE_NM),
    ),
)
FEEDBACK_LINK = MessageSpec(
    "FeedbackLink",
    3,
    7,
    False,
    (
        FieldSpec("LinkPosition", 12, 24, True, **POSITION_RAD),
        FieldSpec("LinkVelocity", 36, 20, True, **VELOCITY_RAD_S),
    ),
)
FEEDBACK_MOTOR = MessageSpec(
    "FeedbackMotor",
    4,
    7,
    False,
    (
        FieldSpec("MotorPositionLink", 12, 24, True, **POSITION_RAD),
        FieldSpec("MotorVelocityLink", 36, 20, True, **VELOCITY_RAD_S),
    ),
)
FEEDBACK_FD = MessageSpec(
    "FeedbackFD",
    5,
    16,
    True,
    (
        FieldSpec("LinkPosition", 12, 24, True, **POSITION_RAD),
        FieldSpec("LinkVelocity", 36, 20, True, **VELOCITY_RAD_S),
        FieldSpec("MotorPositionLink", 56, 24, True, **POSITION_RAD),
        FieldSpec("MotorVelocityLink", 80, 20, True, **VELOCITY_RAD_S),
    ),
)
DRIVE_STATUS = MessageSpec(
    "DriveStatus",
    6,
    8,
    False,
    (
        FieldSpec("State", 12, 3, False, 1, 0, 3),
        FieldSpec("Saturated", 15, 1, False, 1, 0, 1),
        FieldSpec("WatchdogTripped", 16, 1, False, 1, 0, 1),
        FieldSpec("FaultCode", 17, 7, False, 1, 0, 5),
        FieldSpec("TorqueApplied", 24, 19, True, **TORQUE_NM),
        FieldSpec("TorqueLimit", 43, 18, False, **TORQUE_LIMIT_NM),
    ),
)
DRIVE_COUNTERS = MessageSpec(
    "DriveCounters",
    7,
    8,
    False,
    (
        FieldSpec("RxOkCount", 16, 24, False, 1, 0, 16777215),
        FieldSpec("RxErrorCount", 40, 12, False, 1, 0, 4095),
        FieldSpec("RxLostCount", 52, 12, False, 1, 0, 4095),
    ),
)
TORQUE_LIMIT_CONFIG = MessageSpec(
    "TorqueLimitConfig", 8, 4, False, (FieldSpec("TorqueLimit", 14, 18, False, **TORQUE_LIMIT_NM),)
)
FEEDBACK_COMPACT = MessageSpec(
    "FeedbackCompact",
    10,
    8,
    False,
    (
        FieldSpec("LinkPosition", 4, 21, True, **COMPACT_LINK_POSITION_RAD),
        FieldSpec("LinkVelocity", 25, 16, True, **COMPACT_LINK_VELOCITY_RAD_S),
        FieldSpec("MotorPositionLink", 41, 13, True, **COMPACT_MOTOR_POSITION_RAD),
        FieldSpec("MotorVelocityLink", 54, 10, True, **COMPACT_MOTOR_VELOCITY_RAD_S),
    ),
    crc=False,
    counter_start=0,
)
TORQUE_LIMIT_ACK = MessageSpec(
    "TorqueLimitAck",
    9,
    4,
    False,
    (
        FieldSpec("Result", 12, 2, False, 1, 0, 2),
        FieldSpec("TorqueLimit", 14, 18, False, **TORQUE_LIMIT_NM),
    ),
)

MESSAGE_SPECS: tuple[MessageSpec, ...] = (
    SYNC,
    TORQUE_COMMAND,
    FEEDBACK_LINK,
    FEEDBACK_MOTOR,
    FEEDBACK_FD,
    DRIVE_STATUS,
    DRIVE_COUNTERS,
    TORQUE_LIMIT_CONFIG,
    TORQUE_LIMIT_ACK,
    FEEDBACK_COMPACT,
)

FEEDBACK_LAYOUTS = ("compact", "split", "fd")
FEEDBACK_SPECS: dict[str, tuple[MessageSpec, ...]] = {
    "compact": (FEEDBACK_COMPACT,),  # classic CAN, one 8-byte frame per joint, no CRC
    "split": (FEEDBACK_LINK, FEEDBACK_MOTOR),  # classic CAN, two E2E frames per joint, full resolution
    "fd": (FEEDBACK_FD,),  # CAN FD, one 16-byte E2E frame per joint, full resolution
}


def node_ids_of(spec: MessageSpec) -> tuple[int, ...]:
    """Node ids a message exists for: 0 for the broadcast Sync, NODE_IDS otherwise."""
    return (0,) if spec.function_code == SYNC_FUNCTION else NODE_IDS


def verify_layout(db) -> None:  # db: cantools.database.can.Database
    """Raise ProtocolDefinitionError unless every MESSAGE_SPECS entry matches the DBC exactly."""
    problems: list[str] = []
    expected_names = set()
    for spec in MESSAGE_SPECS:
        for node_id in node_ids_of(spec):
            name = spec.dbc_name(node_id)
            expected_names.add(name)
            try:
                message = db.get_message_by_name(name)
            except KeyError:
                problems.append(f"message {name} missing from the DBC")
                continue
            if message.frame_id != spec.arbitration_id(node_id) or message.is_extended_frame:
                problems.append(
                    f"{name}: expected 11-bit id 0x{spec.arbitration_id(node_id):03X}, "
                    f"DBC has 0x{message.frame_id:X}"
                )
            if message.length != spec.dlc:
                problems.append(f"{name}: expected DLC {spec.dlc}, DBC has {message.length}")
            if bool(message.is_fd) != spec.fd:
                problems.append(f"{name}: expected is_fd={spec.fd}, DBC has {message.is_fd}")
            fields = spec.e2e_fields + spec.fields
            dbc_signals = {signal.name: signal for signal in message.signals}
            if set(dbc_signals) != {field.signal for field in fields}:
                problems.append(
                    f"{name}: expected signals {sorted(f.signal for f in fields)}, "
                    f"DBC has {sorted(dbc_signals)}"
                )
                continue
            for field in fields:
                signal = dbc_signals[field.signal]
                found = (
                    signal.start,
                    signal.length,
                    signal.is_signed,
                    signal.scale,
                    signal.offset,
                    signal.minimum,
                    signal.maximum,
                    signal.byte_order,
                    signal.is_float,
                )
                wanted = (
                    field.start,
                    field.length,
                    field.signed,
                    field.scale,
                    0,
                    field.minimum,
                    field.maximum,
                    "little_endian",
                    False,
                )
                if found != wanted:
                    problems.append(f"{name}.{field.signal}: expected {wanted}, DBC has {found}")
    extra = {message.name for message in db.messages} - expected_names
    if extra:
        problems.append(f"DBC has messages the codec does not know: {sorted(extra)}")
    if problems:
        raise ProtocolDefinitionError("fast codec layout disagrees with the DBC: " + "; ".join(problems))
