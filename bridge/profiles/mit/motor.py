"""One MIT-mode motor's firmware, in simulated time (Katz's motor-control firmware as the notes read
it): menu ↔ motor mode, the command it holds, the PD law it applies, its CAN timeout.

* Enter motor mode (FF…FC) switches the gate driver on; exit (FD) switches it off and the motor
  coasts (accepted in any mode); set zero (FE) only in menu mode, where it makes the present
  position the new zero.
* In motor mode each normal command replaces the held one; the torque over a step is
  τ = kp·(p_des − p) + kd·(v_des − v) + τ_ff, clamped to the model's torque (the firmware clamps the
  q-axis current silently: no fault) and to the scenario's limit.
* CAN timeout: no normal command for ``timeout_s`` → kp, kd, τ_ff, p_des, v_des are zeroed. The
  motor stays in motor mode at zero torque and the next command resumes control (no latched fault,
  so nothing for a master to clear). 0 switches it off.
* Every frame it receives gets a reply (:attr:`spoke`); a motor that has heard nothing says nothing.
"""

from __future__ import annotations

from .codec import ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, SET_ZERO, Command, Limits, unpack_command

MENU, MOTOR = "menu", "motor"
_IDLE_COMMAND = Command(0.0, 0.0, 0.0, 0.0, 0.0)


class MitMotor:
    def __init__(self, motor_id: int, limits: Limits, timeout_s: float, torque_limit_nm: float) -> None:
        self.motor_id = motor_id
        self.limits = limits
        self.timeout_s = timeout_s
        self.torque_limit_nm = min(torque_limit_nm, limits.torque_nm)
        self.mode = MENU
        self.command = _IDLE_COMMAND
        self.last_command_s: float | None = None
        self.timed_out = False
        self.timeouts = 0
        self.spoke = False  # has received a frame, so it replies
        self.heard = False  # has received a frame since its last reply
        self.zero_offset_rad = 0.0
        self.applied_nm = 0.0
        self.saturated = False

    def on_frame(self, data: bytes, now_s: float) -> str:
        """Take one frame (8 bytes): ``enter`` / ``exit`` / ``zero`` / ``command`` / ``ignored``
        (a command in menu mode). A malformed one raises FrameError (bridge.protocol.errors)."""
        self.spoke = self.heard = True
        if data == ENTER_MOTOR_MODE:
            self.mode = MOTOR
            self.command = _IDLE_COMMAND
            self.last_command_s = now_s  # the timeout counts from entering
            self.timed_out = False
            return "enter"
        if data == EXIT_MOTOR_MODE:
            self.mode = MENU
            self.command = _IDLE_COMMAND
            return "exit"
        if data == SET_ZERO:
            return "zero" if self.mode == MENU else "ignored"  # the caller then calls set_zero
        command = unpack_command(data, self.limits)
        if self.mode != MOTOR:
            return "ignored"
        self.command = command
        self.last_command_s = now_s
        self.timed_out = False
        return "command"

    def set_zero(self, measured_rad: float) -> None:
        """The present position becomes zero (the firmware writes it to flash)."""
        self.zero_offset_rad = measured_rad

    def position(self, measured_rad: float) -> float:
        """The position it reports and controls on: the measured one less its zero."""
        return measured_rad - self.zero_offset_rad

    def torque_for_step(self, now_s: float, measured_rad: float, velocity_rad_s: float) -> float:
        if self.mode != MOTOR:
            self.applied_nm, self.saturated = 0.0, False
            return 0.0
        if (
            self.timeout_s > 0
            and self.last_command_s is not None
            and now_s - self.last_command_s > self.timeout_s + 1e-12
        ):
            if not self.timed_out:
                self.timed_out = True
                self.timeouts += 1
            self.command = _IDLE_COMMAND
        c = self.command
        wanted = (
            c.kp * (c.position_rad - self.position(measured_rad))
            + c.kd * (c.velocity_rad_s - velocity_rad_s)
            + c.torque_nm
        )
        limit = self.torque_limit_nm
        torque = limit if wanted > limit else -limit if wanted < -limit else wanted
        self.applied_nm, self.saturated = torque, torque != wanted
        return torque
