"""The two ends of a cycle for the ``mit`` profile: the same cycle as the native protocol's, spoken
in MIT-mode frames.

One MIT frame carries one encoder. An MIT actuator reports its output shaft, which drives the
joint's spring: that is the FMU's (link-referred) motor angle ``qm``, its velocity and its torque,
so no gear ratio appears on this wire. The link angle ``q`` comes from a **second MIT id per joint**
(``[drive.mit] link_encoder_ids``, default motor id + 16): an encoder that answers like a motor and
applies no torque, as the odrive profile's link encoder node does.

Katz's firmware answers every frame it receives. The emulator answers at the start of the next
cycle, with the state then. Under ``fjr run`` every id that has spoken answers each cycle (the
controller host polls every id every cycle, so this is the firmware's one reply per frame, and a
command lost or late costs a torque, not the next measurement: the two ends keep the same cycle
count). ``fjr drive`` alone (:attr:`alone`) answers as the firmware does for any master: each id
that heard a frame since its last reply, once. The controller
answers when it holds a reply of every id: one torque-mode command per motor (kp = kd = 0, the
feed-forward torque) and one zero command per link encoder, which is what makes it reply. No Sync,
no counters, no CRC: a lost or repeated frame cannot be told from a good one (docs/profiles.md#mit).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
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
from bridge.cycle.plant import FmuPlant
from bridge.cycle.stats import BOOKKEEPING, CODEC
from bridge.protocol import DriveCodec, DriveState, FaultCode, FrameError, counter_for_cycle
from bridge.transport import Frame
from bridge.transport.frame import trusted_frame
from controller import Controller, Measurement

from .codec import (
    COMMAND_DLC,
    ENTER_MOTOR_MODE,
    Limits,
    Reply,
    pack_reply,
    torque_command,
    unpack_reply,
)
from .motor import MOTOR, MitMotor


class MitUnit(AdaptedUnit):
    """An MIT motor seen through the drive rules' interface (DriveUnit's)."""

    def __init__(self, motor: MitMotor, gear_ratio: float, state_of: Any) -> None:
        super().__init__(motor.motor_id, gear_ratio)
        self.motor = motor
        self._state_of = state_of  # () -> (qm, qmd) of its joint at the cycle's start

    @property
    def state(self) -> DriveState:
        return DriveState.ENABLED if self.motor.mode == MOTOR else DriveState.DISABLED

    @property
    def fault_code(self) -> FaultCode:
        return FaultCode.WATCHDOG_EXPIRED if self.motor.timed_out else FaultCode.NONE

    @property
    def applied_nm(self) -> float:
        return self.motor.applied_nm

    @property
    def torque_limit_nm(self) -> float:
        return self.motor.torque_limit_nm

    @property
    def watchdog_trips(self) -> int:
        return self.motor.timeouts

    def torque_for_step(self, time_s: float) -> float:
        motor = self.motor
        trips = motor.timeouts
        position, velocity = self._state_of()
        torque = motor.torque_for_step(time_s, position, velocity)
        if motor.timeouts != trips:
            self.watchdog_trip_times_s.append(time_s)
        self.saturated = motor.saturated
        return torque

    def trip(self, time_s: float, code: FaultCode) -> None:
        """The emulator's own fault (FMU error): the gate driver off, as on exit."""
        self.motor.mode = "menu"


class ReplyCountView:
    """:class:`~bridge.cycle.faults.ControllerView` for MIT mode: every reply goes to the master's
    one id (the motor in byte 0), so the controller's set is counted, not told apart by id; it
    answers each ``slots`` replies with ``answer`` frames (faults on the replies are refused for
    this profile, so every cycle's set arrives whole)."""

    def __init__(self, reply_id: int, slots: int, answer: int) -> None:
        self._reply_id, self._slots, self._answer = reply_id, slots, answer
        self._held = 0

    def frames_answered(self, frames: Iterable[Frame]) -> int:
        answered = 0
        for frame in frames:
            if frame.arbitration_id != self._reply_id:
                continue
            self._held += 1
            if self._held == self._slots:
                answered += self._answer
                self._held = 0
        return answered


