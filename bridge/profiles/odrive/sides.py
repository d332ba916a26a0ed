"""The two ends of a cycle for the ``odrive`` profile (ODrive CANSimple): the same cycle as the
native protocol's (:class:`DriveSide`, :class:`ControllerSide`), spoken in ODrive's frames.

Per joint there are two ODrive nodes: the **motor axis** (``drive.node_ids``), which takes the torque,
and a **link encoder** node (``[drive.odrive] link_encoder_node_ids``), a second axis left IDLE whose encoder
estimates carry the link angle (one ODrive axis has one encoder). Per cycle the drive end sends
Get_Encoder_Estimates of every node (motor turns; link turns), a Heartbeat of every motor axis each
``status_divider`` cycles (and at cycle 0), and no Sync: CANSimple has none, so the controller answers
when it holds one estimate of every node, with one Set_Input_Torque per motor axis. CANSimple has no
counters or CRCs either: a lost or repeated frame cannot be told from a good one (docs/profiles.md).

Units: ODrive's turns, turns/s and motor N·m; the FMU's motor angle and torque input are
link-referred, so encoder turns = r·qm / 2π and the FMU's torque = r × the axis torque. Values travel
as float32, which is this profile's quantization.
"""

from __future__ import annotations

import math
from typing import Any

from bridge.cycle.controller_side import ControllerSide
from bridge.cycle.drive_side import (
    CommandSlots,
    DisturbanceTorques,
    DriveConfig,
    DriveHealth,
    DriveSide,
    DriveTrip,
    candump,
)
from bridge.cycle.drive_unit import AdaptedUnit
from bridge.cycle.faults import FeedbackSetView
from bridge.cycle.plant import FmuPlant
from bridge.cycle.stats import BOOKKEEPING, CODEC
from bridge.profiles.odrive import heartbeat_cycles
from bridge.profiles.odrive.axis import VEL_LIMIT_TOLERANCE, OdriveAxis
from bridge.profiles.odrive.codec import OdriveCodec
from bridge.protocol import DriveCodec, DriveState, FaultCode, FrameError, counter_for_cycle
from bridge.transport import Frame
from bridge.transport.frame import trusted_frame
from controller import Controller, Measurement

TWO_PI = 2.0 * math.pi
#: The Heartbeat period while the axes wait to be configured (ODrive's default rate).
STARTUP_HEARTBEAT_S = 0.1
#: The largest finite float32: the estimates travel as float32, which cantools would send as ±inf.
_FLOAT32_MAX = 3.4028234663852886e38


def _frame(pair: tuple[int, bytes]) -> Frame:
    return trusted_frame(pair[0], pair[1], False)


class OdriveSlots:
    """The controller's feedback slots: the link encoder of joint i is slot i, its motor axis n + i."""

    def __init__(self, node_ids: list[int], link_node_ids: list[int], estimates_id: int) -> None:
        n = len(node_ids)
        self._slot = {node: n + i for i, node in enumerate(node_ids)}
        self._slot.update({node: i for i, node in enumerate(link_node_ids)})
        self._estimates_id = estimates_id

    def __call__(self, arbitration_id: int) -> int | None:
        if arbitration_id & 0x1F != self._estimates_id or arbitration_id >= 0x800:
            return None
        return self._slot.get(arbitration_id >> 5)


