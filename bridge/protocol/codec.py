"""Encode and decode drive-protocol frames: a fast integer-ops codec and the cantools reference.

Both backends share the message <-> signal mapping, the E2E CRC and all validation that is not range
checking; they differ only in how signal values become bits (``_FastPacker`` with shifts and masks,
``_CantoolsPacker`` with ``Message.encode(strict=True)`` / ``Message.decode``). The tests prove the two
byte-identical for every message.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import cantools

from ..crc import e2e_p01_crc
from . import layout
from .errors import (
    CounterError,
    CrcMismatchError,
    FrameError,
    NonFiniteError,
    OutOfRangeError,
    UnknownFrameError,
    WrongDlcError,
)
from .layout import COUNTER_MODULUS, FieldSpec, MessageSpec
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

Frame = tuple[int, bytes]
BACKENDS = ("fast", "cantools")

_UNITS = {
    "Torque": "N·m",
    "TorqueApplied": "N·m",
    "TorqueLimit": "N·m",
    "LinkPosition": "rad",
    "MotorPositionLink": "rad",
    "LinkVelocity": "rad/s",
    "MotorVelocityLink": "rad/s",
}


def _where(spec: MessageSpec, node_id: int, field: str) -> str:
    return f"{spec.dbc_name(node_id)}.{field}"


def _range_error(spec: MessageSpec, node_id: int, field: FieldSpec, value: Any) -> OutOfRangeError:
    unit = _UNITS.get(field.signal, "")
    return OutOfRangeError(
        f"{_where(spec, node_id, field.signal)}: expected {field.minimum} <= value <= "
        f"{field.maximum}{' ' + unit if unit else ''}, found {value!r}"
    )


class _FastPacker:
    """Bit packing with Python integers; range rule identical to cantools' strict encode."""

    def pack(self, spec: MessageSpec, node_id: int, counter: int, values: Mapping[str, Any]) -> bytearray:
        word = counter << 8
        for field in spec.fields:
            value = values[field.signal]
            if field.is_integer:
                if value < field.minimum or value > field.maximum:
                    raise _range_error(spec, node_id, field, value)
                raw = value
            else:
                tolerance = field.scale * 1e-6  # cantools accepts this much beyond [min, max]
                if value < field.minimum - tolerance or value > field.maximum + tolerance:
                    raise _range_error(spec, node_id, field, value)
                raw = round(value / field.scale)
            word |= (raw & ((1 << field.length) - 1)) << field.start
        return bytearray(word.to_bytes(spec.dlc, "little"))

    def unpack(self, spec: MessageSpec, node_id: int, data: bytes) -> tuple[int, dict[str, Any]]:
        word = int.from_bytes(data, "little")
        values: dict[str, Any] = {}
        for field in spec.fields:
            raw = (word >> field.start) & ((1 << field.length) - 1)
            if field.signed and raw >> (field.length - 1):
                raw -= 1 << field.length
            values[field.signal] = raw if field.is_integer else raw * field.scale
        return (word >> 8) & 0xF, values


class _CantoolsPacker:
    """Reference path: cantools encodes and decodes every signal (CRC and Counter included)."""

    def __init__(self, db: cantools.database.can.Database) -> None:
        self._messages = {
            (spec.function_code, node_id): db.get_message_by_name(spec.dbc_name(node_id))
            for spec in layout.MESSAGE_SPECS
            for node_id in layout.node_ids_of(spec)
        }

    def pack(self, spec: MessageSpec, node_id: int, counter: int, values: Mapping[str, Any]) -> bytearray:
        message = self._messages[spec.function_code, node_id]
        signals = {layout.CRC_SIGNAL: 0, layout.COUNTER_SIGNAL: counter, **values}
        try:
            unprotected = message.encode(signals, strict=True)
            signals[layout.CRC_SIGNAL] = e2e_p01_crc(spec.arbitration_id(node_id), unprotected[1:])
            return bytearray(message.encode(signals, strict=True))
        except cantools.database.errors.EncodeError as error:
            raise OutOfRangeError(f"{spec.dbc_name(node_id)}: {error}") from None

    def unpack(self, spec: MessageSpec, node_id: int, data: bytes) -> tuple[int, dict[str, Any]]:
        message = self._messages[spec.function_code, node_id]
        decoded = message.decode(bytes(data), decode_choices=False, scaling=True)
        counter = decoded.pop(layout.COUNTER_SIGNAL)
        decoded.pop(layout.CRC_SIGNAL)
        return counter, decoded


