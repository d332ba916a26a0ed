"""One emulated ODrive axis (CANSimple, firmware 0.6): frames in, a motor torque out, in simulated time.

What it models (docs/profiles.md): the axis state machine as far as torque control needs it (IDLE ↔
CLOSED_LOOP_CONTROL; the calibration states are not modelled: a closed-loop request from IDLE is
granted at once), the controller mode (only TORQUE_CONTROL with PASSTHROUGH input applies torque), the
limits, the watchdog, Estop and Clear_Errors; the cyclic Heartbeat and Get_Encoder_Estimates at their
configured rates; answers to remote-frame queries. Units are ODrive's: turns, turns/s and N·m at the
motor.

The torque limit: ODrive limits current (Set_Limits' Current_Limit, A), so the torque it can give is
``current limit × torque constant``; the emulator clamps the input torque to the smaller of that and the
scenario's limit, and the clamp shows in Get_Torques (Torque_Target as asked, Torque_Estimate as
applied). Saturation is no error on an ODrive, so no error bit is set for it.
"""

from __future__ import annotations

import math

from bridge.profiles.odrive.codec import OdriveCodec, OdriveMessage

Frame = tuple[int, bytes]
#: ODrive's default ``controller.config.vel_limit_tolerance``. With ``enable_overspeed_error`` (on by
#: default) an axis in closed loop whose speed passes vel_limit × this disarms with axis error
#: VELOCITY_LIMIT_VIOLATION (firmware 0.5 called it CONTROLLER_ERROR_OVERSPEED).
VEL_LIMIT_TOLERANCE = 1.2
#: Half a microsecond of slack, so that k·dt reaching the timeout exactly counts as expired (as the
#: fjr drive's watchdog does).
_TIME_EPS_S = 5e-7