class OdriveUnit(AdaptedUnit):
    """An ODrive axis seen through the drive rules' interface (DriveUnit's)."""

    def __init__(self, axis: OdriveAxis, gear_ratio: float) -> None:
        super().__init__(axis.node_id, gear_ratio)
        self.axis = axis

    @property
    def state(self) -> DriveState:
        axis = self.axis
        if axis.axis_error:
            return DriveState.FAULT
        if axis.state == axis.CLOSED_LOOP and axis.control_mode == axis.TORQUE_CONTROL:
            return DriveState.ENABLED
        return DriveState.DISABLED

    @property
    def fault_code(self) -> FaultCode:
        axis = self.axis
        if axis.axis_error & axis.WATCHDOG_EXPIRED:
            return FaultCode.WATCHDOG_EXPIRED
        if axis.axis_error & (axis.VELOCITY_LIMIT_VIOLATION | axis.POSITION_LIMIT_VIOLATION):
            return FaultCode.FEEDBACK_RANGE  # a measured value beyond what the axis allows or reports
        return FaultCode.INTERNAL if axis.axis_error else FaultCode.NONE

    @property
    def applied_nm(self) -> float:
        return self.gear_ratio * self.axis.applied_torque

    @property
    def torque_limit_nm(self) -> float:
        return self.gear_ratio * self.axis.torque_limit_nm

    @property
    def watchdog_trips(self) -> int:
        return self.axis.watchdog_trips

    def torque_for_step(self, time_s: float) -> float:
        """The FMU's (link-referred) torque over the step from ``time_s``: r × the axis torque."""
        axis = self.axis
        trips = axis.watchdog_trips
        torque = axis.torque_for_step(time_s)
        if axis.watchdog_trips != trips:
            self.watchdog_trip_times_s.append(time_s)
        self.saturated = torque != axis.input_torque and axis.state == axis.CLOSED_LOOP
        return self.gear_ratio * torque

    def trip(self, time_s: float, code: FaultCode) -> None:
        """The emulator's own fault (FMU error): the axis disarms with a system-level error."""
        axis = self.axis
        axis.axis_error |= axis.codec.error_bits["SYSTEM_LEVEL"]
        axis.state = axis.IDLE


