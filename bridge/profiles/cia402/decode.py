"""CANopen CiA 402 frames read by the EDS (canopen's object dictionary) and the master's PDO mapping.

Like a bus analyser, the decoder learns each drive's rated torque (0x6076) from the SDO downloads it
sees, so torques are in N·m (at the motor) from the configuration on; ‰ of rated torque always.
Positions and velocities are at the drive's shaft, in rad and rad/s (0x608F: 65536 increments/turn).
"""

from __future__ import annotations

import math
import struct

from bridge.protocol.decode import Decoded

from .objects import EMCY_DESCRIPTIONS, STATE_NAMES, SYNC_ID, eds_path
from .sides import (
    EMCY,
    HEARTBEAT,
    INCREMENTS_PER_TURN,
    NMT,
    RPDO1,
    SDO_RX,
    SDO_TX,
    TPDO1,
    TPDO2,
    TPDO3,
    PdoLayout,
)  # fmt: skip

_PER_INCREMENT = 2.0 * math.pi / INCREMENTS_PER_TURN
_SNAKE = str.maketrans({" ": "_", "-": "_"})
_STATE_MASK = (
    (0x4F, 0x00),
    (0x4F, 0x40),
    (0x6F, 0x21),
    (0x6F, 0x23),
    (0x6F, 0x27),
    (0x6F, 0x07),
    (0x4F, 0x08),
)


def state_of(statusword: int) -> str:
    """The CiA 402 state a statusword says (canopen's State402 masks)."""
    for mask, value in _STATE_MASK:
        if statusword & mask == value:
            return STATE_NAMES[value]
    return "UNKNOWN"


class Cia402Decoder:
    def __init__(self, layout: PdoLayout) -> None:
        import canopen

        self.od = canopen.import_od(str(eds_path()))
        self.layout = layout
        self.rated_mnm: dict[int, int] = {}
        self._names: dict[int, str] = {}
        for entries, _kind in layout.tpdos:
            for entry in entries:
                self._names[entry] = self._name(entry >> 16, entry >> 8 & 0xFF)

    def _name(self, index: int, sub: int) -> str:
        try:
            obj = self.od[index]
            if hasattr(obj, "subindices") and sub in getattr(obj, "subindices", {}):
                obj = obj[sub]
            return obj.name.lower().translate(_SNAKE)
        except KeyError:
            return f"object_{index:04x}_{sub:02x}"

    def _value(self, entry: int, raw: int, node: int, signals: dict, units: dict) -> None:
        name = self._names[entry]
        index = entry >> 16
        if index in (0x6064, 0x60E4):
            signals[name], units[name] = raw * _PER_INCREMENT, "rad"
        elif index in (0x606C, 0x60E5):
            signals[name], units[name] = raw * _PER_INCREMENT, "rad/s"
        elif index == 0x6077:
            signals[name + "_permille"] = raw
            if node in self.rated_mnm:
                signals[name], units[name] = raw * self.rated_mnm[node] / 1e6, "N.m"
        else:
            signals[name] = raw
            if index == 0x6041:
                signals["state"] = state_of(raw)

    def decode(self, arbitration_id: int, data: bytes, remote: bool) -> Decoded | None:
        if remote:
            return None
        function, node = arbitration_id & 0x780, arbitration_id & 0x7F
        signals: dict[str, float | int | str] = {}
        units: dict[str, str] = {}
        try:
            if arbitration_id == SYNC_ID:
                return Decoded("SYNC", {"counter": data[0]} if data else {})
            if arbitration_id == NMT:
                return Decoded("NMT", {"command": data[0], "node": data[1]})
            if function == EMCY:
                code = int.from_bytes(data[:2], "little")
                what = EMCY_DESCRIPTIONS.get(code, "emergency")
                signals = {"error_code": code, "error_register": data[2], "description": what}
                event = f"EMCY node {node}: 0x{code:04X} {what}" if code else f"EMCY node {node}: error reset"
                return Decoded("EMCY", signals, {}, event, "error" if code else "info")
            if function == HEARTBEAT:
                return Decoded("Heartbeat", {"nmt_state": data[0]})
            if function in (SDO_RX, SDO_TX):
                index, sub = data[1] | data[2] << 8, data[3]
                value = int.from_bytes(data[4:8], "little")
                if function == SDO_RX and index == 0x6076 and data[0] & 0xE0 == 0x20:
                    self.rated_mnm[node] = value
                signals = {"command": data[0], "index": index, "subindex": sub, "value": value,
                           "object": self._name(index, sub)}  # fmt: skip
                return Decoded("SDO_request" if function == SDO_RX else "SDO_response", signals)
            if function == RPDO1:
                controlword, permille = struct.unpack("<Hh", data)
                signals = {"controlword": controlword, "target_torque_permille": permille}
                if node in self.rated_mnm:
                    signals["target_torque"], units["target_torque"] = (
                        permille * self.rated_mnm[node] / 1e6,
                        "N.m",
                    )
                return Decoded("RPDO1", signals, units)
            number = {TPDO1: 0, TPDO2: 1, TPDO3: 2}.get(function)
            if number is None:
                return None
            layout = self.layout.structs[number]
            if len(data) != layout.size:
                return None  # a drive not (yet) mapped as this master maps it
            for entry, raw in zip(self.layout.tpdos[number][0], layout.unpack(data), strict=True):
                self._value(entry, raw, node, signals, units)
            return Decoded(f"TPDO{number + 1}", signals, units)
        except (IndexError, struct.error):
            return None
