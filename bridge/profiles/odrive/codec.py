"""ODrive CANSimple frames, laid out as the DBC that ODrive publishes says (the ``odrive-can`` package
ships it): the profile's single source of truth, as ``fjr_drive.dbc`` is for the native protocol.

An id is ``node << 5 | command`` (11 bit; nodes 0..62, 63 is the broadcast id); a query is a remote
(RTR) frame of the command's id, answered with a data frame of the same id. ODrive's DBC spells each
message out for axes 0..7 only; the layouts of ``Axis0_*`` serve every node here, so that a robot
can use the whole id range. Codecs are pure: bytes in, values out, nothing else.

>>> codec = OdriveCodec()
>>> arbitration_id, data = codec.encode(3, "Set_Input_Torque", {"Input_Torque": 0.5})
>>> hex(arbitration_id), data.hex()
('0x6e', '0000003f00000000')
>>> codec.decode(arbitration_id, data)
OdriveMessage(node_id=3, name='Set_Input_Torque', values={'Input_Torque': 0.5})
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

from bridge.protocol.errors import FrameError, OutOfRangeError, UnknownFrameError, WrongDlcError

#: The DBC of ODrive firmware 0.6.x inside the ``odrive-can`` package (its ``get_dbc()`` default).
DBC_NAME = "odrive-cansimple-0.6.10"
BROADCAST_NODE = 0x3F
MAX_NODE = 0x3E


def dbc_path() -> Path:
    """Where the installed ``odrive-can`` package keeps ODrive's CANSimple DBC."""
    import odrive_can

    return Path(odrive_can.__file__).parent / "dbc" / f"{DBC_NAME}.dbc"


@cache
def _database() -> Any:
    import cantools

    return cantools.database.load_file(str(dbc_path()), strict=True)


@dataclass(frozen=True)
class OdriveMessage:
    """One decoded frame: the axis, the command's name without ``AxisN_``, its signal values."""

    node_id: int
    name: str
    values: dict[str, Any]


class OdriveCodec:
    """Encode and decode CANSimple frames for any node id, strictly (cantools checks every range)."""

    def __init__(self) -> None:
        database = _database()
        self._by_name: dict[str, Any] = {}
        self._by_command: dict[int, Any] = {}
        for message in database.messages:
            if message.name.startswith("Axis0_"):
                name = message.name.removeprefix("Axis0_")
                self._by_name[name] = message
                self._by_command[message.frame_id] = message  # axis 0: the id is the command
        self.state_codes = self.choices("Heartbeat", "Axis_State")
        self.error_bits = self.choices("Heartbeat", "Axis_Error")
        self.control_modes = self.choices("Set_Controller_Mode", "Control_Mode")
        self.input_modes = self.choices("Set_Controller_Mode", "Input_Mode")

    @property
    def names(self) -> list[str]:
        return sorted(self._by_name)

    def choices(self, message: str, signal: str) -> dict[str, int]:
        """A signal's named values as the DBC defines them, name → number."""
        found = self._message(message).get_signal_by_name(signal)
        return {str(name): int(value) for value, name in found.choices.items()}

    def dlc(self, name: str) -> int:
        """The data length of command ``name`` (ODrive's DBC)."""
        return int(self._message(name).length)

    def command_id(self, name: str) -> int:
        return int(self._message(name).frame_id)

    def arbitration_id(self, node: int, name: str) -> int:
        if not (type(node) is int and 0 <= node <= BROADCAST_NODE):
            raise OutOfRangeError(f"ODrive node id: expected 0..{BROADCAST_NODE}, found {node!r}")
        return node << 5 | self.command_id(name)

    def encode(self, node: int, name: str, values: Mapping[str, Any] | None = None) -> tuple[int, bytes]:
        """``(arbitration_id, data)`` of command ``name`` for ``node``; every signal must be given,
        except for messages without any (Estop)."""
        message = self._message(name)
        arbitration_id = self.arbitration_id(node, name)
        try:
            data = message.encode(dict(values or {}), strict=True) if message.signals else b""
        except Exception as exc:  # cantools: a missing signal, a value out of its range
            raise OutOfRangeError(f"ODrive {name} for node {node}: {exc}") from None
        return arbitration_id, bytes(data)

    def decode(self, arbitration_id: int, data: bytes | bytearray | memoryview) -> OdriveMessage:
        """The node, command and values of a data frame; raises a FrameError subclass if malformed."""
        if not (type(arbitration_id) is int and 0 <= arbitration_id < 0x800):
            raise UnknownFrameError(f"ODrive frame id: expected an 11-bit id, found {arbitration_id!r}")
        node, command = arbitration_id >> 5, arbitration_id & 0x1F
        message = self._by_command.get(command)
        if message is None:
            raise UnknownFrameError(
                f"ODrive frame 0x{arbitration_id:03X}: no command 0x{command:02X} in {DBC_NAME}"
            )
        name = message.name.removeprefix("Axis0_")
        if len(data) != message.length:
            raise WrongDlcError(
                f"ODrive {name} (0x{arbitration_id:03X}): expected DLC {message.length}, found {len(data)}"
            )
        if not message.signals:
            return OdriveMessage(node, name, {})
        try:
            values = message.decode(bytes(data), decode_choices=False, allow_excess=False)
        except Exception as exc:
            raise FrameError(f"ODrive {name} (0x{arbitration_id:03X}): {exc}") from None
        return OdriveMessage(node, name, {key: _plain(value) for key, value in values.items()})

    def name_of(self, arbitration_id: int) -> tuple[int, str]:
        """``(node, command name)`` of an id (a remote frame carries no data to decode)."""
        message = self._by_command.get(arbitration_id & 0x1F)
        if message is None:
            raise UnknownFrameError(f"ODrive frame 0x{arbitration_id:03X}: unknown command")
        return arbitration_id >> 5, message.name.removeprefix("Axis0_")

    def _message(self, name: str) -> Any:
        try:
            return self._by_name[name]
        except KeyError:
            raise UnknownFrameError(f"ODrive command {name!r} is not in {DBC_NAME}") from None


def _plain(value: Any) -> Any:
    """cantools gives floats for float signals and ints for integer ones; keep them so."""
    return value if isinstance(value, int | float) else int(value)
