"""Encode and decode drive-protocol frames: a fast integer-ops codec and the cantools reference.

Both backends share the message <-> signal mapping, the E2E CRC and all validation that is not range
checking; they differ only in how signal values become bits (``_FastPacker`` with shifts and masks,
``_CantoolsPacker`` with ``Message.encode(strict=True)`` / ``Message.decode``). The tests prove the two
byte-identical for every message.

The hot path (per cycle: Feedback and Sync on the drive, TorqueCommand on the controller) avoids
per-call work: arbitration ids, CRC seeds (the register after the two Data ID bytes) and field masks
are computed once, exact ``float``/``int`` inputs skip the general type checks, and the CRC is a
256-entry table loop.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import cantools

from . import layout
from .crc import CRC8_TABLE, e2e_p01_crc, e2e_p01_seed
from .dbc import load_database
from .errors import (
    CounterError,
    CrcMismatchError,
    FrameError,
    NonFiniteError,
    OutOfRangeError,
    UnknownFrameError,
    WrongDlcError,
)
from .layout import COUNTER_MODULUS, FEEDBACK_LAYOUTS, SYNC_MODULUS, FieldSpec, MessageSpec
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
from .native import frame_plan_type

Frame = tuple[int, bytes]
BACKENDS = ("fast", "cantools")
FeedbackLayout = Literal["compact", "split", "fd"]

_UNITS = {
    "Torque": "N·m",
    "TorqueApplied": "N·m",
    "TorqueLimit": "N·m",
    "LinkPosition": "rad",
    "MotorPositionLink": "rad",
    "LinkVelocity": "rad/s",
    "MotorVelocityLink": "rad/s",
}
# arbitration id per function code and node; E2E CRC register after the Data ID bytes per id
_IDS: dict[int, dict[int, int]] = {
    spec.function_code: {node: spec.arbitration_id(node) for node in layout.node_ids_of(spec)}
    for spec in layout.MESSAGE_SPECS
}
_CRC_SEEDS: dict[int, int] = {
    arbitration_id: e2e_p01_seed(arbitration_id) for ids in _IDS.values() for arbitration_id in ids.values()
}


#: What each feedback signal measures, in words (a drive's trip names it: docs/protocol.md).
FEEDBACK_QUANTITIES = {
    "LinkPosition": "link position",
    "LinkVelocity": "link velocity",
    "MotorPositionLink": "motor position",
    "MotorVelocityLink": "motor velocity",
}


@dataclass(frozen=True)
class RangeViolation:
    """A feedback value its frame cannot carry: ``value`` (as the wire carries it: motor values
    link-referred, r·q_m) beyond ``bound``, the end of the signal's range [minimum, maximum]."""

    message: str  # the frame, as the DBC names it: FeedbackCompact_N2
    signal: str  # MotorVelocityLink
    value: float
    bound: float
    minimum: float
    maximum: float
    unit: str

    @property
    def quantity(self) -> str:
        return FEEDBACK_QUANTITIES.get(self.signal, self.signal)


def _where(spec: MessageSpec, node_id: int, field: str) -> str:
    return f"{spec.dbc_name(node_id)}.{field}"


def _range_error(spec: MessageSpec, node_id: int, field: FieldSpec, value: Any) -> OutOfRangeError:
    unit = _UNITS.get(field.signal, "")
    return OutOfRangeError(
        f"{_where(spec, node_id, field.signal)}: expected {field.minimum} <= value <= "
        f"{field.maximum}{' ' + unit if unit else ''}, found {value!r}"
    )


