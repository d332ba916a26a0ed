"""The controller end of one control cycle, free of transports and clocks.

:class:`ControllerSide` decodes feedback, and once it holds Sync k *and* all feedback of cycle k
(Zenoh does not keep order across keys, CAN does) computes the torque for cycle k and encodes one
command per joint with alive counter ``k mod 15``. It knows nothing of the FMU: the only plant fact
it needs is each joint's gear ratio, for the wire's link-referred motor values.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from bridge.cycle.drive_side import to_frames
from bridge.cycle.stats import BOOKKEEPING, CODEC, PHYSICS, RECORDING, CycleBudget, SideStats
from bridge.protocol import (
    SYNC_MODULUS,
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
    Sync,
    SyncReceiver,
    TorqueLimitAck,
    TorqueLimitConfig,
    counter_for_cycle,
    layout,
)
from bridge.results.metrics import SampleHistogram
from bridge.results.records import ColumnRecorder, joint_columns
from bridge.transport import Frame
from bridge.transport.frame import trusted_frame
from controller import Controller, Measurement

#: Commands are clipped to what the wire can carry (TorqueCommand.Torque range); the drive then
#: applies its own, smaller, limit and reports saturation. Clipping is counted.
WIRE_TORQUE_MAX_NM = 524.286

_SYNC_ID = layout.SYNC.arbitration_id(0)
#: isinstance tuples built once (``A | B`` in a hot isinstance call builds a union object per call).
_FEEDBACK_TYPES = (FeedbackLink, FeedbackMotor, Feedback)
_LINK_TYPES = (FeedbackLink, Feedback)
_MOTOR_TYPES = (FeedbackMotor, Feedback)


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
        reset_faults: bool = False,
    ) -> None:
        self.controller = controller
        self.reset_faults = reset_faults
        self._acknowledged_fault: set[int] = set()
        self.fault_resets = 0
        self.reconfigurations = 0  # drives configured again after they reported a reboot
        self.ever_configured = False  # every drive acknowledged once (start-up is over)
        self.codec = codec
        self.node_ids = list(node_ids)
        self.n = len(node_ids)
        self.dt = dt
        self.torque_limit_nm = torque_limit_nm
        self._index = {node: i for i, node in enumerate(node_ids)}
        self.stats = SideStats()
        self.budget = CycleBudget()  # where the cycle time goes (measurement only)
        self.acknowledged: dict[int, float] = {}
        self.drive_state: dict[int, DriveState] = {}
        self.drive_fault: dict[int, FaultCode] = {}
        self.drive_counters: dict[int, DriveCounters] = {}  # the latest reception counts per drive
        n = self.n
        # Plain lists, not numpy: per-element writes and reads of a few joints are the hot path.
        self._q = [math.nan] * n
        self._qd = [math.nan] * n
        self._qm = [math.nan] * n
        self._qmd = [math.nan] * n
        self._link_counter = [-1] * n
        self._motor_counter = [-1] * n
        self._feedback_at = [0.0] * n
        self._frames_per_feedback = 2 if codec.feedback_layout == "split" else 1
        self._link_rx = [E2EReceiver(f"FeedbackLink_N{node}") for node in node_ids]
        self._motor_rx = [E2EReceiver(f"FeedbackMotor_N{node}") for node in node_ids]
        self._sync_rx = SyncReceiver(SYNC_MODULUS)
        # The per-frame path of a feedback frame that carries both halves (compact, fd layouts) and
        # arrives in sequence: arbitration id -> (joint, decode, r); see _take_feedback.
        self._fast_feedback: dict[int, tuple[int, Any, float]] = {}
        # ... and of each joint's command: (arbitration id, pack, seed), or None (encode_*_values).
        self._fast_commands = [
            None if packer is None else (command_id, *packer)
            for command_id, packer in (
                (command_id, codec.compiled_packer(command_id))
                for command_id in (layout.TORQUE_COMMAND.arbitration_id(node) for node in node_ids)
            )
        ]
        for index, node in enumerate(node_ids):
            arbitration_id = codec.feedback_frame_id(node)
            unpacker = None if arbitration_id is None else codec.compiled_unpacker(arbitration_id)
            if unpacker is not None:
                self._fast_feedback[arbitration_id] = (index, *unpacker)
        self._pending_cycle: int | None = None
        self.stale_cycles = 0
        self.clipped_commands = 0
        self.feedback_age_us = SampleHistogram()  # bounded: a buffer folded into a histogram
        self.cycles_done = 0
        self.last_cycle: int | None = None
        self.last_measurement: Measurement | None = None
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
            frames += to_frames(
                [self.codec.encode_torque_limit_config(TorqueLimitConfig(node, self.torque_limit_nm, 0))],
            )
            self.stats.streams["config"].sent += 1
        return frames

    @property
    def last_sync_cycle(self) -> int | None:
        """The latest cycle a Sync announced (unwrapped)."""
        return self._sync_rx.last_cycle

    @property
    def configured(self) -> bool:
        return len(self.acknowledged) == self.n

    def on_frame(self, frame: Frame, now: float = 0.0) -> list[Frame]:
        budget = self.budget
        fast = self._fast_feedback.get(frame.arbitration_id)
        if fast is not None and self._take_feedback(fast, frame.data, now):
            budget.lap(BOOKKEEPING)
            return self._serve_pending(now) if self._pending_cycle is not None else []
        if frame.arbitration_id == _SYNC_ID and len(frame.data) == layout.SYNC.dlc:
            budget.lap(CODEC)  # Sync is its one byte (decode would build Sync(data[0]))
            commands = self._on_sync_counter(frame.data[0], now)
            budget.lap(BOOKKEEPING)
            return commands
        try:
            message = self.codec.decode(frame.arbitration_id, frame.data)
        except FrameError as exc:
            self.stats.count_corrupted(frame.arbitration_id, exc)
            budget.lap(CODEC)
            return []
        budget.lap(CODEC)
        if isinstance(message, _FEEDBACK_TYPES):
            self._on_feedback(message, now)
            budget.lap(BOOKKEEPING)
            if self._pending_cycle is not None:
                return self._serve_pending(now)
        elif isinstance(message, Sync):
            commands = self._on_sync(message, now)
            budget.lap(BOOKKEEPING)
            return commands
        elif isinstance(message, DriveStatus):
            if message.node_id in self._index:
                self.stats.streams["status"].received += 1
                self.drive_state[message.node_id] = message.state
                self.drive_fault[message.node_id] = message.fault_code
                if message.state is DriveState.FAULT:
                    # Still (or again) faulted: acknowledge once more (a late command's is never applied).
                    self._acknowledged_fault.discard(message.node_id)
                elif message.state is DriveState.NOT_CONFIGURED:
                    # The drive rebooted: configure it again, as at start-up (a CANopen master does
                    # the same on a node's boot-up); until its ack it refuses every command.
                    self.acknowledged.pop(message.node_id, None)
                    self.reconfigurations += 1
                    self.stats.streams["config"].sent += 1
                    config = TorqueLimitConfig(message.node_id, self.torque_limit_nm, 0)
                    return to_frames([self.codec.encode_torque_limit_config(config)])
        elif isinstance(message, DriveCounters):
            if message.node_id in self._index:
                self.stats.streams["status"].received += 1
                self.drive_counters[message.node_id] = message
        elif isinstance(message, TorqueLimitAck):
            if message.node_id in self._index:
                self.stats.streams["config"].received += 1
                self.acknowledged[message.node_id] = message.torque_limit_nm
                if len(self.acknowledged) == self.n:
                    self.ever_configured = True
        return []

    def _take_feedback(self, fast: tuple[int, Any, float], data: bytes, now: float) -> bool:
        """The per-frame path (compiled decode, no message object): a feedback frame of both halves
        whose counter follows the last of each half. True: taken, exactly as decode + _on_feedback
        take it; False: nothing changed (anything else: the general path decides)."""
        index, decode, ratio = fast
        checked = decode(data)
        if checked is None:
            return False
        counter, values = checked
        link_rx, motor_rx = self._link_rx[index], self._motor_rx[index]
        # Both halves must follow on: the link half is counted first, as in _on_feedback.
        if motor_rx.last_counter != link_rx.last_counter or not link_rx.take_next(counter):
            return False
        if not motor_rx.take_next(counter):  # (cannot fail after the link half: same counter, no gap)
            raise AssertionError("feedback halves out of step")
        self.stats.streams["feedback"].received += 1
        self._q[index] = values[0]
        self._qd[index] = values[1]
        self._link_counter[index] = counter
        self._feedback_at[index] = now
        self._qm[index] = values[2] / ratio
        self._qmd[index] = values[3] / ratio
        self._motor_counter[index] = counter
        self.budget.lap(CODEC)
        return True

    def _on_feedback(self, message: Any, now: float) -> None:
        index = self._index.get(message.node_id)
        if index is None:
            return
        stats = self.stats.streams["feedback"]
        stats.received += 1
        if isinstance(message, _LINK_TYPES):
            check = self._link_rx[index].check(message.counter)
            stats.lost += check.lost
            if check.status is E2EStatus.REPEATED:
                stats.duplicated += 1
            elif check.status is E2EStatus.REORDERED:
                stats.lost -= 1  # a gap counted it lost: it was overtaken instead (never used)
                stats.reordered += 1
            if check.usable:
                self._q[index] = message.q_rad
                self._qd[index] = message.qd_rad_s
                self._link_counter[index] = message.counter
                self._feedback_at[index] = now
        if isinstance(message, _MOTOR_TYPES):
            check = self._motor_rx[index].check(message.counter)
            if isinstance(message, FeedbackMotor):  # one frame of both halves counts with its link half
                stats.lost += check.lost
                if check.status is E2EStatus.REPEATED:
                    stats.duplicated += 1
                elif check.status is E2EStatus.REORDERED:
                    stats.lost -= 1
                    stats.reordered += 1
            if check.usable:
                self._qm[index] = message.qm_rad
                self._qmd[index] = message.qmd_rad_s
                self._motor_counter[index] = message.counter

    def _on_sync(self, message: Sync, now: float) -> list[Frame]:
        return self._on_sync_counter(message.cycle % SYNC_MODULUS, now)

    def _on_sync_counter(self, wrapped: int, now: float) -> list[Frame]:
        stats = self.stats.streams["sync"]
        stats.received += 1
        # Sync carries k modulo SYNC_MODULUS (CiA 301-style counter byte): unwrapped against the last.
        cycle = self._sync_rx.take_next(wrapped)
        if cycle is not None:  # the next one (the per-cycle path): what check() calls OK
            if self._pending_cycle is not None:
                self.stale_cycles += 1
            self._pending_cycle = cycle
            return self._serve_pending(now)
        check = self._sync_rx.check(wrapped)
        status = check.status
        if status is E2EStatus.REPEATED:
            stats.duplicated += 1
            return []  # a repeated Sync: already answered
        stats.lost += check.lost
        if status is E2EStatus.REORDERED:
            stats.lost -= 1  # a gap counted it lost: it was overtaken instead
            stats.reordered += 1
            return []  # overtaken by a later Sync: its cycle was given up when that one came
        if self._pending_cycle is not None:
            # The previous cycle's feedback never completed before this Sync: that cycle goes
            # unanswered (the drive holds its last command) and is counted.
            self.stale_cycles += 1
        self._pending_cycle = check.cycle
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
            # The oldest feedback's age: max(now - at) is now - min(at) exactly (rounding is monotone).
            age = (now - min(self._feedback_at)) * 1e6
            self.feedback_age_us.append(age)
        else:
            age = 0.0
        measurement = Measurement.of(self._q[:], self._qd[:], self._qm[:], self._qmd[:])
        torques = self._compute_values(k, measurement, now, age)
        counter = counter_for_cycle(k)
        frames = []
        reset_faults = self.reset_faults
        for i, node in enumerate(self.node_ids):
            torque, enable = torques[i], self._enable(node) if reset_faults else True
            fast = self._fast_commands[i]  # (the torque is finite and clipped to the wire's range)
            data = None if fast is None else fast[1](counter, fast[2], (int(enable), torque))
            if data is not None:
                frames.append(trusted_frame(fast[0], data))
            else:
                frames += to_frames([self.codec.encode_torque_command_values(node, torque, enable, counter)])
        self.stats.streams["command"].sent += self.n
        self.budget.lap(CODEC)
        return frames

    def _enable(self, node: int) -> bool:
        """The command's enable bit: 1, but with ``reset_faults`` one 0 (the acknowledge a latched
        fault needs, docs/protocol.md) for each fault a drive's status reports."""
        if not self.reset_faults:
            return True
        state = self.drive_state.get(node)
        if state is DriveState.FAULT and node not in self._acknowledged_fault:
            self._acknowledged_fault.add(node)
            self.fault_resets += 1
            return False
        if state is not DriveState.FAULT:
            self._acknowledged_fault.discard(node)
        return True

    def answer_hand_over(self, k: int, feedback: list[float]) -> list[float]:
        """In-process hand-over, no frames: Sync k with the decoded feedback of every joint (q, qd,
        qm, qmd, n each); returns the commanded torques (clipped to the wire's range, as encoded).

        The accounting is that of the frames a wire would carry; the counters and E2E checks of a
        wire have nothing to check (nothing can be lost or repeated in one loop).
        """
        n = self.n
        self.stats.streams["feedback"].received += len(self._link_rx) * self._frames_per_feedback
        self.stats.streams["sync"].received += 1
        self._sync_rx.last_cycle = k
        # Fresh slices, never written to afterwards: the latest feedback and the measurement at once.
        q, qd, qm, qmd = feedback[0:n], feedback[n : 2 * n], feedback[2 * n : 3 * n], feedback[3 * n :]
        self._q, self._qd, self._qm, self._qmd = q, qd, qm, qmd
        torques = self._compute_values(k, Measurement.of(q, qd, qm, qmd), 0.0, 0.0)
        self.stats.streams["command"].sent += n
        return torques

    def compute(
        self, k: int, measurement: Measurement, now: float = 0.0, feedback_age_us: float = 0.0
    ) -> np.ndarray:
        """Torque for cycle k (N·m), clipped to the wire range; records the controller's row."""
        return np.array(self._compute_values(k, measurement, now, feedback_age_us))

    def _compute_values(
        self, k: int, measurement: Measurement, now: float = 0.0, feedback_age_us: float = 0.0
    ) -> list[float]:
        """:meth:`compute` as a list of floats (the per-cycle path: no numpy for a few joints)."""
        budget = self.budget
        budget.lap(BOOKKEEPING)
        t = k * self.dt
        self.last_measurement = measurement  # what this cycle was given (fjr replay's table)
        u = self.controller.step_values(t, measurement, self.dt)
        budget.lap(PHYSICS)
        high, low = WIRE_TORQUE_MAX_NM, -WIRE_TORQUE_MAX_NM
        for value in u:
            if not low <= value <= high:  # (NaN too) the rare case: checked and clipped below
                break
        else:
            value = None  # every torque finite and within the wire's range: sent as it is
        if value is None:
            clipped = u[:]  # (a copy: the controller may hold on to its list)
        else:
            if not all(map(math.isfinite, u)):
                raise FloatingPointError(f"controller produced a non-finite torque {u} at t={t:.6f} s")
            clipped = [high if value > high else (low if value < low else value) for value in u]
            self.clipped_commands += sum(1 for a, b in zip(clipped, u, strict=True) if a != b)
        budget.lap(BOOKKEEPING)
        self.record.append([k, t, now, feedback_age_us, *self.controller.log_values(), *clipped])
        budget.lap(RECORDING)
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
            # "native" (the compiled step, controller/_native.c) or "python": equal bit for bit
            "controller_implementation": self.controller.implementation,
            "codec_implementation": self.codec.implementation,
            "stale_feedback_cycles": self.stale_cycles,
            "clipped_commands": self.clipped_commands,
            "fault_resets": self.fault_resets,
            "reconfigurations": self.reconfigurations,
            "decode_errors": dict(self.stats.errors),
            "drive_state": {str(k): v.name for k, v in self.drive_state.items()},
            "drive_fault": {str(k): v.name for k, v in self.drive_fault.items()},
            "drive_counters": {
                str(k): {"rx_ok": v.rx_ok_count, "rx_error": v.rx_error_count, "rx_lost": v.rx_lost_count}
                for k, v in self.drive_counters.items()
            },
        }