class OdriveDriveSide(DriveSide):
    """The FMU behind ODrive axes: a motor axis and a link encoder node per joint."""

    values_hand_over = False  # the in-process loop runs ODrive's frames (float32 on the wire)

    def __init__(
        self,
        plant: FmuPlant,
        codec: DriveCodec,
        config: DriveConfig,
        gear_ratios: list[float],
        link_encoder_node_ids: list[int],
        torque_constant_nm_per_a: float,
        disturbance: DisturbanceTorques | None = None,
    ) -> None:
        super().__init__(plant, codec, config, disturbance)
        self.odrive = OdriveCodec()
        self.gear_ratios = list(gear_ratios)
        self.link_nodes = list(link_encoder_node_ids)
        watchdog_s = config.watchdog_ms / 1000.0
        # The scenario's torque limit is the FMU's (link-referred); the axis limits motor torque.
        self.axes = [
            OdriveAxis(
                node,
                self.odrive,
                torque_limit_nm=config.torque_limit_nm / ratio,
                torque_constant_nm_per_a=torque_constant_nm_per_a,
                current_limit_a=config.torque_limit_nm / ratio / torque_constant_nm_per_a,
                watchdog_timeout_s=watchdog_s,
                heartbeat_period_s=0.0,  # sent by cycle_frames, on the cycle count
                encoder_period_s=0.0,
            )
            for node, ratio in zip(self.node_ids, self.gear_ratios, strict=True)
        ]
        self.units = [
            OdriveUnit(axis, ratio) for axis, ratio in zip(self.axes, self.gear_ratios, strict=True)
        ]
        self.commands = CommandSlots(self.units)
        self.health = DriveHealth(self.units)
        self._axis_index = {axis.node_id: i for i, axis in enumerate(self.axes)}
        self._input_torque_id = self.odrive.command_id("Set_Input_Torque")
        self._estimates_id = self.odrive.command_id("Get_Encoder_Estimates")
        self._heartbeat_id = self.odrive.command_id("Heartbeat")
        self._joint_node = dict(zip(self.link_nodes, self.node_ids, strict=True))
        self._last_startup_heartbeat = -math.inf

    def cycle_frames(self, now: float = 0.0) -> list[Frame]:
        """Encoder estimates of every motor axis and link encoder node; Heartbeats when due.

        An axis in closed loop faster than its velocity limit allows disarms (ODrive's overspeed
        error), and a value beyond float32 (which cantools would send as ±inf) trips the joint's
        axis too: each reports it in a Heartbeat sent at once, and the run ends (DriveTripError).
        """
        values, n, encode = self._values, self.n, self.odrive.encode
        frames = []
        trips: list[DriveTrip] = []
        for i, (node, link_node, ratio) in enumerate(
            zip(self.node_ids, self.link_nodes, self.gear_ratios, strict=True)
        ):
            pos, vel = ratio * values[2 * n + i] / TWO_PI, ratio * values[3 * n + i] / TWO_PI
            link_pos, link_vel = values[i] / TWO_PI, values[n + i] / TWO_PI
            # One guard for the rare case, its diagnosis apart (_trip_joint): not a check per value.
            if abs(vel) > self.axes[i].overspeed_turns_s or not (
                abs(pos) + abs(vel) + abs(link_pos) + abs(link_vel) < _FLOAT32_MAX
            ):
                trip = self._trip_joint(i, {"Pos_Estimate": pos, "Vel_Estimate": vel}, link_pos, link_vel)
                if trip is not None:
                    trips.append(trip)
                    continue
            motor = {"Pos_Estimate": pos, "Vel_Estimate": vel}
            link = {"Pos_Estimate": link_pos, "Vel_Estimate": link_vel}
            frames.append(_frame(encode(node, "Get_Encoder_Estimates", motor)))
            frames.append(_frame(encode(link_node, "Get_Encoder_Estimates", link)))
        if trips:
            raise self.tripped(trips, [self._heartbeat_of(trip.joint - 1) for trip in trips])
        self.stats.streams["feedback"].sent += 2 * n
        frames += self.occasional_frames()
        self._sync_sent_at[counter_for_cycle(self.cycle)] = now
        self._released_at[counter_for_cycle(self.cycle)] = now
        self.budget.lap(CODEC)
        return frames

    def _trip_joint(
        self, index: int, motor: dict[str, float], link_pos: float, link_vel: float
    ) -> DriveTrip | None:
        """Joint ``index``'s motor axis faster than it allows (it disarms, VELOCITY_LIMIT_VIOLATION),
        or one of its estimates beyond float32 (the link encoder's count for its joint's axis, as a
        load encoder's would: VELOCITY_ or POSITION_LIMIT_VIOLATION); None: neither (a sum's guard)."""
        axis, node = self.axes[index], self.node_ids[index]
        vel = motor["Vel_Estimate"]
        if axis.overspeed(vel):
            return self._axis_trip(
                index,
                "motor velocity",
                vel,
                math.copysign(axis.overspeed_turns_s, vel),
                "turns/s",
                f"Get_Encoder_Estimates.Vel_Estimate of axis {node}; vel_limit {axis.velocity_limit:g} "
                f"turns/s × vel_limit_tolerance {VEL_LIMIT_TOLERANCE:g}",
                "the axis allows",
                axis.VELOCITY_LIMIT_VIOLATION,
            )
        estimates = (
            ("motor", node, "Pos_Estimate", motor["Pos_Estimate"]),
            ("motor", node, "Vel_Estimate", vel),
            ("link", self.link_nodes[index], "Pos_Estimate", link_pos),
            ("link", self.link_nodes[index], "Vel_Estimate", link_vel),
        )
        for side, estimate_node, signal, value in estimates:
            if math.isfinite(value) and abs(value) > _FLOAT32_MAX:
                velocity = signal == "Vel_Estimate"
                return self._axis_trip(
                    index,
                    f"{side} {'velocity' if velocity else 'position'}",
                    value,
                    math.copysign(_FLOAT32_MAX, value),
                    "turns/s" if velocity else "turns",
                    f"Get_Encoder_Estimates.{signal} of node {estimate_node}, float32",
                    "the feedback frame carries",
                    axis.VELOCITY_LIMIT_VIOLATION if velocity else axis.POSITION_LIMIT_VIOLATION,
                )
        return None

    def _axis_trip(
        self,
        index: int,
        quantity: str,
        value: float,
        bound: float,
        unit: str,
        where: str,
        beyond: str,
        error: int,
    ) -> DriveTrip:
        axis = self.axes[index]
        axis.disarm(error)
        name = next((k for k, v in self.odrive.error_bits.items() if v == error), hex(error))
        return DriveTrip(
            node=axis.node_id,
            joint=index + 1,
            cycle=self.cycle,
            time_s=self.time,
            quantity=quantity,
            value=value,
            bound=bound,
            unit=unit,
            where=where,
            beyond=beyond,
            fault=f"axis error {name} (0x{error:08X}) in its Heartbeat, axis IDLE",
            wire=(candump(_frame(axis._heartbeat())),),
        )

    def _heartbeat_of(self, index: int) -> Frame:
        self.stats.streams["status"].sent += 1
        return _frame(self.axes[index]._heartbeat())

    def startup_frames(self, now: float) -> list[Frame]:
        """An ODrive sends its Heartbeat from power-on, configured or not (a client such as
        odrive-can's ODriveCAN waits for it before anything else): every 100 ms of wall time."""
        if now - self._last_startup_heartbeat < STARTUP_HEARTBEAT_S:
            return []
        self._last_startup_heartbeat = now
        self.stats.streams["status"].sent += self.n
        return [_frame(axis._heartbeat()) for axis in self.axes]

    def occasional_frames(self) -> list[Frame]:
        if self.cycle % heartbeat_cycles(self.dt):
            return []
        self.stats.streams["status"].sent += self.n
        return [_frame(axis._heartbeat()) for axis in self.axes]

    def on_frame(self, frame: Frame, now: float = 0.0, lockstep: bool = True) -> list[Frame]:
        node = frame.arbitration_id >> 5
        index = self._axis_index.get(node)
        if index is None or frame.arbitration_id >= 0x800:
            return []  # a link encoder node takes no command here; others are not ours
        if frame.is_remote:
            # A query (RTR): a real ODrive answers every Get_* it has, and odrive-can asks so.
            answers = self.axes[index].on_frame(frame.arbitration_id, b"", True, self.time)
            self.stats.streams["config"].received += 1
            self.stats.streams["status"].sent += len(answers)
            self.budget.lap(CODEC)
            return [_frame(answer) for answer in answers]
        try:
            self.axes[index].on_frame(frame.arbitration_id, bytes(frame.data), False, self.time)
        except FrameError as exc:
            self.stats.errors[type(exc).__name__] = self.stats.errors.get(type(exc).__name__, 0) + 1
            if frame.arbitration_id & 0x1F == self._input_torque_id:
                self.stats.streams["command"].corrupted += 1
            self.units[index].reject_command()
            self.budget.lap(CODEC)
            return []
        self.budget.lap(CODEC)
        if frame.arbitration_id & 0x1F == self._input_torque_id:
            stats = self.stats.streams["command"]
            stats.received += 1
            if lockstep and self.commands.have[index]:
                stats.duplicated += 1  # this cycle's command again (CANSimple cannot tell otherwise)
            self.commands.mark_arrival(index, self.cycle)
            self._record_latency(counter_for_cycle(self.cycle), now)
            self.commands.accept(
                index, self.axes[index].input_torque * self.gear_ratios[index], True, self.cycle, self.time
            )
        else:
            self.stats.streams["config"].received += 1
            axis = self.axes[index]
            if axis.state == axis.CLOSED_LOOP and axis.control_mode == axis.TORQUE_CONTROL:
                self.configured.add(node)
        self.budget.lap(BOOKKEEPING)
        return []

    def stream_and_node(self, arbitration_id: int) -> tuple[str, int]:
        """CANSimple's command ids; a link encoder node's frames count for its joint's motor axis."""
        node, command = arbitration_id >> 5, arbitration_id & 0x1F
        if arbitration_id >= 0x800:
            return "unknown", node
        node = self._joint_node.get(node, node)
        if command == self._estimates_id:
            return "feedback", node
        if command == self._input_torque_id:
            return "command", node
        return ("status" if command == self._heartbeat_id else "config"), node

    def controller_view(self) -> FeedbackSetView:
        """The controller answers once it holds an estimate of every node, a torque per axis."""
        slots = OdriveSlots(self.node_ids, self.link_nodes, self._estimates_id)
        n = self.n
        return FeedbackSetView(slots, 2 * n, lambda _answer: n)

    def reboot(self, node: int) -> None:
        raise FrameError("drive_reboot is not modelled for the odrive profile")

    def summary(self) -> dict[str, Any]:
        result = super().summary()
        result["profile"] = "odrive"
        result["axis_errors"] = {str(axis.node_id): axis.axis_error for axis in self.axes}
        return result