class _FastPacker:
    """Bit packing with Python integers; range rule identical to cantools' strict encode.

    Where the compiled FramePlan is installed (bridge/protocol/_native.c) it packs and unpacks the
    common cases the same way, byte for byte; whatever it declines (a value out of range, an int
    where a float is expected) takes the Python lines below, which raise the exact message.
    """

    def __init__(self, native: bool = True) -> None:
        # function code -> (counter start, has CRC, DLC, (field, start, mask, is integer, scale, low, high))
        self._encode_plan: dict[int, tuple[int | None, bool, int, tuple[tuple[Any, ...], ...]]] = {}
        self._decode_fields: dict[int, tuple[tuple[int, int, int, float | None], ...]] = {}
        for spec in layout.MESSAGE_SPECS:
            encode, decode = [], []
            for field in spec.fields:
                mask = (1 << field.length) - 1
                tolerance = 0 if field.is_integer else field.scale * 1e-6  # cantools' excess allowance
                encode.append(
                    (
                        field,
                        field.start,
                        mask,
                        field.is_integer,
                        field.scale,
                        field.minimum - tolerance,
                        field.maximum + tolerance,
                    )
                )
                sign_bit = 1 << (field.length - 1) if field.signed else 0
                decode.append((field.start, mask, sign_bit, None if field.is_integer else field.scale))
            self._encode_plan[spec.function_code] = (spec.counter_start, spec.crc, spec.dlc, tuple(encode))
            self._decode_fields[spec.function_code] = tuple(decode)
        plan_type, _why = frame_plan_type() if native else (None, "")
        #: function code -> compiled FramePlan (empty: the pure-Python path only)
        self.plans: dict[int, Any] = {}
        if plan_type is not None:
            table = bytes(CRC8_TABLE)
            for spec in layout.MESSAGE_SPECS:
                encode_fields = self._encode_plan[spec.function_code][3]
                fields = tuple(
                    (f.start, f.length, f.signed, f.is_integer, float(f.scale), float(low), float(high))
                    for (f, _start, _mask, _integer, _scale, low, high) in encode_fields
                )
                code = spec.function_code
                self.plans[code] = plan_type(spec.counter_start, spec.crc, spec.dlc, fields, table)

    def pack(
        self, spec: MessageSpec, node_id: int, arbitration_id: int, counter: int | None, values: Sequence[Any]
    ) -> bytes:
        plan = self.plans.get(spec.function_code)
        if plan is not None:
            data = plan.pack(counter or 0, _CRC_SEEDS.get(arbitration_id, 0), values)
            if data is not None:
                return data
        counter_start, crc, dlc, fields = self._encode_plan[spec.function_code]
        word = 0 if counter_start is None else counter << counter_start
        for (field, start, mask, integer, scale, low, high), value in zip(fields, values, strict=False):
            if not low <= value <= high:
                raise _range_error(spec, node_id, field, value)
            word |= ((value if integer else round(value / scale)) & mask) << start
        if not crc:
            return word.to_bytes(dlc, "little")
        body = (word >> 8).to_bytes(dlc - 1, "little")
        register, table = _CRC_SEEDS[arbitration_id], CRC8_TABLE
        for byte in body:
            register = table[register ^ byte]
        return bytes((register,)) + body

    def unpack(self, spec: MessageSpec, arbitration_id: int, data: bytes) -> tuple[int | None, list[Any]]:
        word = int.from_bytes(data, "little")
        values = []
        for start, mask, sign_bit, scale in self._decode_fields[spec.function_code]:
            raw = (word >> start) & mask
            if raw & sign_bit:
                raw -= mask + 1
            values.append(raw if scale is None else raw * scale)
        counter = None if spec.counter_start is None else (word >> spec.counter_start) & 0xF
        return counter, values


class _CantoolsPacker:
    """Reference path: cantools encodes and decodes every signal (CRC and Counter included)."""

    def __init__(self, db: cantools.database.can.Database) -> None:
        self._messages = {
            spec.arbitration_id(node_id): db.get_message_by_name(spec.dbc_name(node_id))
            for spec in layout.MESSAGE_SPECS
            for node_id in layout.node_ids_of(spec)
        }

    def pack(
        self, spec: MessageSpec, node_id: int, arbitration_id: int, counter: int | None, values: Sequence[Any]
    ) -> bytes:
        message = self._messages[arbitration_id]
        signals = {field.signal: value for field, value in zip(spec.fields, values, strict=True)}
        if spec.counter_start is not None:
            signals[layout.COUNTER_SIGNAL] = counter
        if spec.crc:
            signals[layout.CRC_SIGNAL] = 0
        try:
            data = message.encode(signals, strict=True)
            if spec.crc:
                signals[layout.CRC_SIGNAL] = e2e_p01_crc(arbitration_id, data[1:])
                data = message.encode(signals, strict=True)
        except cantools.database.errors.EncodeError as error:
            raise OutOfRangeError(f"{spec.dbc_name(node_id)}: {error}") from None
        return bytes(data)

    def unpack(self, spec: MessageSpec, arbitration_id: int, data: bytes) -> tuple[int | None, list[Any]]:
        decoded = self._messages[arbitration_id].decode(bytes(data), decode_choices=False, scaling=True)
        return decoded.get(layout.COUNTER_SIGNAL), [decoded[field.signal] for field in spec.fields]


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


