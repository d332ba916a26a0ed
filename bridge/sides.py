"""The two ends of one control cycle, free of transports and clocks.

:class:`DriveSide` is the plant side: the FMU behind one emulated drive per joint. It owns simulation
time. Per cycle k it encodes feedback (and every ``status_divider``-th cycle a status) plus a Sync
carrying k, takes the torque commands that come back, and steps the FMU.

:class:`ControllerSide` is the controller's end: it decodes feedback, and on Sync k computes the
torque for cycle k and encodes one command per joint with alive counter ``k mod 15``.

Hosts (bridge.hosts) move the frames between the two over a transport, in lockstep or paced by the
wall clock; the in-process loop (bridge.closed_loop) hands them over directly. Because every run goes
through these same two objects, a lockstep run over any transport reproduces the in-process loop
bit for bit. Wall-clock times are passed in by the host (``now`` arguments, seconds on
:func:`time.monotonic`); only statistics use them, never the simulation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bridge.drive import DriveUnit
from bridge.plant import FmuPlant, PlantStepError
from bridge.protocol import (
    COUNTER_MODULUS,
    DriveCodec,
    DriveCounters,
    DriveState,
    DriveStatus,
    E2EReceiver,
    E2EStatus,
    FaultCode,
    Feedback,
    FeedbackLink,
    FeedbackMotor,
    FrameError,
    LimitResult,
    Sync,
    TorqueCommand,
    TorqueLimitAck,
    TorqueLimitConfig,
    counter_for_cycle,
)
from bridge.protocol import layout as protocol_layout
from bridge.records import ColumnRecorder, joint_columns
from bridge.transport import Frame
from bridge.transport.frame import trusted_frame
from controller import Controller, Measurement

#: Commands are clipped to what the wire can carry (TorqueCommand.Torque range); the drive then
#: applies its own, smaller, limit and reports saturation. Clipping is counted.
WIRE_TORQUE_MAX_NM = 524.286

#: DriveCounters every this many cycles (the bus-load figure assumes the same).
COUNTERS_DIVIDER = 100

STREAMS = ("command", "feedback", "status", "sync", "config")


@dataclass
class StreamStats:
    """Frame accounting of one stream (one direction, one message kind, all joints)."""

    sent: int = 0
    received: int = 0
    lost: int = 0
    corrupted: int = 0
    late: int = 0

    def as_dict(self) -> dict[str, int]:
        return {
            "sent": self.sent,
            "received": self.received,
            "lost": self.lost,
            "corrupted": self.corrupted,
            "late": self.late,
        }


@dataclass
class SideStats:
    streams: dict[str, StreamStats] = field(default_factory=lambda: {s: StreamStats() for s in STREAMS})
    latency_us: list[float] = field(default_factory=list)
    errors: dict[str, int] = field(default_factory=dict)

    def count_corrupted(self, arbitration_id: int, exc: Exception) -> str:
        """Count a frame that failed to decode, by error type and by stream; returns the stream."""
        name = type(exc).__name__
        self.errors[name] = self.errors.get(name, 0) + 1
        stream = _stream_of_id(arbitration_id)
        if stream in self.streams:
            self.streams[stream].corrupted += 1
        return stream


_STREAM_OF_MESSAGE = {
    "TorqueCommand": "command",
    "FeedbackLink": "feedback",
    "FeedbackMotor": "feedback",
    "FeedbackFD": "feedback",
    "FeedbackCompact": "feedback",
    "DriveStatus": "status",
    "DriveCounters": "status",
    "Sync": "sync",
    "TorqueLimitConfig": "config",
    "TorqueLimitAck": "config",
}
_STREAM_OF_FUNCTION = {
    spec.function_code: _STREAM_OF_MESSAGE[spec.name] for spec in protocol_layout.MESSAGE_SPECS
}


#: isinstance tuples built once (``A | B`` in a hot isinstance call builds a union object per call).
_FEEDBACK_TYPES = (FeedbackLink, FeedbackMotor, Feedback)
_LINK_TYPES = (FeedbackLink, Feedback)
_MOTOR_TYPES = (FeedbackMotor, Feedback)


def _stream_of_id(arbitration_id: int) -> str:
    return _STREAM_OF_FUNCTION.get(arbitration_id >> 7, "unknown")


def _to_frames(codec_frames: list[tuple[int, bytes]], fd: bool) -> list[Frame]:
    # The codec's ids and DLCs are valid by construction: skip Frame's checks (hot path).
    return [trusted_frame(frame_id, data, fd and len(data) > 8) for frame_id, data in codec_frames]


def make_codec(node_ids: list[int], gear_ratios: list[float], feedback_layout: str) -> DriveCodec:
    return DriveCodec(
        gear_ratio=dict(zip(node_ids, gear_ratios, strict=True)), feedback_layout=feedback_layout
    )


class DriveSide:
    """Emulated drives around one FMU instance; steps only when told to."""

    def __init__(
        self,
        plant: FmuPlant,
        codec: DriveCodec,
        node_ids: list[int],
        dt: float,
        torque_limit_nm: float,
        watchdog_ms: float,
        status_divider: int,
        disturbance: Any | None = None,
        disturbance_inertia: tuple[np.ndarray, np.ndarray] | None = None,
        disturbance_scale: float = 1.0,
        fd: bool = False,
    ) -> None:
        self.plant = plant
        self.codec = codec
        self.node_ids = list(node_ids)
        self.n = len(node_ids)
        self.dt = dt
        self.status_divider = status_divider
        self.fd = fd
        self.units = [DriveUnit(node, torque_limit_nm, watchdog_ms / 1000.0) for node in node_ids]
        self._index = {node: i for i, node in enumerate(node_ids)}
        self.disturbance = disturbance
        self.disturbance_inertia = disturbance_inertia
        self.disturbance_scale = disturbance_scale
        # Per-joint (1-D) inertias take the list path of the disturbance (same products, no numpy).
        self._inertia_lists: tuple[list[float], list[float]] | None = None
        if disturbance_inertia is not None and hasattr(disturbance, "torque_lists"):
            link_inertia, motor_inertia = (np.asarray(x, dtype=float) for x in disturbance_inertia)
            if link_inertia.shape == motor_inertia.shape == (self.n,):
                self._inertia_lists = (link_inertia.tolist(), motor_inertia.tolist())
        self.cycle = 0
        self.time = plant.time
        self.stats = SideStats()
        self.configured: set[int] = set()
        self._command_rx = [E2EReceiver(f"TorqueCommand_N{node}") for node in node_ids]
        self._have_command = [False] * self.n
        self._command_for_cycle = [math.nan] * self.n
        self._sync_sent_at = [math.nan] * COUNTER_MODULUS
        self._ack_counter = 0
        self._last_valid_cycle = -1
        self.fault: str | None = None
        n = self.n
        self.record = ColumnRecorder(
            ["k", "t", "wall_s"]
            + joint_columns("q", n)
            + joint_columns("qd", n)
            + joint_columns("qm", n)
            + joint_columns("qmd", n)
            + joint_columns("tau_cmd", n)
            + joint_columns("tau_applied", n)
            + joint_columns("saturated", n)
            + joint_columns("drive_state", n)
            + joint_columns("d_link", n)
            + joint_columns("d_motor", n),
            capacity=4096,
        )
        # The plant's outputs as one flat list (q, qd, qm, qmd, n each): cheaper than numpy per cycle.
        self._values = plant.output_values()

    # ---- what the plant looks like now -------------------------------------------------------
    def measurement(self) -> Measurement:
        """The exact plant state at the start of the current cycle (no wire quantization)."""
        values, n = self._values, self.n
        return Measurement(
            q=np.array(values[0:n]),
            qd=np.array(values[n : 2 * n]),
            qm=np.array(values[2 * n : 3 * n]),
            qmd=np.array(values[3 * n : 4 * n]),
        )

    def cycle_frames(self, now: float = 0.0) -> list[Frame]:
        """Feedback for every joint, a status every ``status_divider`` cycles, then Sync(k)."""
        values, n = self._values, self.n
        counter = counter_for_cycle(self.cycle)
        frames: list[Frame] = []
        for i, node in enumerate(self.node_ids):
            feedback = Feedback(node, values[i], values[n + i], values[2 * n + i], values[3 * n + i], counter)
            try:
                encoded = self.codec.encode_feedback(feedback)
            except FrameError as exc:
                # The plant left the encodable range: the drive faults rather than lie about it.
                self.units[i].trip(self.time, FaultCode.FEEDBACK_RANGE)
                self.fault = f"feedback of node {node} not encodable at t={self.time:.6f} s: {exc}"
                raise
            frames += _to_frames(encoded, self.fd)
            self.stats.streams["feedback"].sent += len(encoded)
        if self.cycle % self.status_divider == 0:
            frames += self.status_frames(counter_for_cycle(self.cycle // self.status_divider))
        if self.cycle % COUNTERS_DIVIDER == 0:
            frames += self.counter_frames(counter_for_cycle(self.cycle // COUNTERS_DIVIDER))
        frames += _to_frames([self.codec.encode_sync(Sync(self.cycle % (1 << 28)))], False)
        self.stats.streams["sync"].sent += 1
        self._sync_sent_at[counter] = now
        return frames

    def status_frames(self, counter: int) -> list[Frame]:
        frames = []
        for unit in self.units:
            status = DriveStatus(
                unit.node_id,
                unit.state,
                unit.fault_code,
                unit.saturated,
                unit.watchdog_tripped,
                float(unit.applied_nm),
                float(unit.torque_limit_nm),
                counter,
            )
            frames += _to_frames([self.codec.encode_drive_status(status)], False)
            self.stats.streams["status"].sent += 1
        return frames

    def counter_frames(self, counter: int) -> list[Frame]:
        stats = self.stats.streams["command"]
        frames = []
        for unit in self.units:
            counts = DriveCounters(
                unit.node_id,
                unit.rx_ok % (1 << 24),
                unit.rx_invalid % (1 << 12),
                stats.lost % (1 << 12),
                counter,
            )
            frames += _to_frames([self.codec.encode_drive_counters(counts)], False)
            self.stats.streams["status"].sent += 1
        return frames

    # ---- what comes back -----------------------------------------------------------------------
    def on_frame(self, frame: Frame, now: float = 0.0, lockstep: bool = True) -> list[Frame]:
        """Handle one received frame; returns frames to send back (acknowledgements)."""
        try:
            message = self.codec.decode(frame.arbitration_id, frame.data)
        except FrameError as exc:
            stream = self.stats.count_corrupted(frame.arbitration_id, exc)
            node = frame.arbitration_id & 0x7F
            if stream == "command" and node in self._index:
                self.units[self._index[node]].reject_command()
            return []
        if isinstance(message, TorqueCommand):
            self._on_command(message, now, lockstep)
            return []
        if isinstance(message, TorqueLimitConfig):
            return self._on_limit_config(message)
        # Frames of our own kinds (another drive's feedback on a shared bus) are not for us.
        return []

    def _on_command(self, message: TorqueCommand, now: float, lockstep: bool) -> None:
        stats = self.stats.streams["command"]
        index = self._index.get(message.node_id)
        if index is None:
            return
        stats.received += 1
        unit = self.units[index]
        check = self._command_rx[index].check(message.counter)
        expected = counter_for_cycle(self.cycle)
        sent_at = self._sync_sent_at[message.counter]
        if lockstep:
            if message.counter != expected or self._have_command[index]:
                # An answer to an earlier cycle (arrived after its timeout) or a duplicate: never applied.
                stats.late += 1
                unit.reject_command()
                return
        elif check.status is E2EStatus.REPEATED:
            unit.reject_command()
            return
        elif message.counter != expected:
            stats.late += 1  # fresh but for an earlier cycle: applied (zero-order hold), counted late
        if not math.isnan(sent_at) and now:
            self.stats.latency_us.append((now - sent_at) * 1e6)
        unit.accept_command(self.time, message.torque_nm, message.enable)
        self._have_command[index] = True
        self._command_for_cycle[index] = message.torque_nm
        self._last_valid_cycle = self.cycle

    def _on_limit_config(self, message: TorqueLimitConfig) -> list[Frame]:
        index = self._index.get(message.node_id)
        if index is None:
            return []
        self.stats.streams["config"].received += 1
        limit, clamped = self.units[index].set_torque_limit(message.torque_limit_nm)
        self.configured.add(message.node_id)
        ack = TorqueLimitAck(
            message.node_id,
            LimitResult.CLAMPED if clamped else LimitResult.ACCEPTED,
            limit,
            message.counter,
        )
        self.stats.streams["config"].sent += 1
        return _to_frames([self.codec.encode_torque_limit_ack(ack)], False)

    def accept_torques(self, torques: np.ndarray) -> None:
        """In-process path without a wire: valid commands (enable = 1) for every joint this cycle."""
        for i, unit in enumerate(self.units):
            unit.accept_command(self.time, float(torques[i]), True)
            self._have_command[i] = True
            self._command_for_cycle[i] = float(torques[i])
        self._last_valid_cycle = self.cycle

    @property
    def commands_complete(self) -> bool:
        return all(self._have_command)

    @property
    def cycles_without_command(self) -> int:
        return self.cycle - self._last_valid_cycle

    # ---- the step ------------------------------------------------------------------------------
    def finish_cycle(self, now: float = 0.0, lockstep: bool = True) -> None:
        """Apply the drive rules and step the FMU over [t_k, t_k + dt]; then k → k + 1."""
        n = self.n
        if lockstep:
            # In lockstep every cycle expects exactly one command per joint.
            self.stats.streams["command"].lost += self._have_command.count(False)
        time_s = self.time
        torques = [unit.torque_for_step(time_s) for unit in self.units]
        d_link = d_motor = None
        if self._inertia_lists is not None:
            link_inertia, motor_inertia = self._inertia_lists
            d_link, d_motor = self.disturbance.torque_lists(
                time_s, link_inertia, motor_inertia, self.disturbance_scale
            )
        elif self.disturbance is not None:
            link_inertia, motor_inertia = self.disturbance_inertia
            d_link, d_motor = self.disturbance.torques(self.time, link_inertia, motor_inertia)
            d_link = (d_link * self.disturbance_scale).tolist()
            d_motor = (d_motor * self.disturbance_scale).tolist()
        self.record.append(
            [self.cycle, self.time, now]
            + self._values[: 4 * n]
            + self._command_for_cycle
            + torques
            + [float(u.saturated) for u in self.units]
            + [float(u.state) for u in self.units]
            + (d_link if d_link is not None else [0.0] * n)
            + (d_motor if d_motor is not None else [0.0] * n)
        )
        try:
            self.plant.step(self.dt, torques, d_link, d_motor)
        except PlantStepError as exc:
            for unit in self.units:
                unit.trip(self.time, FaultCode.FMU_ERROR)
            self.fault = str(exc)
            raise
        self.cycle += 1
        self.time = self.plant.time
        self._values = self.plant.output_values()
        if not all(map(math.isfinite, self._values[: 4 * n])):
            self.fault = f"plant state became non-finite at t={self.time:.6f} s"
            raise PlantStepError(self.fault)
        if lockstep:
            self._have_command = [False] * n
            self._command_for_cycle = [math.nan] * n
        else:
            # Zero-order hold: the last valid command stays in force, so is logged again.
            self._have_command = [False] * n

    @property
    def watchdog_trips(self) -> int:
        return sum(u.watchdog_trips for u in self.units)

    def summary(self) -> dict[str, Any]:
        return {
            "cycles": self.cycle,
            "sim_time_s": self.time,
            "watchdog_trips": self.watchdog_trips,
            "watchdog_trip_times_s": [t for u in self.units for t in u.watchdog_trip_times_s],
            "commands_rejected": sum(u.rx_invalid for u in self.units),
            "commands_applied": sum(u.rx_ok for u in self.units),
            "final_state": [u.state.name for u in self.units],
            "fault_code": [u.fault_code.name for u in self.units],
            "decode_errors": dict(self.stats.errors),
            "fault": self.fault,
        }


class ControllerSide:
    """The controller behind the drive protocol: knows nothing of the FMU."""

    def __init__(
        self,
        controller: Controller,
        codec: DriveCodec,
        node_ids: list[int],
        dt: float,
        torque_limit_nm: float,
        record_theta: bool = False,
    ) -> None:
        self.controller = controller
        self.codec = codec
        self.node_ids = list(node_ids)
        self.n = len(node_ids)
        self.dt = dt
        self.torque_limit_nm = torque_limit_nm
        self._index = {node: i for i, node in enumerate(node_ids)}
        self.stats = SideStats()
        self.acknowledged: dict[int, float] = {}
        self.drive_state: dict[int, DriveState] = {}
        self.drive_fault: dict[int, FaultCode] = {}
        n = self.n
        # Plain lists, not numpy: per-element writes and reads of a few joints are the hot path.
        self._q = [math.nan] * n
        self._qd = [math.nan] * n
        self._qm = [math.nan] * n
        self._qmd = [math.nan] * n
        self._link_counter = [-1] * n
        self._motor_counter = [-1] * n
        self._feedback_at = [0.0] * n
        self._link_rx = [E2EReceiver(f"FeedbackLink_N{node}") for node in node_ids]
        self._motor_rx = [E2EReceiver(f"FeedbackMotor_N{node}") for node in node_ids]
        self.last_sync_cycle: int | None = None
        self._pending_cycle: int | None = None
        self.stale_cycles = 0
        self.clipped_commands = 0
        self.feedback_age_us: list[float] = []
        self.cycles_done = 0
        self.last_cycle: int | None = None
        self.record_theta = record_theta
        self.theta1: list[np.ndarray] = []
        self.theta2: list[np.ndarray] = []
        self.record = ColumnRecorder(
            ["k", "t", "wall_s", "feedback_age_max_us"]
            + joint_columns("q_d", n)
            + joint_columns("e", n)
            + joint_columns("lambda1", n)
            + joint_columns("v1", n)
            + joint_columns("theta1_norm", n)
            + joint_columns("theta2_norm", n)
            + joint_columns("u", n),
            capacity=4096,
        )

    def startup_frames(self) -> list[Frame]:
        """Configure every drive's torque limit; the drives start cycling once all have answered."""
        frames = []
        for node in self.node_ids:
            frames += _to_frames(
                [self.codec.encode_torque_limit_config(TorqueLimitConfig(node, self.torque_limit_nm, 0))],
                False,
            )
            self.stats.streams["config"].sent += 1
        return frames

    @property
    def configured(self) -> bool:
        return len(self.acknowledged) == self.n

    def on_frame(self, frame: Frame, now: float = 0.0) -> list[Frame]:
        try:
            message = self.codec.decode(frame.arbitration_id, frame.data)
        except FrameError as exc:
            self.stats.count_corrupted(frame.arbitration_id, exc)
            return []
        if isinstance(message, _FEEDBACK_TYPES):
            self._on_feedback(message, now)
            if self._pending_cycle is not None:
                return self._serve_pending(now)
        elif isinstance(message, Sync):
            return self._on_sync(message, now)
        elif isinstance(message, DriveStatus):
            if message.node_id in self._index:
                self.stats.streams["status"].received += 1
                self.drive_state[message.node_id] = message.state
                self.drive_fault[message.node_id] = message.fault_code
        elif isinstance(message, TorqueLimitAck):
            if message.node_id in self._index:
                self.stats.streams["config"].received += 1
                self.acknowledged[message.node_id] = message.torque_limit_nm
        return []

    def _on_feedback(self, message: Any, now: float) -> None:
        index = self._index.get(message.node_id)
        if index is None:
            return
        stats = self.stats.streams["feedback"]
        stats.received += 1
        if isinstance(message, _LINK_TYPES):
            check = self._link_rx[index].check(message.counter)
            stats.lost += check.lost
            if check.usable:
                self._q[index] = message.q_rad
                self._qd[index] = message.qd_rad_s
                self._link_counter[index] = message.counter
                self._feedback_at[index] = now
        if isinstance(message, _MOTOR_TYPES):
            check = self._motor_rx[index].check(message.counter)
            stats.lost += check.lost
            if check.usable:
                self._qm[index] = message.qm_rad
                self._qmd[index] = message.qmd_rad_s
                self._motor_counter[index] = message.counter

    def _on_sync(self, message: Sync, now: float) -> list[Frame]:
        stats = self.stats.streams["sync"]
        stats.received += 1
        # Sync carries k modulo 256 (CANopen-style counter byte): unwrap against the last cycle seen.
        wrapped = message.cycle % 256
        if self.last_sync_cycle is None:
            k = message.cycle
        else:
            delta = (wrapped - self.last_sync_cycle) % 256
            if delta == 0:
                return []  # a repeated Sync: already answered
            stats.lost += delta - 1
            k = self.last_sync_cycle + delta
        self.last_sync_cycle = k
        if self._pending_cycle is not None:
            # The previous cycle's feedback never completed before this Sync: that cycle goes
            # unanswered (the drive holds its last command) and is counted.
            self.stale_cycles += 1
        self._pending_cycle = k
        return self._serve_pending(now)

    def _feedback_complete(self, k: int) -> bool:
        expected = counter_for_cycle(k)
        n = self.n
        return self._link_counter.count(expected) == n and self._motor_counter.count(expected) == n

    def _serve_pending(self, now: float) -> list[Frame]:
        """Answer the pending cycle once both its Sync and all its feedback are in (any order)."""
        k = self._pending_cycle
        if k is None or not self._feedback_complete(k):
            return []
        self._pending_cycle = None
        if now:
            age = max([now - at for at in self._feedback_at]) * 1e6
            self.feedback_age_us.append(age)
        else:
            age = 0.0
        measurement = Measurement(q=self._q[:], qd=self._qd[:], qm=self._qm[:], qmd=self._qmd[:])
        torques = self._compute_values(k, measurement, now, age)
        counter = counter_for_cycle(k)
        encode = self.codec.encode_torque_command
        frames = _to_frames(
            [encode(TorqueCommand(node, torques[i], True, counter)) for i, node in enumerate(self.node_ids)],
            False,
        )
        self.stats.streams["command"].sent += self.n
        return frames

    def compute(
        self, k: int, measurement: Measurement, now: float = 0.0, feedback_age_us: float = 0.0
    ) -> np.ndarray:
        """Torque for cycle k (N·m), clipped to the wire range; records the controller's row."""
        return np.array(self._compute_values(k, measurement, now, feedback_age_us))

    def _compute_values(
        self, k: int, measurement: Measurement, now: float = 0.0, feedback_age_us: float = 0.0
    ) -> list[float]:
        """:meth:`compute` as a list of floats (the per-cycle path: no numpy for a few joints)."""
        t = k * self.dt
        u = self.controller.step(t, measurement, self.dt)
        u = u.tolist() if isinstance(u, np.ndarray) else [float(value) for value in u]
        if not all(map(math.isfinite, u)):
            raise FloatingPointError(f"controller produced a non-finite torque {u} at t={t:.6f} s")
        high, low = WIRE_TORQUE_MAX_NM, -WIRE_TORQUE_MAX_NM
        clipped = [high if value > high else (low if value < low else value) for value in u]
        if clipped != u:
            self.clipped_commands += sum(1 for a, b in zip(clipped, u, strict=True) if a != b)
        self.record.append([k, t, now, feedback_age_us, *self.controller.log_values(), *clipped])
        if self.record_theta:
            diag = self.controller.diagnostics
            self.theta1.append(diag.theta1.copy())
            self.theta2.append(diag.theta2.copy())
        self.cycles_done += 1
        self.last_cycle = k
        return clipped

    def summary(self) -> dict[str, Any]:
        return {
            "cycles": self.cycles_done,
            "stale_feedback_cycles": self.stale_cycles,
            "clipped_commands": self.clipped_commands,
            "decode_errors": dict(self.stats.errors),
            "drive_state": {str(k): v.name for k, v in self.drive_state.items()},
            "drive_fault": {str(k): v.name for k, v in self.drive_fault.items()},
        }