def _frame(arbitration_id: int, data: bytes) -> Frame:
    return trusted_frame(arbitration_id, data, False)


class MitDriveSide(DriveSide):
    """The FMU behind MIT-mode motors: a motor and a link encoder id per joint."""

    values_hand_over = False  # the in-process loop runs the frames (this profile's quantization)

    def __init__(
        self,
        plant: FmuPlant,
        codec: DriveCodec,
        config: DriveConfig,
        gear_ratios: list[float],
        link_encoder_ids: list[int],
        limits: Limits,
        master_id: int,
        disturbance: DisturbanceTorques | None = None,
        model: str = "",
    ) -> None:
        super().__init__(plant, codec, config, disturbance)
        self.limits = limits
        self.model = model
        self.master_id = master_id
        self.link_ids = list(link_encoder_ids)
        timeout_s = config.watchdog_ms / 1000.0
        self.motors = [MitMotor(node, limits, timeout_s, config.torque_limit_nm) for node in self.node_ids]
        self.links = [MitMotor(node, limits, 0.0, 0.0) for node in self.link_ids]
        self.units = [
            MitUnit(motor, ratio, self._joint_state(i))
            for i, (motor, ratio) in enumerate(zip(self.motors, gear_ratios, strict=True))
        ]
        self.commands = CommandSlots(self.units)
        self.health = DriveHealth(self.units)
        self._motor_index = {node: i for i, node in enumerate(self.node_ids)}
        self._link_index = {node: i for i, node in enumerate(self.link_ids)}

    def _joint_state(self, index: int) -> Any:
        n = self.n
        return lambda: (self._values[2 * n + index], self._values[3 * n + index])

    def cycle_frames(self, now: float = 0.0) -> list[Frame]:
        """A reply of every motor (qm, qmd, its torque) and link encoder (q, qd) that has spoken.

        A position or velocity beyond the model's range cannot be carried (the firmware would clamp
        it into the frame, silently, and the controller would act on a wrong value): the joint's
        motor leaves motor mode (torque off) and the run ends (DriveTripError), naming the value.
        """
        values, n = self._values, self.n
        frames = []
        trips: list[DriveTrip] = []
        for i in range(n):
            motor, link = self.motors[i], self.links[i]
            state = (
                (motor, "motor", motor.position(values[2 * n + i]), values[3 * n + i], motor.applied_nm),
                (link, "link", link.position(values[i]), values[n + i], 0.0),
            )
            for who, side, position, velocity, torque in state:
                if not who.spoke or (self.alone and not who.heard):
                    continue
                who.heard = False
                trip = self._range_trip_of(i, who, side, position, velocity)
                if trip is not None:
                    trips.append(trip)
                    break
                frames.append(self._reply(who.motor_id, position, velocity, torque))
        if trips:
            raise self.tripped(trips, [])
        self.stats.streams["feedback"].sent += len(frames)
        self._sync_sent_at[counter_for_cycle(self.cycle)] = now
        self._released_at[counter_for_cycle(self.cycle)] = now
        self.budget.lap(CODEC)
        return frames

    def _range_trip_of(
        self, index: int, who: MitMotor, side: str, position: float, velocity: float
    ) -> DriveTrip | None:
        limits = self.limits
        if abs(position) <= limits.position_rad and abs(velocity) <= limits.velocity_rad_s:
            return None
        velocity_out = abs(velocity) > limits.velocity_rad_s
        value = velocity if velocity_out else position
        bound = limits.velocity_rad_s if velocity_out else limits.position_rad
        motor = self.motors[index]
        motor.mode = "menu"  # safe torque off: the gate driver off, as on exit
        motor.applied_nm = 0.0
        self.units[index].saturated = False
        clamped = self._reply(who.motor_id, position, velocity, 0.0)
        return DriveTrip(
            node=motor.motor_id,
            joint=index + 1,
            cycle=self.cycle,
            time_s=self.time,
            quantity=f"{side} {'velocity' if velocity_out else 'position'}",
            value=value,
            bound=math.copysign(bound, value),
            unit="rad/s" if velocity_out else "rad",
            where=f"the MIT reply of id {who.motor_id}, {'12' if velocity_out else '16'} bits over "
            f"±{bound:g} ([drive.mit] model {self.model!r} or its range override)",
            beyond="the reply frame carries",
            fault="no fault report exists in MIT mode: the emulator turns the motor's torque off "
            "(the firmware would send the clamped value shown)",
            wire=(candump(clamped),),
        )

    def _reply(self, motor_id: int, position: float, velocity: float, torque: float) -> Frame:
        return _frame(self.master_id, pack_reply(Reply(motor_id, position, velocity, torque), self.limits))

    def on_frame(self, frame: Frame, now: float = 0.0, lockstep: bool = True) -> list[Frame]:
        arbitration_id = frame.arbitration_id
        index = self._motor_index.get(arbitration_id)
        link = self._link_index.get(arbitration_id)
        if (index is None and link is None) or frame.is_extended_id:
            return []
        motor = self.motors[index] if index is not None else self.links[link]  # type: ignore[index]
        try:
            if len(frame.data) != COMMAND_DLC:
                raise FrameError(f"MIT frame to id {arbitration_id}: {len(frame.data)} bytes, not 8")
            what = motor.on_frame(bytes(frame.data), self.time)
        except FrameError as exc:
            self.stats.errors[type(exc).__name__] = self.stats.errors.get(type(exc).__name__, 0) + 1
            if index is not None:
                self.stats.streams["command"].corrupted += 1
                self.units[index].reject_command()
            self.budget.lap(CODEC)
            return []
        self.budget.lap(CODEC)
        if what == "zero":
            j = index if index is not None else link
            motor.set_zero(self._values[2 * self.n + j] if index is not None else self._values[j])
        if index is None or what != "command":
            self.stats.streams["config"].received += 1
            joint = index if index is not None else link
            if what in ("enter", "exit"):
                # A joint is ready once its motor and its link encoder are both in motor mode: its
                # cycle's replies are then whole (over Zenoh the entries of two ids may cross).
                ready = self.motors[joint].mode == MOTOR and self.links[joint].mode == MOTOR  # type: ignore[index]
                node = self.node_ids[joint]  # type: ignore[index]
                (self.configured.add if ready else self.configured.discard)(node)
            self.budget.lap(BOOKKEEPING)
            return []
        stats = self.stats.streams["command"]
        stats.received += 1
        if lockstep and self.commands.have[index]:
            stats.duplicated += 1  # this cycle's command again (MIT mode cannot tell otherwise)
        self.commands.mark_arrival(index, self.cycle)
        self._record_latency(counter_for_cycle(self.cycle), now)
        self.commands.accept(index, motor.command.torque_nm, True, self.cycle, self.time)
        self.budget.lap(BOOKKEEPING)
        return []

    def stream_and_node(self, arbitration_id: int) -> tuple[str, int]:
        """A motor's commands; a link encoder's poll counts as its joint's configuration traffic."""
        if arbitration_id == self.master_id:
            return "feedback", self.node_ids[0]  # every reply shares the master's id
        if arbitration_id in self._motor_index:
            return "command", arbitration_id
        if arbitration_id in self._link_index:
            return "config", self.node_ids[self._link_index[arbitration_id]]
        return "unknown", arbitration_id

    def controller_view(self) -> ReplyCountView:
        """The controller answers each full set of 2n replies with 2n frames (n torques, n polls)."""
        return ReplyCountView(self.master_id, 2 * self.n, 2 * self.n)

    def reboot(self, node: int) -> None:
        raise FrameError("drive_reboot is not modelled for the mit profile")

    def summary(self) -> dict[str, Any]:
        result = super().summary()
        result["profile"] = "mit"
        result["mit"] = {
            "can_timeouts": {str(m.motor_id): m.timeouts for m in self.motors},
            "mode": {str(m.motor_id): m.mode for m in [*self.motors, *self.links]},
            "model": self.model,
            "ranges": {
                "position_rad": self.limits.position_rad,
                "velocity_rad_s": self.limits.velocity_rad_s,
                "torque_nm": self.limits.torque_nm,
            },
        }
        return result