def _checked_id(spec: MessageSpec, node_id: Any) -> int:
    """Arbitration id of ``spec`` for ``node_id`` (any int but bool), or OutOfRangeError."""
    ids = _IDS[spec.function_code]
    if isinstance(node_id, bool) or not isinstance(node_id, int) or node_id not in ids:
        raise OutOfRangeError(f"{spec.name}.node_id: expected one of {tuple(ids)}, found {node_id!r}")
    return ids[node_id]


def _check_counter(spec: MessageSpec, node_id: int, counter: Any) -> None:
    if isinstance(counter, bool) or not isinstance(counter, int) or not 0 <= counter < COUNTER_MODULUS:
        raise OutOfRangeError(
            f"{spec.dbc_name(node_id)}.Counter: expected 0 <= counter <= "
            f"{COUNTER_MODULUS - 1}, found {counter!r}"
        )


def _resolve_feedback_layout(feedback_layout: str | None, fd: bool | None) -> str:
    if feedback_layout is None:
        return "fd" if fd else "compact"
    if feedback_layout not in FEEDBACK_LAYOUTS:
        raise ValueError(f"feedback_layout: expected one of {FEEDBACK_LAYOUTS}, found {feedback_layout!r}")
    if fd is not None and bool(fd) != (feedback_layout == "fd"):
        raise ValueError(
            f"fd={fd!r} contradicts feedback_layout={feedback_layout!r}: "
            "expected fd=True only with feedback_layout='fd' (or leave one of them out)"
        )
    return feedback_layout


