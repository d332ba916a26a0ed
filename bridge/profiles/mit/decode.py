"""MIT-mode frames read by the firmware's frame layout (bridge/profiles/mit/codec.py), in SI units."""

from __future__ import annotations

from bridge.protocol.decode import Decoded

from .codec import SPECIAL, Limits, unpack_command, unpack_reply


class MitDecoder:
    def __init__(self, limits: Limits, master_id: int) -> None:
        self.limits = limits
        self.master_id = master_id

    def decode(self, arbitration_id: int, data: bytes, remote: bool) -> Decoded | None:
        if remote:
            return None
        try:
            if arbitration_id == self.master_id:
                reply = unpack_reply(data, self.limits)
                return Decoded(
                    "Reply",
                    {"motor_id": reply.motor_id, "position": reply.position_rad,
                     "velocity": reply.velocity_rad_s, "torque": reply.torque_nm},
                    {"position": "rad", "velocity": "rad/s", "torque": "N.m"},
                )  # fmt: skip
            if bytes(data) in SPECIAL:
                return Decoded("Special", {"command": SPECIAL[bytes(data)]})
            command = unpack_command(data, self.limits)
        except Exception:
            return None
        return Decoded(
            "Command",
            {"position": command.position_rad, "velocity": command.velocity_rad_s, "kp": command.kp,
             "kd": command.kd, "torque": command.torque_nm},
            {"position": "rad", "velocity": "rad/s", "kp": "N.m/rad", "kd": "N.m.s/rad", "torque": "N.m"},
        )  # fmt: skip
