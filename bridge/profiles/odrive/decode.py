"""ODrive CANSimple frames read by ODrive's own DBC (odrive-can's), in SI units (rev → rad)."""

from __future__ import annotations

from bridge.protocol.decode import Decoded, si_signals

from .codec import OdriveCodec


class OdriveDecoder:
    def __init__(self) -> None:
        self.codec = OdriveCodec()

    def decode(self, arbitration_id: int, data: bytes, remote: bool) -> Decoded | None:
        if remote:
            return None
        message = self.codec._by_command.get(arbitration_id & 0x1F)
        if message is None or len(data) != message.length:
            return None
        try:
            values = message.decode(data, decode_choices=False, scaling=True) if message.signals else {}
        except Exception:
            return None
        signals, units = si_signals(message, values)
        name = message.name.removeprefix("Axis0_")
        event = None
        if name == "Heartbeat" and signals.get("Axis_Error"):
            event = f"ODrive node {arbitration_id >> 5}: axis error 0x{int(signals['Axis_Error']):08X}"
        elif name == "Get_Error" and signals.get("Active_Errors"):
            event = f"ODrive node {arbitration_id >> 5}: active errors 0x{int(signals['Active_Errors']):08X}"
        return Decoded(name, signals, units, event, "error")