class DriveCodec:
    """Encode messages to ``(arbitration_id, data)`` and decode frames back, with E2E protection.

    Parameters:
        database         cantools Database of protocol/fjr_drive.dbc (None: load the packaged DBC)
        backend          "fast" (integer ops, default) or "cantools" (reference); byte-identical
        gear_ratio       r per node (mapping node_id -> r) or one r for all; the wire carries motor
                         quantities referred to the link side (r*qm, r*qmd); both ends must use the same r
        feedback_layout  how ``encode_feedback`` sends a Feedback (None = "compact"):
                         "compact"  one 8-byte FeedbackCompact per joint (classic CAN, no CRC, q 4e-6 rad)
                         "split"    FeedbackLink + FeedbackMotor (classic CAN, E2E, 2e-6 rad)
                         "fd"       one 16-byte FeedbackFD (CAN FD, E2E, 2e-6 rad)
        fd               older spelling: True means feedback_layout="fd"; contradicting the layout is
                         a ValueError

    ``decode`` accepts every message of the protocol whatever the layout. Stateless: alive counters are
    chosen by the sender and checked by an E2EReceiver per stream.
    """

    def __init__(
        self,
        database: cantools.database.can.Database | None = None,
        *,
        backend: str = "fast",
        gear_ratio: float | Mapping[int, float] = 1.0,
        feedback_layout: FeedbackLayout | None = None,
        fd: bool | None = None,
        native: bool = True,
    ) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend: expected one of {BACKENDS}, found {backend!r}")
        self.feedback_layout: str = _resolve_feedback_layout(feedback_layout, fd)
        if database is None:
            database = load_database()
        layout.verify_layout(database)
        self.database = database
        self.backend = backend
        self._packer = _FastPacker(native) if backend == "fast" else _CantoolsPacker(database)
        plans = self._packer.plans if backend == "fast" else {}
        #: "native" when the compiled FramePlan packs (fast backend, built, FJR_NATIVE not 0)
        self.implementation = "native" if plans else "python"
        ratios = (
            dict(gear_ratio)
            if isinstance(gear_ratio, Mapping)
            else dict.fromkeys(layout.NODE_IDS, gear_ratio)
        )
        for node_id, ratio in ratios.items():
            if not (isinstance(ratio, (int, float)) and math.isfinite(ratio) and ratio > 0):
                raise ValueError(f"gear_ratio[{node_id}]: expected a finite number > 0, found {ratio!r}")
        self._gear_ratio = ratios
        self._encode_feedback: Callable[[Feedback], list[Frame]] = {
            "compact": lambda msg: [self._feedback_frame(layout.FEEDBACK_COMPACT, msg)],
            "fd": lambda msg: [self._feedback_frame(layout.FEEDBACK_FD, msg)],
            "split": self._split_feedback,
        }[self.feedback_layout]
        self._unpack = self._packer.unpack
        self._single_feedback_spec = {"compact": layout.FEEDBACK_COMPACT, "fd": layout.FEEDBACK_FD}.get(
            self.feedback_layout
        )
        # arbitration id -> (spec, node, DLC, CRC seed or None, integer fields to range-check, builder,
        # r: the node's gear ratio for motor messages (None: not configured), 1.0 for the others,
        # the compiled FramePlan or None)
        self._rx: dict[
            int,
            tuple[
                MessageSpec,
                int,
                int,
                int | None,
                tuple[tuple[int, FieldSpec], ...],
                Callable[..., Message],
                float | None,
                Any,
            ],
        ] = {}
        for spec in layout.MESSAGE_SPECS:
            checks = tuple(
                (index, field)
                for index, field in enumerate(spec.fields)
                if field.is_integer and field.maximum < (1 << field.length) - 1
            )
            for node_id, arbitration_id in _IDS[spec.function_code].items():
                self._rx[arbitration_id] = (
                    spec,
                    node_id,
                    spec.dlc,
                    _CRC_SEEDS[arbitration_id] if spec.crc else None,
                    checks,
                    _BUILDERS[spec.function_code],
                    ratios.get(node_id) if spec.name in _MOTOR_MESSAGES else 1.0,
                    plans.get(spec.function_code),
                )

    @property
    def fd(self) -> bool:
        """True if Feedback travels as CAN FD frames (``feedback_layout == "fd"``)."""
        return self.feedback_layout == "fd"

    # ---- helpers -------------------------------------------------------------------------------------
    def gear_ratio(self, node_id: int) -> float:
        """The gear ratio r used for ``node_id``'s motor quantities."""
        try:
            return self._gear_ratio[node_id]
        except KeyError:
            raise OutOfRangeError(f"gear_ratio: no ratio configured for node {node_id}") from None

    def _frame(self, spec: MessageSpec, node_id: Any, counter: Any, values: Sequence[Any]) -> Frame:
        arbitration_id = _IDS[spec.function_code].get(node_id) if type(node_id) is int else None
        if arbitration_id is None:
            arbitration_id = _checked_id(spec, node_id)
        if spec.counter_start is not None and not (type(counter) is int and 0 <= counter < COUNTER_MODULUS):
            _check_counter(spec, node_id, counter)
        return arbitration_id, self._packer.pack(spec, node_id, arbitration_id, counter, values)

    # ---- encoders ------------------------------------------------------------------------------------
    def encode_torque_command(self, msg: TorqueCommand) -> Frame:
        """Encode a TorqueCommand (DLC 4)."""
        return self.encode_torque_command_values(msg.node_id, msg.torque_nm, msg.enable, msg.counter)

    def encode_torque_command_values(self, node: int, torque: float, enable: bool, counter: int) -> Frame:
        """:meth:`encode_torque_command` from the fields (the per-cycle path: no message object)."""
        spec = layout.TORQUE_COMMAND
        if type(enable) is not bool:
            enable = _check_int(spec, node, "Enable", enable)
        if not (type(torque) is float and torque - torque == 0.0):
            torque = _check_finite(spec, node, "Torque", torque)
        return self._frame(spec, node, counter, (int(enable), torque))

    def _feedback_frame(self, spec: MessageSpec, msg: Feedback) -> Frame:
        """One frame carrying all four quantities (FeedbackCompact or FeedbackFD)."""
        return self._feedback_values_frame(
            spec, msg.node_id, msg.q_rad, msg.qd_rad_s, msg.qm_rad, msg.qmd_rad_s, msg.counter
        )

    def _feedback_values_frame(
        self, spec: MessageSpec, node: int, q: float, qd: float, qm: float, qmd: float, counter: int
    ) -> Frame:
        ratio = self._gear_ratio.get(node) if type(node) is int else None
        if ratio is None:
            _checked_id(spec, node)  # a bad node id is reported as such, before a missing ratio
            ratio = self.gear_ratio(node)
        total = q + qd + qm + qmd if type(q) is type(qd) is type(qm) is type(qmd) is float else math.nan
        if total - total != 0.0:  # not all finite floats (or an overflowing sum): check one by one
            q = _check_finite(spec, node, "LinkPosition", q)
            qd = _check_finite(spec, node, "LinkVelocity", qd)
            qm = _check_finite(spec, node, "MotorPositionLink", qm)
            qmd = _check_finite(spec, node, "MotorVelocityLink", qmd)
        return self._frame(spec, node, counter, (q, qd, qm * ratio, qmd * ratio))

    def encode_feedback_compact(self, msg: Feedback) -> Frame:
        """Encode a Feedback as one FeedbackCompact (classic, DLC 8, no CRC), whatever the layout."""
        return self._feedback_frame(layout.FEEDBACK_COMPACT, msg)

    def encode_feedback_fd(self, msg: Feedback) -> Frame:
        """Encode a Feedback as one FeedbackFD (CAN FD, DLC 16), whatever the layout."""
        return self._feedback_frame(layout.FEEDBACK_FD, msg)

    def encode_feedback_link(self, msg: FeedbackLink) -> Frame:
        """Encode a FeedbackLink (classic, DLC 7)."""
        spec, node = layout.FEEDBACK_LINK, msg.node_id
        return self._frame(
            spec,
            node,
            msg.counter,
            (
                _check_finite(spec, node, "LinkPosition", msg.q_rad),
                _check_finite(spec, node, "LinkVelocity", msg.qd_rad_s),
            ),
        )

    def encode_feedback_motor(self, msg: FeedbackMotor) -> Frame:
        """Encode a FeedbackMotor (classic, DLC 7); motor quantities are multiplied by r on the wire."""
        spec, node = layout.FEEDBACK_MOTOR, msg.node_id
        _checked_id(spec, node)
        ratio = self.gear_ratio(node)
        return self._frame(
            spec,
            node,
            msg.counter,
            (
                _check_finite(spec, node, "MotorPositionLink", msg.qm_rad) * ratio,
                _check_finite(spec, node, "MotorVelocityLink", msg.qmd_rad_s) * ratio,
            ),
        )

    def _split_feedback(self, msg: Feedback) -> list[Frame]:
        # same checks and order as encode_feedback_link + encode_feedback_motor, without building the
        # two intermediate frozen dataclasses
        link, motor, node = layout.FEEDBACK_LINK, layout.FEEDBACK_MOTOR, msg.node_id
        link_frame = self._frame(
            link,
            node,
            msg.counter,
            (
                _check_finite(link, node, "LinkPosition", msg.q_rad),
                _check_finite(link, node, "LinkVelocity", msg.qd_rad_s),
            ),
        )
        ratio = self.gear_ratio(node)
        motor_frame = self._frame(
            motor,
            node,
            msg.counter,
            (
                _check_finite(motor, node, "MotorPositionLink", msg.qm_rad) * ratio,
                _check_finite(motor, node, "MotorVelocityLink", msg.qmd_rad_s) * ratio,
            ),
        )
        return [link_frame, motor_frame]

    def encode_feedback(self, msg: Feedback) -> list[Frame]:
        """Encode a Feedback per ``feedback_layout``: one frame (compact, fd) or two (split)."""
        return self._encode_feedback(msg)

    def encode_feedback_values(
        self, node: int, q: float, qd: float, qm: float, qmd: float, counter: int
    ) -> list[Frame]:
        """:meth:`encode_feedback` from the fields (the per-cycle path: no message object)."""
        spec = self._single_feedback_spec
        if spec is None:
            return self._split_feedback(Feedback(node, q, qd, qm, qmd, counter))
        return [self._feedback_values_frame(spec, node, q, qd, qm, qmd, counter)]

    def feedback_range_violations(
        self, node: int, q: float, qd: float, qm: float, qmd: float
    ) -> list[RangeViolation]:
        """The values of ``node``'s feedback that its frame (this codec's layout) cannot carry: each
        finite one outside its signal's range by the encoder's own rule, in the frame's order.

        The diagnosis of a feedback the encoder refused (the exception path, never per cycle): a
        drive that measures what its frame cannot carry trips instead of sending it. Non-finite
        values are not range violations (the plant failed); empty: every value fits.
        """
        ratio = self.gear_ratio(node)
        wire = {"LinkPosition": q, "LinkVelocity": qd, "MotorPositionLink": qm * ratio}
        wire["MotorVelocityLink"] = qmd * ratio
        single = self._single_feedback_spec
        specs = (layout.FEEDBACK_LINK, layout.FEEDBACK_MOTOR) if single is None else (single,)
        found = []
        for spec in specs:
            for field in spec.fields:
                value = wire.get(field.signal)
                if value is None or not math.isfinite(value):
                    continue
                tolerance = field.scale * 1e-6  # cantools' excess allowance, as the encoder's
                if field.minimum - tolerance <= value <= field.maximum + tolerance:
                    continue
                bound = field.minimum if value < field.minimum else field.maximum
                found.append(
                    RangeViolation(
                        spec.dbc_name(node),
                        field.signal,
                        value,
                        bound,
                        field.minimum,
                        field.maximum,
                        _UNITS.get(field.signal, ""),
                    )
                )
        return found

    def encode_drive_status(self, msg: DriveStatus) -> Frame:
        """Encode a DriveStatus (DLC 8)."""
        spec, node = layout.DRIVE_STATUS, msg.node_id
        return self._frame(
            spec,
            node,
            msg.counter,
            (
                _check_int(spec, node, "State", msg.state),
                _check_int(spec, node, "Saturated", msg.saturated),
                _check_int(spec, node, "WatchdogTripped", msg.watchdog_tripped),
                _check_int(spec, node, "FaultCode", msg.fault_code),
                _check_finite(spec, node, "TorqueApplied", msg.tau_applied_nm),
                _check_finite(spec, node, "TorqueLimit", msg.torque_limit_nm),
            ),
        )

    def encode_drive_counters(self, msg: DriveCounters) -> Frame:
        """Encode DriveCounters (DLC 8); the sender wraps counts modulo their field size."""
        spec, node = layout.DRIVE_COUNTERS, msg.node_id
        return self._frame(
            spec,
            node,
            msg.counter,
            (
                _check_int(spec, node, "RxOkCount", msg.rx_ok_count),
                _check_int(spec, node, "RxErrorCount", msg.rx_error_count),
                _check_int(spec, node, "RxLostCount", msg.rx_lost_count),
            ),
        )

    def encode_torque_limit_config(self, msg: TorqueLimitConfig) -> Frame:
        """Encode a TorqueLimitConfig (DLC 4)."""
        spec, node = layout.TORQUE_LIMIT_CONFIG, msg.node_id
        return self._frame(
            spec, node, msg.counter, (_check_finite(spec, node, "TorqueLimit", msg.torque_limit_nm),)
        )

    def encode_torque_limit_ack(self, msg: TorqueLimitAck) -> Frame:
        """Encode a TorqueLimitAck (DLC 4)."""
        spec, node = layout.TORQUE_LIMIT_ACK, msg.node_id
        return self._frame(
            spec,
            node,
            msg.counter,
            (
                _check_int(spec, node, "Result", msg.result),
                _check_finite(spec, node, "TorqueLimit", msg.torque_limit_nm),
            ),
        )

    def encode_sync(self, msg: Sync) -> Frame:
        """Encode a Sync (DLC 1, no CRC/counter): any cycle count k >= 0 is sent as k % 256."""
        spec, cycle = layout.SYNC, msg.cycle
        if type(cycle) is not int or cycle < 0:
            cycle = _check_int(spec, 0, "Cycle", cycle)
            if cycle < 0:
                raise OutOfRangeError(f"Sync.Cycle: expected a cycle count k >= 0, found {cycle}")
        return self._frame(spec, 0, None, (cycle % SYNC_MODULUS,))

    def encode(self, msg: Message) -> list[Frame]:
        """Encode any message; returns a list because split-layout Feedback needs two frames."""
        encoder = _ENCODERS.get(type(msg))
        if encoder is None:
            raise TypeError(f"encode: expected a protocol message, found {type(msg).__name__}")
        if encoder is DriveCodec.encode_feedback:
            return self._encode_feedback(msg)
        return [encoder(self, msg)]

    def feedback_frame_id(self, node_id: int) -> int | None:
        """The id of ``node_id``'s one feedback frame (compact, fd layouts); None for split (two)."""
        spec = self._single_feedback_spec
        return None if spec is None else spec.arbitration_id(node_id)

    def compiled_unpacker(
        self, arbitration_id: int
    ) -> tuple[Callable[[bytes], tuple[int, list[Any]] | None], float] | None:
        """For a per-frame path that decodes without a message object: ``(decode, r)`` when the
        compiled FramePlan decodes this id's frames whole and no field needs a range check beyond
        its bits. ``decode(data)`` gives ``(counter, values)`` in the message's field order, raw
        values times scale, or None for anything :meth:`decode` must look at (another DLC, a CRC
        mismatch); ``r`` is the node's gear ratio (motor values are ``values[i] / r``). None: use
        :meth:`decode`. A counter of 15 (4 bits, one more than the alive counter's range) is the
        caller's to refuse, as :meth:`decode` refuses it."""
        entry = self._rx.get(arbitration_id)
        if entry is None:
            return None
        _spec, _node, dlc, seed, checks, _build, ratio, plan = entry
        if plan is None or checks or ratio is None:
            return None
        unpack, seed_argument = plan.unpack, -1 if seed is None else seed

        def decode(data: bytes) -> tuple[int, list[Any]] | None:
            return unpack(data, seed_argument) if len(data) == dlc else None

        return decode, ratio

    def compiled_packer(self, arbitration_id: int) -> tuple[Callable[..., Any], int] | None:
        """For a per-frame path that encodes without the checks of the ``encode_*`` methods:
        ``(pack, seed)`` when the compiled FramePlan packs this id's frames — ``pack(counter, seed,
        values)`` gives the data, or None for anything the ``encode_*`` method must look at (a value
        out of range); values in the message's field order, finite, wire units (motor values times
        r), integers as int; the counter 0..14. None: use the ``encode_*`` method."""
        entry = self._rx.get(arbitration_id)
        if entry is None or entry[7] is None:
            return None
        return entry[7].pack, _CRC_SEEDS.get(arbitration_id, 0)

    # ---- decoder -------------------------------------------------------------------------------------
    def decode(self, arbitration_id: int, data: bytes | bytearray | memoryview) -> Message:
        """Check and decode one frame; raises a FrameError subclass for anything malformed."""
        try:
            spec, node, dlc, seed, checks, build, ratio, plan = self._rx[arbitration_id]
        except (KeyError, TypeError):
            raise UnknownFrameError(
                f"frame id: expected a drive-protocol id, found {arbitration_id!r}"
            ) from None
        if len(data) != dlc:
            raise WrongDlcError(
                f"{spec.dbc_name(node)} (0x{arbitration_id:03X}): expected DLC {dlc}, found {len(data)}"
            )
        checked = plan.unpack(data, -1 if seed is None else seed) if plan is not None else None
        if checked is not None:
            counter, values = checked
        else:  # the Python path (also when the compiled one found a CRC mismatch: it says which)
            if seed is not None:
                register, table = seed, CRC8_TABLE
                for byte in data[1:]:
                    register = table[register ^ byte]
                if register != data[0]:
                    raise CrcMismatchError(
                        f"{spec.dbc_name(node)}.CRC: expected 0x{register:02X}, found 0x{data[0]:02X}"
                    )
            counter, values = self._unpack(spec, arbitration_id, data)
        if counter is not None and counter >= COUNTER_MODULUS:
            raise OutOfRangeError(
                f"{spec.dbc_name(node)}.Counter: expected 0 <= counter <= {COUNTER_MODULUS - 1}, "
                f"found {counter}"
            )
        for index, field in checks:
            if values[index] > field.maximum:
                raise _range_error(spec, node, field, values[index])
        if ratio is None:
            ratio = self.gear_ratio(node)  # raises: no ratio configured for this node
        return build(node, counter, values, ratio)