class OdriveControllerSide(ControllerSide):
    """The controller behind ODrive axes: configures them, answers each full set of estimates."""

    def __init__(
        self,
        controller: Controller,
        codec: DriveCodec,
        node_ids: list[int],
        dt: float,
        torque_limit_nm: float,
        gear_ratios: list[float],
        link_encoder_node_ids: list[int],
        torque_constant_nm_per_a: float,
        record_theta: bool = False,
    ) -> None:
        super().__init__(controller, codec, node_ids, dt, torque_limit_nm, record_theta=record_theta)
        self.odrive = OdriveCodec()
        self.gear_ratios = list(gear_ratios)
        self.link_nodes = list(link_encoder_node_ids)
        self.torque_constant = torque_constant_nm_per_a
        self._motor_index = {node: i for i, node in enumerate(node_ids)}
        self._link_index = {node: i for i, node in enumerate(link_encoder_node_ids)}
        self._have = [False] * (2 * self.n)
        self._closed_loop = self.odrive.state_codes["CLOSED_LOOP_CONTROL"]
        self._next_cycle = 0

    def startup_frames(self) -> list[Frame]:
        """Per motor axis: torque control with passthrough input, the limits, closed loop."""
        frames = []
        for node, ratio in zip(self.node_ids, self.gear_ratios, strict=True):
            current_limit_a = self.torque_limit_nm / ratio / self.torque_constant
            for name, values in (
                ("Set_Controller_Mode", {"Control_Mode": 1, "Input_Mode": 1}),
                ("Set_Limits", {"Velocity_Limit": 1000.0, "Current_Limit": current_limit_a}),
                ("Set_Axis_State", {"Axis_Requested_State": self._closed_loop}),
            ):
                frames.append(_frame(self.odrive.encode(node, name, values)))
                self.stats.streams["config"].sent += 1
        return frames

    @property
    def last_sync_cycle(self) -> int | None:
        return self.last_cycle

    def on_frame(self, frame: Frame, now: float = 0.0) -> list[Frame]:
        budget = self.budget
        if frame.is_remote:
            return []  # another master's query on a shared bus: the axis answers it, not us
        try:
            message = self.odrive.decode(frame.arbitration_id, frame.data)
        except FrameError as exc:
            self.stats.errors[type(exc).__name__] = self.stats.errors.get(type(exc).__name__, 0) + 1
            budget.lap(CODEC)
            return []
        budget.lap(CODEC)
        node, name = message.node_id, message.name
        if name == "Get_Encoder_Estimates":
            values = message.values
            if node in self._motor_index:
                i = self._motor_index[node]
                self._qm[i] = values["Pos_Estimate"] * TWO_PI / self.gear_ratios[i]
                self._qmd[i] = values["Vel_Estimate"] * TWO_PI / self.gear_ratios[i]
                self._have[self.n + i] = True
            elif node in self._link_index:
                i = self._link_index[node]
                self._q[i] = values["Pos_Estimate"] * TWO_PI
                self._qd[i] = values["Vel_Estimate"] * TWO_PI
                self._have[i] = True
            else:
                return []
            self.stats.streams["feedback"].received += 1
            budget.lap(BOOKKEEPING)
            if all(self._have):
                return self._answer(now)
        elif name == "Heartbeat" and node in self._motor_index:
            self.stats.streams["status"].received += 1
            state = message.values["Axis_State"]
            error = message.values["Axis_Error"]
            self.drive_state[node] = (
                DriveState.FAULT
                if error
                else DriveState.ENABLED
                if state == self._closed_loop
                else DriveState.DISABLED
            )
            if state == self._closed_loop and not error:
                self.acknowledged[node] = self.torque_limit_nm
                if len(self.acknowledged) == self.n:
                    self.ever_configured = True
        return []

    def _answer(self, now: float) -> list[Frame]:
        """Cycle k's torque, one Set_Input_Torque per motor axis (motor N·m: the FMU's / r)."""
        self._have = [False] * (2 * self.n)
        k = self._next_cycle
        self._next_cycle += 1
        measurement = Measurement.of(self._q[:], self._qd[:], self._qm[:], self._qmd[:])
        torques = self._compute_values(k, measurement, now, 0.0)
        encode = self.odrive.encode
        frames = [
            _frame(encode(node, "Set_Input_Torque", {"Input_Torque": torques[i] / self.gear_ratios[i]}))
            for i, node in enumerate(self.node_ids)
        ]
        self.stats.streams["command"].sent += self.n
        self.budget.lap(CODEC)
        return frames

    def summary(self) -> dict[str, Any]:
        result = super().summary()
        result["profile"] = "odrive"
        return result
