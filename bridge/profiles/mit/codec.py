"""MIT mode frames (Ben Katz's Mini Cheetah motor-control firmware, as CubeMars AK, T-Motor and the
clients on PyPI speak it): pure packing, no sockets, no state.

Command, 8 bytes, standard id = the motor's id::

    bytes 0-1  position  u16            byte 5     kd[11:4]
    byte 2     velocity[11:4]           byte 6     kd[3:0] ‖ torque[11:8]
    byte 3     velocity[3:0] ‖ kp[11:8] byte 7     torque[7:0]
    byte 4     kp[7:0]

Reply, 6 bytes, to the master's id (CAN_MASTER, default 0), the motor's id in byte 0::

    byte 0 motor id; bytes 1-2 position u16; byte 3 velocity[11:4];
    byte 4 velocity[3:0] ‖ torque[11:8]; byte 5 torque[7:0]

Special frames: FF×7 then FC (enter motor mode), FD (exit: gate driver off), FE (set zero).

Scaling is the firmware's ``float_to_uint`` (truncating) and ``uint_to_float``; values outside a
model's range are clamped first, as the firmware and every client do. kp spans 0..500, kd 0..5.
Facts and sources: ../shared/notes/mit-mode.md; docs/profiles.md#mit.
"""

from __future__ import annotations

from dataclasses import dataclass

from bridge.protocol.errors import FrameError, WrongDlcError

KP_MAX = 500.0
KD_MAX = 5.0
COMMAND_DLC = 8
REPLY_DLC = 6
_SPECIAL_PREFIX = b"\xff" * 7
ENTER_MOTOR_MODE = _SPECIAL_PREFIX + b"\xfc"
EXIT_MOTOR_MODE = _SPECIAL_PREFIX + b"\xfd"
SET_ZERO = _SPECIAL_PREFIX + b"\xfe"
SPECIAL = {ENTER_MOTOR_MODE: "enter", EXIT_MOTOR_MODE: "exit", SET_ZERO: "zero"}


@dataclass(frozen=True)
class Limits:
    """A model's symmetric ranges: position rad, velocity rad/s, torque N·m (the packing spans)."""

    position_rad: float
    velocity_rad_s: float
    torque_nm: float


@dataclass(frozen=True)
class Command:
    position_rad: float
    velocity_rad_s: float
    kp: float
    kd: float
    torque_nm: float


@dataclass(frozen=True)
class Reply:
    motor_id: int
    position_rad: float
    velocity_rad_s: float
    torque_nm: float


def float_to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    """The firmware's float_to_uint: (int)((x − lo)·(2ⁿ − 1)/(hi − lo)), ``x`` clamped to [lo, hi]."""
    x = lo if x < lo else hi if x > hi else x  # also maps nan to lo: never an out-of-range field
    return int((x - lo) * ((1 << bits) - 1) / (hi - lo))


def uint_to_float(u: int, lo: float, hi: float, bits: int) -> float:
    """The firmware's uint_to_float: u·(hi − lo)/(2ⁿ − 1) + lo."""
    return u * (hi - lo) / ((1 << bits) - 1) + lo


def pack_command(command: Command, limits: Limits) -> bytes:
    p = float_to_uint(command.position_rad, -limits.position_rad, limits.position_rad, 16)
    v = float_to_uint(command.velocity_rad_s, -limits.velocity_rad_s, limits.velocity_rad_s, 12)
    kp = float_to_uint(command.kp, 0.0, KP_MAX, 12)
    kd = float_to_uint(command.kd, 0.0, KD_MAX, 12)
    t = float_to_uint(command.torque_nm, -limits.torque_nm, limits.torque_nm, 12)
    return bytes(
        (p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (kp >> 8), kp & 0xFF, kd >> 4,
         ((kd & 0xF) << 4) | (t >> 8), t & 0xFF)
    )  # fmt: skip


def torque_command(torque_nm: float, limits: Limits) -> bytes:
    """Torque mode: kp = kd = 0 and the feed-forward torque."""
    return pack_command(Command(0.0, 0.0, 0.0, 0.0, torque_nm), limits)


def unpack_command(data: bytes | bytearray | memoryview, limits: Limits) -> Command:
    """A command frame's values; a special frame or a wrong length is a FrameError."""
    data = bytes(data)
    if len(data) != COMMAND_DLC:
        raise WrongDlcError(f"MIT command: expected {COMMAND_DLC} bytes, found {len(data)}")
    if data in SPECIAL:
        raise FrameError(f"MIT command: {data.hex()} is the special frame {SPECIAL[data]!r}")
    p = data[0] << 8 | data[1]
    v = data[2] << 4 | data[3] >> 4
    kp = (data[3] & 0xF) << 8 | data[4]
    kd = data[5] << 4 | data[6] >> 4
    t = (data[6] & 0xF) << 8 | data[7]
    return Command(
        uint_to_float(p, -limits.position_rad, limits.position_rad, 16),
        uint_to_float(v, -limits.velocity_rad_s, limits.velocity_rad_s, 12),
        uint_to_float(kp, 0.0, KP_MAX, 12),
        uint_to_float(kd, 0.0, KD_MAX, 12),
        uint_to_float(t, -limits.torque_nm, limits.torque_nm, 12),
    )


def pack_reply(reply: Reply, limits: Limits) -> bytes:
    p = float_to_uint(reply.position_rad, -limits.position_rad, limits.position_rad, 16)
    v = float_to_uint(reply.velocity_rad_s, -limits.velocity_rad_s, limits.velocity_rad_s, 12)
    t = float_to_uint(reply.torque_nm, -limits.torque_nm, limits.torque_nm, 12)
    return bytes((reply.motor_id & 0xFF, p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (t >> 8), t & 0xFF))


def unpack_reply(data: bytes | bytearray | memoryview, limits: Limits) -> Reply:
    """A reply's values: 6 bytes (Katz), or longer (later firmware appends voltage, temperature,
    error bytes, which this profile does not read)."""
    data = bytes(data)
    if len(data) < REPLY_DLC:
        raise WrongDlcError(f"MIT reply: expected at least {REPLY_DLC} bytes, found {len(data)}")
    p = data[1] << 8 | data[2]
    v = data[3] << 4 | data[4] >> 4
    t = (data[4] & 0xF) << 8 | data[5]
    return Reply(
        data[0],
        uint_to_float(p, -limits.position_rad, limits.position_rad, 16),
        uint_to_float(v, -limits.velocity_rad_s, limits.velocity_rad_s, 12),
        uint_to_float(t, -limits.torque_nm, limits.torque_nm, 12),
    )


def quantize(value: float, span: float, bits: int) -> float:
    """What a value becomes on the wire: packed and read back (the profile's quantization)."""
    return uint_to_float(float_to_uint(value, -span, span, bits), -span, span, bits)