_MOTOR_MESSAGES = frozenset(("FeedbackMotor", "FeedbackFD", "FeedbackCompact"))


def _fast_feedback(node_id: int, q: float, qd: float, qm: float, qmd: float, counter: int) -> Feedback:
    """Feedback(...) without the frozen dataclass ``__init__`` (0.8 us, half the decode time).

    Sets the same slots through their member descriptors, which is what the generated ``__init__``
    does via ``object.__setattr__``; the instance is equal to, and as immutable as, a normal one.
    """
    message = _new(Feedback)
    _set_node(message, node_id)
    _set_q(message, q)
    _set_qd(message, qd)
    _set_qm(message, qm)
    _set_qmd(message, qmd)
    _set_counter(message, counter)
    return message


def _fast_torque_command(node_id: int, torque_nm: float, enable: bool, counter: int) -> TorqueCommand:
    """TorqueCommand(...) without the frozen dataclass ``__init__``, as ``_fast_feedback``."""
    message = _new(TorqueCommand)
    _set_command_node(message, node_id)
    _set_torque(message, torque_nm)
    _set_enable(message, enable)
    _set_command_counter(message, counter)
    return message


_new = object.__new__
_set_node, _set_q, _set_qd, _set_qm, _set_qmd, _set_counter = (
    getattr(Feedback, name).__set__ for name in Feedback.__dataclass_fields__
)
_set_command_node, _set_torque, _set_enable, _set_command_counter = (
    getattr(TorqueCommand, name).__set__ for name in TorqueCommand.__dataclass_fields__
)
# builders: (node, counter, values in spec.fields order, gear ratio) -> message
_BUILDERS: dict[int, Callable[[int, Any, list[Any], Any], Message]] = {
    layout.SYNC.function_code: lambda n, k, v, r: Sync(v[0]),
    layout.TORQUE_COMMAND.function_code: lambda n, k, v, r: _fast_torque_command(n, v[1], v[0] == 1, k),
    layout.FEEDBACK_LINK.function_code: lambda n, k, v, r: FeedbackLink(n, v[0], v[1], k),
    layout.FEEDBACK_MOTOR.function_code: lambda n, k, v, r: FeedbackMotor(n, v[0] / r, v[1] / r, k),
    layout.FEEDBACK_FD.function_code: lambda n, k, v, r: _fast_feedback(n, v[0], v[1], v[2] / r, v[3] / r, k),
    layout.FEEDBACK_COMPACT.function_code: lambda n, k, v, r: _fast_feedback(
        n, v[0], v[1], v[2] / r, v[3] / r, k
    ),
    layout.DRIVE_STATUS.function_code: lambda n, k, v, r: DriveStatus(
        n, DriveState(v[0]), FaultCode(v[3]), bool(v[1]), bool(v[2]), v[4], v[5], k
    ),
    layout.DRIVE_COUNTERS.function_code: lambda n, k, v, r: DriveCounters(n, v[0], v[1], v[2], k),
    layout.TORQUE_LIMIT_CONFIG.function_code: lambda n, k, v, r: TorqueLimitConfig(n, v[0], k),
    layout.TORQUE_LIMIT_ACK.function_code: lambda n, k, v, r: TorqueLimitAck(n, LimitResult(v[0]), v[1], k),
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