class MitControllerSide(ControllerSide):
    """The controller in front of MIT-mode motors: enters motor mode, answers each set of replies."""

    def __init__(
        self,
        controller: Controller,
        codec: DriveCodec,
        node_ids: list[int],
        dt: float,
        torque_limit_nm: float,
        link_encoder_ids: list[int],
        limits: Limits,
        master_id: int,
        record_theta: bool = False,
    ) -> None:
        super().__init__(controller, codec, node_ids, dt, torque_limit_nm, record_theta=record_theta)
        self.limits = limits
        self.master_id = master_id
        self.link_ids = list(link_encoder_ids)
        self._motor_index = {node: i for i, node in enumerate(node_ids)}
        self._link_index = {node: i for i, node in enumerate(self.link_ids)}
        self._have = [False] * (2 * self.n)
        self._next_cycle = 0
        self._poll = torque_command(0.0, limits)  # kp = kd = τ = 0: a reply, no torque
        self.out_of_range_commands = 0

    def startup_frames(self) -> list[Frame]:
        """Enter motor mode, on every motor and link encoder id."""
        self.stats.streams["config"].sent += 2 * self.n
        return [_frame(node, ENTER_MOTOR_MODE) for node in [*self.node_ids, *self.link_ids]]

    @property
    def last_sync_cycle(self) -> int | None:
        return self.last_cycle

    def on_frame(self, frame: Frame, now: float = 0.0) -> list[Frame]:
        budget = self.budget
        if frame.arbitration_id != self.master_id or frame.is_extended_id:
            return []
        try:
            reply = unpack_reply(frame.data, self.limits)
        except FrameError as exc:
            self.stats.errors[type(exc).__name__] = self.stats.errors.get(type(exc).__name__, 0) + 1
            budget.lap(CODEC)
            return []
        budget.lap(CODEC)
        node = reply.motor_id
        if node in self._motor_index:
            i = self._motor_index[node]
            self._qm[i], self._qmd[i] = reply.position_rad, reply.velocity_rad_s
            self._have[self.n + i] = True
            if node not in self.acknowledged:  # its first reply: it heard motor mode's entry
                self.drive_state[node] = DriveState.ENABLED
                self.acknowledged[node] = self.torque_limit_nm
                if len(self.acknowledged) == self.n:
                    self.ever_configured = True
        elif node in self._link_index:
            i = self._link_index[node]
            self._q[i], self._qd[i] = reply.position_rad, reply.velocity_rad_s
            self._have[i] = True
        else:
            return []
        self.stats.streams["feedback"].received += 1
        budget.lap(BOOKKEEPING)
        return self._answer(now) if all(self._have) else []

    def _answer(self, now: float) -> list[Frame]:
        """Cycle k's torques, one torque-mode command per motor, then one poll per link encoder."""
        self._have = [False] * (2 * self.n)
        k = self._next_cycle
        self._next_cycle += 1
        measurement = Measurement.of(self._q[:], self._qd[:], self._qm[:], self._qmd[:])
        torques = self._compute_values(k, measurement, now, 0.0)
        limits = self.limits
        frames = [_frame(node, torque_command(torques[i], limits)) for i, node in enumerate(self.node_ids)]
        frames += [_frame(node, self._poll) for node in self.link_ids]
        self.stats.streams["command"].sent += self.n
        self.stats.streams["config"].sent += self.n
        self.budget.lap(CODEC)
        return frames

    def summary(self) -> dict[str, Any]:
        result = super().summary()
        result["profile"] = "mit"
        return result