def _check_finite(spec: MessageSpec, node_id: int, signal: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise OutOfRangeError(f"{_where(spec, node_id, signal)}: expected a number, found {value!r}")
    if not math.isfinite(value):
        raise NonFiniteError(f"{_where(spec, node_id, signal)}: expected a finite number, found {value!r}")
    return float(value)


def _check_int(spec: MessageSpec, node_id: int, signal: str, value: Any) -> int:
    if isinstance(value, bool):
        return int(value)
    if not isinstance(value, int):
        raise OutOfRangeError(f"{_where(spec, node_id, signal)}: expected an integer, found {value!r}")
    return int(value)


class DriveCodec:
    """Encode messages to ``(arbitration_id, data)`` and decode frames back, with E2E protection.

    Parameters:
        database     cantools Database of bridge/fjr_drive.dbc (None: load the packaged DBC)
        backend      "fast" (integer ops, default) or "cantools" (reference); byte-identical
        gear_ratio   r per node (mapping node_id -> r) or one r for all; the wire carries motor
                     quantities referred to the link side (r*qm, r*qmd); both ends must use the same r
        fd           True: Feedback travels as one 16-byte CAN FD frame; False: FeedbackLink + FeedbackMotor

    Stateless: alive counters are chosen by the sender and checked by an E2EReceiver per stream.
    """

    def __init__(
        self,
        database: cantools.database.can.Database | None = None,
        *,
        backend: str = "fast",
        gear_ratio: float | Mapping[int, float] = 1.0,
        fd: bool = False,
    ) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend: expected one of {BACKENDS}, found {backend!r}")
        if database is None:
            from . import load_database

            database = load_database()
        layout.verify_layout(database)
        self.database = database
        self.backend = backend
        self.fd = fd
        self._packer = _FastPacker() if backend == "fast" else _CantoolsPacker(database)
        ratios = (
            dict(gear_ratio)
            if isinstance(gear_ratio, Mapping)
            else dict.fromkeys(layout.NODE_IDS, gear_ratio)
        )
        for node_id, ratio in ratios.items():
            if not (isinstance(ratio, (int, float)) and math.isfinite(ratio) and ratio > 0):
                raise ValueError(f"gear_ratio[{node_id}]: expected a finite number > 0, found {ratio!r}")
        self._gear_ratio = ratios
        self._by_id: dict[int, tuple[MessageSpec, int]] = {
            spec.arbitration_id(node_id): (spec, node_id)
            for spec in layout.MESSAGE_SPECS
            for node_id in layout.node_ids_of(spec)
        }

    # ---- helpers -------------------------------------------------------------------------------------
    def gear_ratio(self, node_id: int) -> float:
        """The gear ratio r used for ``node_id``'s motor quantities."""
        try:
            return self._gear_ratio[node_id]
        except KeyError:
            raise OutOfRangeError(f"gear_ratio: no ratio configured for node {node_id}") from None

    def _protect(self, spec: MessageSpec, node_id: int, counter: Any, values: Mapping[str, Any]) -> Frame:
        if (
            isinstance(node_id, bool)
            or not isinstance(node_id, int)
            or node_id not in layout.node_ids_of(spec)
        ):
            raise OutOfRangeError(
                f"{spec.name}.node_id: expected one of {layout.node_ids_of(spec)}, found {node_id!r}"
            )
        if isinstance(counter, bool) or not isinstance(counter, int) or not 0 <= counter < COUNTER_MODULUS:
            raise OutOfRangeError(
                f"{spec.dbc_name(node_id)}.Counter: expected 0 <= counter <= "
                f"{COUNTER_MODULUS - 1}, found {counter!r}"
            )
        data = self._packer.pack(spec, node_id, counter, values)
        arbitration_id = spec.arbitration_id(node_id)
        data[0] = e2e_p01_crc(arbitration_id, memoryview(data)[1:])
        return arbitration_id, bytes(data)

    # ---- encoders ------------------------------------------------------------------------------------
    def encode_torque_command(self, msg: TorqueCommand) -> Frame:
        """Encode a TorqueCommand (DLC 4)."""
        spec, node = layout.TORQUE_COMMAND, msg.node_id
        return self._protect(
            spec,
            node,
            msg.counter,
            {
                "Enable": _check_int(spec, node, "Enable", msg.enable),
                "Torque": _check_finite(spec, node, "Torque", msg.torque_nm),
            },
        )

    def _motor_values(self, spec: MessageSpec, node: int, qm: Any, qmd: Any) -> dict[str, float]:
        ratio = self.gear_ratio(node)
        return {
            "MotorPositionLink": _check_finite(spec, node, "MotorPositionLink", qm) * ratio,
            "MotorVelocityLink": _check_finite(spec, node, "MotorVelocityLink", qmd) * ratio,
        }

    def encode_feedback_link(self, msg: FeedbackLink) -> Frame:
        """Encode a FeedbackLink (classic, DLC 7)."""
        spec, node = layout.FEEDBACK_LINK, msg.node_id
        return self._protect(
            spec,
            node,
            msg.counter,
            {
                "LinkPosition": _check_finite(spec, node, "LinkPosition", msg.q_rad),
                "LinkVelocity": _check_finite(spec, node, "LinkVelocity", msg.qd_rad_s),
            },
        )

    def encode_feedback_motor(self, msg: FeedbackMotor) -> Frame:
        """Encode a FeedbackMotor (classic, DLC 7); motor quantities are multiplied by r on the wire."""
        spec, node = layout.FEEDBACK_MOTOR, msg.node_id
        if node not in layout.NODE_IDS:
            raise OutOfRangeError(f"FeedbackMotor.node_id: expected one of {layout.NODE_IDS}, found {node!r}")
        return self._protect(
            spec, node, msg.counter, self._motor_values(spec, node, msg.qm_rad, msg.qmd_rad_s)
        )

    def encode_feedback(self, msg: Feedback) -> list[Frame]:
        """Encode a Feedback: one FeedbackFD frame if ``fd`` else FeedbackLink + FeedbackMotor frames."""
        if not self.fd:
            return [
                self.encode_feedback_link(FeedbackLink(msg.node_id, msg.q_rad, msg.qd_rad_s, msg.counter)),
                self.encode_feedback_motor(
                    FeedbackMotor(msg.node_id, msg.qm_rad, msg.qmd_rad_s, msg.counter)
                ),
            ]
        spec, node = layout.FEEDBACK_FD, msg.node_id
        if node not in layout.NODE_IDS:
            raise OutOfRangeError(f"FeedbackFD.node_id: expected one of {layout.NODE_IDS}, found {node!r}")
        values = {
            "LinkPosition": _check_finite(spec, node, "LinkPosition", msg.q_rad),
            "LinkVelocity": _check_finite(spec, node, "LinkVelocity", msg.qd_rad_s),
            **self._motor_values(spec, node, msg.qm_rad, msg.qmd_rad_s),
        }
        return [self._protect(spec, node, msg.counter, values)]

    def encode_drive_status(self, msg: DriveStatus) -> Frame:
        """Encode a DriveStatus (DLC 8)."""
        spec, node = layout.DRIVE_STATUS, msg.node_id
        return self._protect(
            spec,
            node,
            msg.counter,
            {
                "State": _check_int(spec, node, "State", msg.state),
                "Saturated": _check_int(spec, node, "Saturated", msg.saturated),
                "WatchdogTripped": _check_int(spec, node, "WatchdogTripped", msg.watchdog_tripped),
                "FaultCode": _check_int(spec, node, "FaultCode", msg.fault_code),
                "TorqueApplied": _check_finite(spec, node, "TorqueApplied", msg.tau_applied_nm),
                "TorqueLimit": _check_finite(spec, node, "TorqueLimit", msg.torque_limit_nm),
            },
        )

    def encode_drive_counters(self, msg: DriveCounters) -> Frame:
        """Encode DriveCounters (DLC 8); the sender wraps counts modulo their field size."""
        spec, node = layout.DRIVE_COUNTERS, msg.node_id
        return self._protect(
            spec,
            node,
            msg.counter,
            {
                "RxOkCount": _check_int(spec, node, "RxOkCount", msg.rx_ok_count),
                "RxErrorCount": _check_int(spec, node, "RxErrorCount", msg.rx_error_count),
                "RxLostCount": _check_int(spec, node, "RxLostCount", msg.rx_lost_count),
            },
        )

    def encode_torque_limit_config(self, msg: TorqueLimitConfig) -> Frame:
        """Encode a TorqueLimitConfig (DLC 4)."""
        spec, node = layout.TORQUE_LIMIT_CONFIG, msg.node_id
        return self._protect(
            spec,
            node,
            msg.counter,
            {"TorqueLimit": _check_finite(spec, node, "TorqueLimit", msg.torque_limit_nm)},
        )

    def encode_torque_limit_ack(self, msg: TorqueLimitAck) -> Frame:
        """Encode a TorqueLimitAck (DLC 4)."""
        spec, node = layout.TORQUE_LIMIT_ACK, msg.node_id
        return self._protect(
            spec,
            node,
            msg.counter,
            {
                "Result": _check_int(spec, node, "Result", msg.result),
                "TorqueLimit": _check_finite(spec, node, "TorqueLimit", msg.torque_limit_nm),
            },
        )

    def encode_sync(self, msg: Sync) -> Frame:
        """Encode a Sync (DLC 5); its alive counter is ``cycle % 15``."""
        spec = layout.SYNC
        cycle = _check_int(spec, 0, "Cycle", msg.cycle)
        counter = cycle % COUNTER_MODULUS if cycle >= 0 else 0
        return self._protect(spec, 0, counter, {"Cycle": cycle})

    def encode(self, msg: Message) -> list[Frame]:
        """Encode any message; returns a list because classic-CAN Feedback needs two frames."""
        encoder = _ENCODERS.get(type(msg))
        if encoder is None:
            raise TypeError(f"encode: expected a protocol message, found {type(msg).__name__}")
        if isinstance(msg, Feedback):
            return self.encode_feedback(msg)
        return [encoder(self, msg)]

    # ---- decoder -------------------------------------------------------------------------------------
    def decode(self, arbitration_id: int, data: bytes | bytearray | memoryview) -> Message:
        """Check and decode one frame; raises a FrameError subclass for anything malformed."""
        try:
            spec, node = self._by_id[arbitration_id]
        except (KeyError, TypeError):
            raise UnknownFrameError(
                f"frame id: expected a drive-protocol id, found {arbitration_id!r}"
            ) from None
        name = spec.dbc_name(node)
        if len(data) != spec.dlc:
            raise WrongDlcError(
                f"{name} (0x{arbitration_id:03X}): expected DLC {spec.dlc}, found {len(data)}"
            )
        crc = e2e_p01_crc(arbitration_id, memoryview(data)[1:])
        if crc != data[0]:
            raise CrcMismatchError(f"{name}.CRC: expected 0x{crc:02X}, found 0x{data[0]:02X}")
        counter, values = self._packer.unpack(spec, node, data)
        if counter >= COUNTER_MODULUS:
            raise OutOfRangeError(
                f"{name}.Counter: expected 0 <= counter <= {COUNTER_MODULUS - 1}, found {counter}"
            )
        for field in spec.fields:
            if field.is_integer and values[field.signal] > field.maximum:
                raise _range_error(spec, node, field, values[field.signal])
        return _DECODERS[spec.function_code](self, node, counter, values)


def _decode_sync(codec: DriveCodec, node: int, counter: int, v: dict[str, Any]) -> Sync:
    if counter != v["Cycle"] % COUNTER_MODULUS:
        raise CounterError(
            f"Sync.Counter: expected Cycle % {COUNTER_MODULUS} = {v['Cycle'] % COUNTER_MODULUS}, "
            f"found {counter}"
        )
    return Sync(v["Cycle"])


def _decode_feedback_fd(codec: DriveCodec, node: int, counter: int, v: dict[str, Any]) -> Feedback:
    ratio = codec.gear_ratio(node)
    return Feedback(
        node,
        v["LinkPosition"],
        v["LinkVelocity"],
        v["MotorPositionLink"] / ratio,
        v["MotorVelocityLink"] / ratio,
        counter,
    )


def _decode_feedback_motor(codec: DriveCodec, node: int, counter: int, v: dict[str, Any]) -> FeedbackMotor:
    ratio = codec.gear_ratio(node)
    return FeedbackMotor(node, v["MotorPositionLink"] / ratio, v["MotorVelocityLink"] / ratio, counter)


_DECODERS = {
    layout.SYNC.function_code: _decode_sync,
    layout.TORQUE_COMMAND.function_code: lambda c, n, k, v: TorqueCommand(
        n, v["Torque"], bool(v["Enable"]), k
    ),
    layout.FEEDBACK_LINK.function_code: lambda c, n, k, v: FeedbackLink(
        n, v["LinkPosition"], v["LinkVelocity"], k
    ),
    layout.FEEDBACK_MOTOR.function_code: _decode_feedback_motor,
    layout.FEEDBACK_FD.function_code: _decode_feedback_fd,
    layout.DRIVE_STATUS.function_code: lambda c, n, k, v: DriveStatus(
        n,
        DriveState(v["State"]),
        FaultCode(v["FaultCode"]),
        bool(v["Saturated"]),
        bool(v["WatchdogTripped"]),
        v["TorqueApplied"],
        v["TorqueLimit"],
        k,
    ),
    layout.DRIVE_COUNTERS.function_code: lambda c, n, k, v: DriveCounters(
        n, v["RxOkCount"], v["RxErrorCount"], v["RxLostCount"], k
    ),
    layout.TORQUE_LIMIT_CONFIG.function_code: lambda c, n, k, v: TorqueLimitConfig(n, v["TorqueLimit"], k),
    layout.TORQUE_LIMIT_ACK.function_code: lambda c, n, k, v: TorqueLimitAck(
        n, LimitResult(v["Result"]), v["TorqueLimit"], k
    ),
}

_ENCODERS = {
    TorqueCommand: DriveCodec.encode_torque_command,
    Feedback: DriveCodec.encode_feedback,
    FeedbackLink: DriveCodec.encode_feedback_link,
    FeedbackMotor: DriveCodec.encode_feedback_motor,
    DriveStatus: DriveCodec.encode_drive_status,
    DriveCounters: DriveCodec.encode_drive_counters,
    TorqueLimitConfig: DriveCodec.encode_torque_limit_config,
    TorqueLimitAck: DriveCodec.encode_torque_limit_ack,
    Sync: DriveCodec.encode_sync,
}


def join_feedback(link: FeedbackLink, motor: FeedbackMotor) -> Feedback:
    """Combine the two classic-CAN halves of one cycle's feedback; they must share node and counter."""
    if link.node_id != motor.node_id:
        raise FrameError(
            f"join_feedback: expected the same node, found link {link.node_id} and motor {motor.node_id}"
        )
    if link.counter != motor.counter:
        raise CounterError(
            f"join_feedback node {link.node_id}: expected equal counters, found link "
            f"{link.counter} and motor {motor.counter}"
        )
    return Feedback(link.node_id, link.q_rad, link.qd_rad_s, motor.qm_rad, motor.qmd_rad_s, link.counter)