class OdriveAxis:
    """The rules of one axis; the caller owns the clock and the bus."""

    def __init__(
        self,
        node_id: int,
        codec: OdriveCodec,
        torque_limit_nm: float,
        torque_constant_nm_per_a: float = 0.08,
        current_limit_a: float = 10.0,
        velocity_limit_turns_s: float = 50.0,
        watchdog_timeout_s: float = 0.02,
        heartbeat_period_s: float = 0.1,
        encoder_period_s: float = 0.001,
    ) -> None:
        self.node_id = node_id
        self.codec = codec
        states, errors = codec.state_codes, codec.error_bits
        self.IDLE, self.CLOSED_LOOP = states["IDLE"], states["CLOSED_LOOP_CONTROL"]
        self.WATCHDOG_EXPIRED, self.ESTOP = errors["WATCHDOG_TIMER_EXPIRED"], errors["ESTOP_REQUESTED"]
        self.VELOCITY_LIMIT_VIOLATION = errors["VELOCITY_LIMIT_VIOLATION"]
        self.POSITION_LIMIT_VIOLATION = errors["POSITION_LIMIT_VIOLATION"]
        self.TORQUE_CONTROL = codec.control_modes["TORQUE_CONTROL"]
        self.PASSTHROUGH = codec.input_modes["PASSTHROUGH"]
        self.torque_limit_nm = torque_limit_nm
        self.torque_constant = torque_constant_nm_per_a
        self.current_limit_a = current_limit_a
        self.velocity_limit = velocity_limit_turns_s
        #: Faster than this (turns/s) in closed loop: VELOCITY_LIMIT_VIOLATION (see :meth:`overspeed`).
        self.overspeed_turns_s = velocity_limit_turns_s * VEL_LIMIT_TOLERANCE
        self.watchdog_timeout_s = watchdog_timeout_s  # 0: off (ODrive's enable_watchdog = False)
        self.heartbeat_period_s = heartbeat_period_s
        self.encoder_period_s = encoder_period_s
        self.state = self.IDLE
        self.axis_error = 0
        self.procedure_result = 0
        self.control_mode = codec.control_modes["POSITION_CONTROL"]  # ODrive's default
        self.input_mode = self.PASSTHROUGH
        self.input_torque = 0.0
        self.applied_torque = 0.0
        self.pos_turns = 0.0
        self.vel_turns_s = 0.0
        self.last_fed_s: float | None = None
        self.watchdog_trips = 0
        self.commands_applied = 0
        self.frames_rejected = 0
        self._next_heartbeat_s = 0.0
        self._next_encoder_s = 0.0

    # ---- frames in ------------------------------------------------------------------------------------
    def on_frame(
        self, arbitration_id: int, data: bytes, is_remote: bool, now_s: float
    ) -> list[tuple[int, bytes]]:
        """One frame for this axis; returns the answer to a query (remote frame), else nothing.

        A data frame of what an axis sends itself (Heartbeat, a Get_* answer) is no command: it is
        this axis's own on a bus that loops frames back (python-can's udp_multicast does), and is
        ignored without feeding the watchdog.
        """
        _node, name = self.codec.name_of(arbitration_id)
        if not is_remote and (name == "Heartbeat" or name.startswith("Get_") or name == "TxSdo"):
            return []
        self.last_fed_s = now_s  # every frame addressed to the axis feeds its watchdog (as can_simple)
        if is_remote:
            answer = self._answer(name)
            return [] if answer is None else [answer]
        message = self.codec.decode(arbitration_id, data)
        self._apply(message)
        return []

    def _apply(self, message: OdriveMessage) -> None:
        name, values = message.name, message.values
        if name == "Set_Axis_State":
            requested = values["Axis_Requested_State"]
            if requested == self.CLOSED_LOOP:
                # A drive with an active error disarms instead of entering closed loop.
                self.state = self.IDLE if self.axis_error else self.CLOSED_LOOP
            elif requested == self.IDLE:
                self.state = self.IDLE
        elif name == "Set_Controller_Mode":
            self.control_mode, self.input_mode = values["Control_Mode"], values["Input_Mode"]
        elif name == "Set_Input_Torque":
            self.input_torque = float(values["Input_Torque"])
            self.commands_applied += 1
        elif name == "Set_Limits":
            self.velocity_limit = float(values["Velocity_Limit"])
            self.overspeed_turns_s = self.velocity_limit * VEL_LIMIT_TOLERANCE
            self.current_limit_a = float(values["Current_Limit"])
        elif name == "Estop":
            self.axis_error |= self.ESTOP
            self.state = self.IDLE
        elif name == "Clear_Errors":
            self.axis_error = 0
        else:
            self.frames_rejected += 1  # a command this emulator does not model (counted, ignored)

    def _answer(self, name: str) -> tuple[int, bytes] | None:
        values: dict[str, float | int]
        if name == "Heartbeat":
            return self._heartbeat()
        if name == "Get_Encoder_Estimates":
            return self._encoder()
        if name == "Get_Torques":
            values = {"Torque_Target": self.input_torque, "Torque_Estimate": self.applied_torque}
        elif name == "Get_Error":
            values = {"Active_Errors": self.axis_error, "Disarm_Reason": self.axis_error}
        else:
            self.frames_rejected += 1
            return None
        return self.codec.encode(self.node_id, name, values)

    # ---- the cycle ------------------------------------------------------------------------------------
    def torque_for_step(self, now_s: float) -> float:
        """The motor torque for the step starting at ``now_s`` (N·m); trips the watchdog when due."""
        if (
            self.state == self.CLOSED_LOOP
            and self.watchdog_timeout_s > 0
            and self.last_fed_s is not None
            and now_s - self.last_fed_s + _TIME_EPS_S >= self.watchdog_timeout_s
        ):
            self.axis_error |= self.WATCHDOG_EXPIRED
            self.state = self.IDLE
            self.watchdog_trips += 1
        torque = 0.0
        if (
            self.state == self.CLOSED_LOOP
            and self.control_mode == self.TORQUE_CONTROL
            and self.input_mode == self.PASSTHROUGH
            and math.isfinite(self.input_torque)
        ):
            limit = min(self.torque_limit_nm, self.current_limit_a * self.torque_constant)
            torque = max(-limit, min(limit, self.input_torque))
        self.applied_torque = torque
        return torque

    def overspeed(self, vel_turns_s: float) -> bool:
        """ODrive's overspeed check (``enable_overspeed_error``): in closed loop, a speed beyond
        vel_limit × vel_limit_tolerance disarms the axis with VELOCITY_LIMIT_VIOLATION. True: it did."""
        if self.state != self.CLOSED_LOOP or abs(vel_turns_s) <= self.overspeed_turns_s:
            return False
        self.disarm(self.VELOCITY_LIMIT_VIOLATION)
        return True

    def disarm(self, error: int) -> None:
        """An error disarms the axis: IDLE, no torque, the error in its Heartbeat until Clear_Errors."""
        self.axis_error |= error
        self.state = self.IDLE
        self.applied_torque = 0.0

    def measured(self, pos_turns: float, vel_turns_s: float) -> None:
        """The motor encoder's estimates after the step (turns, turns/s)."""
        self.pos_turns, self.vel_turns_s = pos_turns, vel_turns_s

    def cyclic_frames(self, now_s: float) -> list[Frame]:
        """The Heartbeat and encoder estimates due at ``now_s`` (their configured rates; 0 = off)."""
        frames = []
        if self.encoder_period_s > 0 and now_s >= self._next_encoder_s - 1e-9:
            frames.append(self._encoder())
            self._next_encoder_s = now_s + self.encoder_period_s
        if self.heartbeat_period_s > 0 and now_s >= self._next_heartbeat_s - 1e-9:
            frames.append(self._heartbeat())
            self._next_heartbeat_s = now_s + self.heartbeat_period_s
        return frames

    def _heartbeat(self) -> Frame:
        return self.codec.encode(
            self.node_id,
            "Heartbeat",
            {
                "Axis_Error": self.axis_error,
                "Axis_State": self.state,
                "Procedure_Result": self.procedure_result,
                "Trajectory_Done_Flag": 1,
            },
        )

    def _encoder(self) -> Frame:
        return self.codec.encode(
            self.node_id,
            "Get_Encoder_Estimates",
            {"Pos_Estimate": self.pos_turns, "Vel_Estimate": self.vel_turns_s},
        )
