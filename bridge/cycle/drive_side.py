"""The plant end of one control cycle, free of transports and clocks.

:class:`DriveSide` is the FMU behind one emulated drive per joint. It owns simulation time. Per
cycle k it encodes feedback (and every ``status_divider``-th cycle a status) plus a Sync carrying k,
takes the torque commands that come back, and steps the FMU. Its parts each do one job:

* :class:`~bridge.cycle.drive_unit.DriveUnit` per joint: torque limit, watchdog, state machine;
* :class:`CommandSlots`: which joint has its command for this cycle, and what was commanded;
* :class:`DisturbanceTorques`: the scenario's disturbance as the FMU's torque inputs;
* :class:`DriveRecorder`: one row per cycle (plant.csv);
* :class:`DriveHealth`: when a drive was torque-off after it first came up (the run's verdict);
* :class:`~bridge.cycle.stats.SideStats`: frame accounting; the plant adaptor steps the FMU.

A drive that measures a value its feedback frame cannot carry trips (safe torque off) and reports
it in its profile's own frame, instead of sending a wrong value: :class:`DriveTripError`, found on
the encoder's exception path (nothing is checked per value in the per-cycle path); the run ends
there with a drive fault (exit 7).

Hosts (bridge.hosts) move the frames over a transport, in lockstep or paced by the wall clock; the
in-process loop (bridge.cycle.loop) hands them over directly. Because every run goes through these
same objects, a lockstep run over any transport reproduces the in-process loop bit for bit.
Wall-clock times are passed in by the host (``now`` arguments, seconds on :func:`time.monotonic`);
only statistics use them, never the simulation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from bridge.cycle.drive_unit import DriveUnit
from bridge.cycle.faults import ControllerView, fjr_stream_and_node
from bridge.cycle.plant import FmuPlant, PlantStepError
from bridge.cycle.stats import BOOKKEEPING, CODEC, PHYSICS, RECORDING, CycleBudget, SideStats
from bridge.protocol import (
    COUNTER_MODULUS,
    SYNC_MODULUS,
    DriveCodec,
    DriveCounters,
    DriveState,
    DriveStatus,
    E2EReceiver,
    E2EStatus,
    FaultCode,
    FrameError,
    LimitResult,
    RangeViolation,
    Sync,
    TorqueCommand,
    TorqueLimitAck,
    TorqueLimitConfig,
    WireValues,
    counter_for_cycle,
    layout,
)
from bridge.results.records import ColumnRecorder, joint_columns
from bridge.transport import Frame
from bridge.transport.frame import trusted_frame
from controller import Measurement

#: Read per cycle: an enum member off its class costs ~90 ns on Python 3.11, a global ~10 ns.
_ENABLED, _NOT_CONFIGURED = DriveState.ENABLED, DriveState.NOT_CONFIGURED
#: DriveCounters every this many cycles (the bus-load figure assumes the same).
COUNTERS_DIVIDER = 100
#: Widths of the DriveCounters fields (DBC): the counts are sent modulo these.
RX_OK_MODULUS = 1 << 24
RX_INVALID_MODULUS = 1 << 12
LOST_MODULUS = 1 << 12


def _number(value: float, other: float) -> str:
    """``value`` with as few digits as tell it from ``other`` (at least 4); a count in full."""
    if float(value).is_integer() and abs(value) < 1e15:
        return str(int(value))
    for digits in range(4, 17):
        text = f"{value:.{digits}g}"
        if text != f"{other:.{digits}g}":
            return text
    return repr(value)


@dataclass(frozen=True)
class DriveTrip:
    """One drive that tripped on a measured value: it went to safe torque off and said why.

    ``value`` beyond ``bound`` (both in ``unit``), ``beyond`` says what the bound is ("the feedback
    frame carries", or a drive's own limit), ``where`` the signal or object and its type, ``fault``
    the profile's own report of it (a DriveStatus FaultCode, an ODrive axis error, a CiA 402 EMCY)
    and ``wire`` the frames that carry that report (candump ``ID#DATA``).
    """

    node: int
    joint: int  # 1-based
    cycle: int
    time_s: float
    quantity: str  # "motor velocity"
    value: float
    bound: float
    unit: str
    where: str
    beyond: str
    fault: str
    wire: tuple[str, ...]

    def line(self) -> str:
        return (
            f"joint {self.joint} {self.quantity} {_number(self.value, self.bound)} {self.unit} beyond "
            f"the {_number(self.bound, self.value)} {self.unit} {self.beyond} ({self.where}): node "
            f"{self.node} tripped to safe torque off at t={self.time_s:.6g} s, {self.fault}"
        )

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "wire": list(self.wire), "reason": self.line()}


class DriveTripError(FrameError):
    """Drives tripped on measured values their frames cannot carry (or their limits do not allow):
    the run ends as a drive fault (exit 7), never as a plant error, for the plant did not fail.

    ``trips``: one :class:`DriveTrip` per drive; ``frames``: what the drives send now, their fault
    reports (the host sends them, then ends). A FrameError still, so that whatever reads a value
    the wire refused as a divergence (``fjr compare``) reads this one so too.
    """

    def __init__(self, trips: list[DriveTrip], frames: list[Frame]) -> None:
        more = ""
        if len(trips) > 1:
            more = f" (and {len(trips) - 1} more drive(s): drive.json over_range_faults)"
        super().__init__(trips[0].line() + more)
        self.trips = trips
        self.frames = frames


def candump(frame: Frame) -> str:
    """``ID#DATA`` as candump and cansend write a frame (``##`` and a flags nibble for CAN FD)."""
    data = bytes(frame.data).hex().upper()
    if frame.is_fd:
        return f"{frame.arbitration_id:03X}##1{data}"  # flags: BRS
    return f"{frame.arbitration_id:03X}#{data}"


def to_frames(codec_frames: list[tuple[int, bytes]], fd: bool = False) -> list[Frame]:
    """Frames from the codec's (id, data) pairs; ``fd`` marks data longer than 8 bytes as CAN FD."""
    # The codec's ids and DLCs are valid by construction: skip Frame's checks (hot path).
    return [trusted_frame(frame_id, data, fd and len(data) > 8) for frame_id, data in codec_frames]


def make_codec(node_ids: Sequence[int], gear_ratios: Sequence[float], feedback_layout: str) -> DriveCodec:
    return DriveCodec(
        gear_ratio=dict(zip(node_ids, gear_ratios, strict=True)), feedback_layout=feedback_layout
    )


@dataclass(frozen=True)
class DriveConfig:
    """How the emulated drives behave (the scenario's ``[drive]`` table and the control period)."""

    node_ids: tuple[int, ...]
    step_s: float
    torque_limit_nm: float
    watchdog_ms: float
    status_divider: int
    fd: bool = False
    #: Realtime: a command answering a cycle older than this many cycles is stale and never applied
    #: (a replayed or long-delayed frame); 0 accepts only the current cycle's command.
    command_max_age_cycles: int = 7


class DisturbanceTorques:
    """The scenario's disturbance signal as torque inputs of the FMU: τ = inertia · d(t) · scale."""

    def __init__(
        self, signal: Any, link_inertia: np.ndarray, motor_inertia: np.ndarray, scale: float = 1.0
    ) -> None:
        self.signal = signal
        self.link_inertia = np.asarray(link_inertia, dtype=float)
        self.motor_inertia = np.asarray(motor_inertia, dtype=float)
        self.scale = scale
        # Per-joint (1-D) inertias take the list path of the signal (same products, no numpy).
        self._lists: tuple[list[float], list[float]] | None = None
        if hasattr(signal, "torque_lists") and self.link_inertia.shape == self.motor_inertia.shape:
            if self.link_inertia.ndim == 1:
                self._lists = (self.link_inertia.tolist(), self.motor_inertia.tolist())

    def at(self, time_s: float) -> tuple[list[float], list[float]]:
        """Link-side and motor-side disturbance torques (N·m per joint) over the step from ``time_s``."""
        if self._lists is not None:
            return self.signal.torque_lists(time_s, self._lists[0], self._lists[1], self.scale)
        d_link, d_motor = self.signal.torques(time_s, self.link_inertia, self.motor_inertia)
        return (d_link * self.scale).tolist(), (d_motor * self.scale).tolist()


class ArrivalRecord:
    """How many commands answering each cycle arrived, for one joint (applied, late or stale;
    saturating at 255): the run's accounting reconciles it with what the controller sent.

    A byte a cycle for the recent cycles only: once ``chunk`` cycles are older than the newest one
    by another ``chunk`` (long settled: a command is never more than 14 cycles late, the 4-bit alive
    counter could not place it), they are folded into the [first, last] ranges of cycles for which
    none arrived and the latest cycle one did. So a run of days keeps about two chunks and its gaps,
    not a byte a cycle (~170 MB a day at 1 kHz with two joints).
    """

    chunk = 1 << 16

    def __init__(self) -> None:
        self.counts = bytearray(1024)  # cycles offset .. offset + len - 1
        self.offset = 0
        self._missing: list[list[int]] = []  # of the folded cycles (< offset)
        self._last_folded = -1

    def mark(self, cycle: int) -> None:
        pos = cycle - self.offset
        if pos < 0:
            return  # older than the record (impossible: see above); it would change nothing now
        while pos >= 2 * self.chunk:  # the oldest chunk is long settled: fold it
            self._fold_chunk()
            pos = cycle - self.offset
        counts = self.counts
        if pos >= len(counts):
            counts.extend(bytes(max(len(counts), pos + 1 - len(counts))))
        if counts[pos] < 255:
            counts[pos] += 1

    def _fold_chunk(self) -> None:
        chunk, counts = self.chunk, self.counts
        if len(counts) < chunk:
            counts.extend(bytes(chunk - len(counts)))  # cycles never reached by a command
        flags = np.frombuffer(bytes(counts[:chunk]), dtype=np.uint8)
        arrived = np.flatnonzero(flags)
        if arrived.size:
            self._last_folded = self.offset + int(arrived[-1])
        self._missing = _join_ranges(self._missing, _zero_ranges(flags, self.offset))
        del counts[:chunk]
        self.offset += chunk

    def last_arrival(self) -> int:
        """The latest cycle a command arrived for (-1: none ever did)."""
        nonzero = np.flatnonzero(np.frombuffer(self.counts, dtype=np.uint8))
        return self.offset + int(nonzero[-1]) if len(nonzero) else self._last_folded

    def missing_ranges(self, cycles: int) -> list[list[int]]:
        """Cycles 0..cycles-1 for which no command arrived, as [first, last] ranges."""
        folded = [list(r) for r in self._missing if r[0] < cycles]
        if folded and folded[-1][1] >= cycles:
            folded[-1][1] = cycles - 1
        recent = max(0, cycles - self.offset)
        flags = np.zeros(recent, dtype=np.uint8)
        known = min(recent, len(self.counts))
        flags[:known] = np.frombuffer(self.counts, dtype=np.uint8, count=known)
        return _join_ranges(folded, _zero_ranges(flags, self.offset))


def _zero_ranges(flags: np.ndarray, first: int) -> list[list[int]]:
    """[first, last] ranges (cycle numbers from ``first``) where ``flags`` is 0."""
    missing = np.flatnonzero(flags == 0)
    if len(missing) == 0:
        return []
    breaks = np.flatnonzero(np.diff(missing) > 1)
    starts = np.concatenate(([missing[0]], missing[breaks + 1])) + first
    ends = np.concatenate((missing[breaks], [missing[-1]])) + first
    return [[int(a), int(b)] for a, b in zip(starts, ends, strict=True)]


def _join_ranges(earlier: list[list[int]], later: list[list[int]]) -> list[list[int]]:
    """Two sorted range lists, the second after the first; a range that crosses the seam is one."""
    if earlier and later and later[0][0] == earlier[-1][1] + 1:
        return [*earlier[:-1], [earlier[-1][0], later[0][1]], *later[1:]]
    return [*earlier, *later]


class CommandSlots:
    """The commands of the current cycle: which joint has one, what it asked for, when one last came.

    Both ways a command arrives — decoded from the wire, or handed over in process without a wire —
    go through :meth:`accept`, so the bookkeeping is written once.
    """

    def __init__(self, units: list[DriveUnit]) -> None:
        self.units = units
        n = len(units)
        self.have = [False] * n
        self.torque_nm = [math.nan] * n
        self.last_valid_cycle = -1
        # Per joint: how many commands answering each cycle arrived, in bounded memory. The cycle
        # comes from the 4-bit alive counter, so a command more than 14 cycles late is put on the
        # wrong cycle.
        self.arrived = [ArrivalRecord() for _ in range(n)]

    def mark_arrival(self, index: int, cycle: int) -> None:
        if cycle >= 0:
            self.arrived[index].mark(cycle)

    def last_arrival(self, index: int) -> int:
        """The latest cycle a command of joint ``index`` arrived for (-1: none ever did)."""
        return self.arrived[index].last_arrival()

    def missing_ranges(self, index: int, cycles: int) -> list[list[int]]:
        """Cycles 0..cycles-1 for which no command of joint ``index`` arrived, as [first, last] ranges."""
        return self.arrived[index].missing_ranges(cycles)

    def accept(self, index: int, torque_nm: float, enable: bool, cycle: int, time_s: float) -> None:
        self.units[index].accept_command(time_s, torque_nm, enable)
        self.have[index] = True
        self.torque_nm[index] = torque_nm
        self.last_valid_cycle = cycle

    def accept_all(self, torques_nm: Sequence[float], cycle: int, time_s: float) -> None:
        """:meth:`mark_arrival` and :meth:`accept` (enable = 1) of every joint's command for ``cycle``
        at once: the in-process hand-over's per-cycle path, one loop instead of two calls a joint."""
        have, torque = self.have, self.torque_nm
        for i, (unit, record) in enumerate(zip(self.units, self.arrived, strict=True)):
            counts, pos = record.counts, cycle - record.offset
            if 0 <= pos < len(counts) and counts[pos] != 255:
                counts[pos] += 1
            else:
                record.mark(cycle)  # grows or folds the record (or stays saturated)
            value = torques_nm[i]
            unit.accept_command(time_s, value, True)
            have[i] = True
            torque[i] = value
        self.last_valid_cycle = cycle

    @property
    def complete(self) -> bool:
        return all(self.have)

    def missing(self) -> int:
        return self.have.count(False)

    def next_cycle(self, hold: bool) -> None:
        """Clear for the next cycle; with ``hold`` the last command stays in force (and is logged)."""
        n = len(self.units)
        self.have = [False] * n
        if not hold:
            self.torque_nm = [math.nan] * n


class DriveRecorder(ColumnRecorder):
    """plant.csv: one row per cycle, written before the FMU steps over it."""

    def __init__(self, n_joint: int) -> None:
        n = n_joint
        super().__init__(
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
        self._zeros = [0.0] * n

    def add_cycle(
        self,
        cycle: int,
        time_s: float,
        wall_s: float,
        plant_state: list[float],
        commanded: list[float],
        applied: list[float],
        units: list[DriveUnit],
        d_link: list[float] | None,
        d_motor: list[float] | None,
    ) -> None:
        row = [cycle, time_s, wall_s, *plant_state, *commanded, *applied]
        row += [u.saturated for u in units]  # bools and IntEnums: stored as 0.0 / 1.0 / 2.0
        row += [u.state for u in units]
        row += d_link if d_link is not None else self._zeros
        row += d_motor if d_motor is not None else self._zeros
        self.append(row)


class DriveHealth:
    """Per drive: whether it ever came up (ENABLED), and every cycle it was torque-off afterwards.

    A drive that was enabled and then faulted (watchdog, FMU error, feedback range) or was disabled
    applies no torque: the arm falls. A run with such cycles is not a clean run, whatever else it did.
    """

    def __init__(self, units: list[DriveUnit]) -> None:
        self.units = units
        n = len(units)
        self.came_up = [False] * n
        self.torque_off_cycles = [0] * n
        self.first_torque_off_s: list[float | None] = [None] * n
        self.first_torque_off_state: list[str | None] = [None] * n

    def observe(self, time_s: float) -> None:
        """After the drive rules of the step starting at ``time_s``."""
        enabled, came_up = _ENABLED, self.came_up
        for i, unit in enumerate(self.units):
            if unit.state is enabled:
                came_up[i] = True
            elif came_up[i]:
                self.torque_off_cycles[i] += 1
                if self.first_torque_off_s[i] is None:
                    self.first_torque_off_s[i] = time_s
                    self.first_torque_off_state[i] = f"{unit.state.name} ({unit.fault_code.name})"

    def problems(self) -> list[str]:
        """One phrase per drive that was not up for the whole run after start-up (empty: clean)."""
        found = []
        for i, unit in enumerate(self.units):
            if not self.came_up[i]:
                found.append(f"node {unit.node_id} was never enabled")
            elif self.torque_off_cycles[i]:
                found.append(
                    f"node {unit.node_id} was torque-off for {self.torque_off_cycles[i]} cycles from "
                    f"t={self.first_torque_off_s[i]:.3f} s ({self.first_torque_off_state[i]})"
                )
        return found

    def as_dict(self) -> dict[str, Any]:
        return {
            str(unit.node_id): {
                "came_up": self.came_up[i],
                "torque_off_cycles": self.torque_off_cycles[i],
                "first_torque_off_s": self.first_torque_off_s[i],
                "first_torque_off_state": self.first_torque_off_state[i],
            }
            for i, unit in enumerate(self.units)
        }


class DriveSide:
    """Emulated drives around one FMU instance; steps only when told to."""

    #: The in-process loop may hand values over without frames (WireValues: the fjr codec's rounding);
    #: another profile's side says False, and the loop runs its frames.
    values_hand_over = True
    #: In realtime, whether the drives' cycle is the master's SYNC (CANopen) rather than this host's
    #: clock: then the host ends a cycle on each SYNC (:meth:`follow_master_sync`).
    follows_master_sync = False
    #: ``fjr drive`` alone, serving any master (set by the drive host; not under ``fjr run``): a
    #: profile whose drives speak only when spoken to answers as its firmware does then.
    alone = False

    def follow_master_sync(self) -> None:
        raise NotImplementedError(f"{type(self).__name__} keeps its own clock")

    def __init__(
        self,
        plant: FmuPlant,
        codec: DriveCodec,
        config: DriveConfig,
        disturbance: DisturbanceTorques | None = None,
    ) -> None:
        self.plant = plant
        self.codec = codec
        self.config = config
        self.node_ids = list(config.node_ids)
        self.n = len(self.node_ids)
        self.dt = config.step_s
        watchdog_s = config.watchdog_ms / 1000.0
        self.units = [DriveUnit(node, config.torque_limit_nm, watchdog_s) for node in self.node_ids]
        self._index = {node: i for i, node in enumerate(self.node_ids)}
        self.commands = CommandSlots(self.units)
        self._command_rx = [E2EReceiver(f"TorqueCommand_N{node}") for node in self.node_ids]
        self._latest_answered = [-1] * self.n  # per joint: the latest cycle a command arrived for
        # Per alive counter: when cycle k's Sync left (the round trip's start) and when the cycle
        # was released (its feedback sampled: the sensor-to-actuator latency's start).
        self._sync_sent_at = [math.nan] * COUNTER_MODULUS
        self._released_at = [math.nan] * COUNTER_MODULUS
        self.disturbance = disturbance
        self.record = DriveRecorder(self.n)
        self.health = DriveHealth(self.units)
        self.stats = SideStats()
        self.budget = CycleBudget()  # where the cycle time goes (measurement only)
        self.configured: set[int] = set()
        self.fault: str | None = None
        #: The drives that tripped on a measured value (DriveTrip), in the order they did.
        self.trips: list[DriveTrip] = []
        self.cycle = 0
        self.time = plant.time
        # The plant's outputs as one flat list (q, qd, qm, qmd, n each): cheaper than numpy per cycle.
        self._values = plant.output_values()
        # The per-cycle path of the feedback and the Sync (compiled packing, no message objects):
        # per joint (arbitration id, pack, seed, r) of its one feedback frame, or None when the layout
        # or this installation has none (then encode_feedback_values); see cycle_frames.
        self._fast_feedback: list[tuple[int, Any, int, float] | None] = []
        for node in self.node_ids:
            frame_id = codec.feedback_frame_id(node)
            packer = None if frame_id is None else codec.compiled_packer(frame_id)
            self._fast_feedback.append(
                None if packer is None else (frame_id, *packer, codec.gear_ratio(node))
            )
        # ... and of each joint's command: arbitration id -> (joint, decode); see _take_command.
        self._fast_commands: dict[int, tuple[int, Any]] = {}
        for index, node in enumerate(self.node_ids):
            command_id = layout.TORQUE_COMMAND.arbitration_id(node)
            unpacker = codec.compiled_unpacker(command_id)
            if unpacker is not None:
                self._fast_commands[command_id] = (index, unpacker[0])
        sync_id = layout.SYNC.arbitration_id(0)
        self._fast_sync = codec.compiled_packer(sync_id)
        self._sync_id = sync_id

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
        encode = self.codec.encode_feedback_values
        fd = self.config.fd
        for i, node in enumerate(self.node_ids):
            fast = self._fast_feedback[i]
            if fast is not None:
                frame_id, pack, seed, ratio = fast
                wire = (values[i], values[n + i], values[2 * n + i] * ratio, values[3 * n + i] * ratio)
                data = pack(counter, seed, wire)  # None: out of range or not finite (encode says which)
                if data is not None:
                    frames.append(trusted_frame(frame_id, data, fd and len(data) > 8))
                    continue
            try:
                encoded = encode(
                    node, values[i], values[n + i], values[2 * n + i], values[3 * n + i], counter
                )
            except FrameError as exc:
                # A value the frame cannot carry: the drive trips rather than lie about it.
                trip = self._feedback_range_trip()
                if trip is not None:
                    raise trip from None
                self.units[i].trip(self.time, FaultCode.FEEDBACK_RANGE)  # not finite: the plant's
                self.fault = f"feedback of node {node} not encodable at t={self.time:.6f} s: {exc}"
                raise
            frames += to_frames(encoded, fd)
        self.stats.streams["feedback"].sent += len(frames)
        frames += self.occasional_frames()
        sync = None if self._fast_sync is None else self._fast_sync[0](0, 0, (self.cycle % SYNC_MODULUS,))
        if sync is not None:
            frames.append(trusted_frame(self._sync_id, sync))
        else:
            frames += to_frames([self.codec.encode_sync(Sync(self.cycle))])
        self.stats.streams["sync"].sent += 1
        self._sync_sent_at[counter] = now  # until sync_sent() says when it really left
        self._released_at[counter] = now
        self.budget.lap(CODEC)
        return frames

    def occasional_frames(self) -> list[Frame]:
        """The status of every drive every ``status_divider`` cycles, the counters every 100."""
        frames: list[Frame] = []
        if self.cycle % self.config.status_divider == 0:
            frames += self.status_frames(counter_for_cycle(self.cycle // self.config.status_divider))
        if self.cycle % COUNTERS_DIVIDER == 0:
            frames += self.counter_frames(counter_for_cycle(self.cycle // COUNTERS_DIVIDER))
        return frames

    def hand_over_feedback(self, wire: WireValues) -> list[float]:
        """In-process hand-over, no frames: this cycle's feedback as the controller decodes it
        (q, qd, qm, qmd, n each) and the accounting of the feedback and Sync the wire would carry.

        The values are the codec's own rounding (WireValues), so the loop equals the framed one bit
        for bit; a value the encoder refuses is encoded for real, which faults as cycle_frames does.
        """
        values = wire.feedback(self._values)
        if values is None:
            self.cycle_frames()  # raises the encoder's error and trips the drive, as on a wire
            raise AssertionError("WireValues refused a feedback the encoder accepts")
        self.stats.streams["feedback"].sent += wire.frames_per_feedback * self.n
        self.stats.streams["sync"].sent += 1
        self.budget.lap(CODEC)
        return values

    def take_commands(self, torques_nm: list[float]) -> None:
        """In-process hand-over: this cycle's command per joint (as decoded: WireValues.torques),
        with the accounting of the commands the wire would carry (cf. _on_command in lockstep)."""
        self.stats.streams["command"].received += self.n
        self.commands.accept_all(torques_nm, self.cycle, self.time)
        self.budget.lap(BOOKKEEPING)

    def status_frames(self, counter: int) -> list[Frame]:
        return [self._status_frame(unit, counter) for unit in self.units]

    def _status_frame(self, unit: DriveUnit, counter: int) -> Frame:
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
        self.stats.streams["status"].sent += 1
        return to_frames([self.codec.encode_drive_status(status)])[0]

    # ---- a measured value the wire cannot carry ------------------------------------------------
    def _joint_values(self, index: int) -> tuple[float, float, float, float]:
        """Joint ``index``'s plant state now: q, qd, qm, qmd (FMU units, motor values unreferred)."""
        values, n = self._values, self.n
        return values[index], values[n + index], values[2 * n + index], values[3 * n + index]

    def tripped(self, trips: list[DriveTrip], frames: list[Frame]) -> DriveTripError:
        """Record ``trips`` (the drives are in their fault already) and the error that ends the run."""
        self.trips += trips
        self.fault = trips[0].line()
        return DriveTripError(trips, frames)

    def _feedback_range_trip(self) -> DriveTripError | None:
        """Every drive whose feedback its frame cannot carry trips with FaultCode FEEDBACK_RANGE and
        reports it at once in a DriveStatus (State FAULT), as a drive reports a fault the moment it
        has one; None: no value is out of range (a non-finite one: the plant failed)."""
        trips, frames = [], []
        # The status stream's next alive counter: the one after the last periodic status sent.
        counter = counter_for_cycle(-(-self.cycle // self.config.status_divider))
        for i, (node, unit) in enumerate(zip(self.node_ids, self.units, strict=True)):
            found = self.codec.feedback_range_violations(node, *self._joint_values(i))
            if not found:
                continue
            unit.trip(self.time, FaultCode.FEEDBACK_RANGE)
            unit.applied_nm, unit.saturated = 0.0, False  # safe torque off from now on
            frame = self._status_frame(unit, counter)
            frames.append(frame)
            fault = "DriveStatus State FAULT, FaultCode FEEDBACK_RANGE"
            trips.append(self._range_trip(i, found[0], fault, frame))
        return self.tripped(trips, frames) if trips else None

    def _range_trip(self, index: int, found: RangeViolation, fault: str, *frames: Frame) -> DriveTrip:
        return DriveTrip(
            node=self.node_ids[index],
            joint=index + 1,
            cycle=self.cycle,
            time_s=self.time,
            quantity=found.quantity,
            value=found.value,
            bound=found.bound,
            unit=found.unit,
            where=f"{found.message}.{found.signal}, {found.minimum:g} … {found.maximum:g} {found.unit}",
            beyond="the feedback frame carries",
            fault=fault,
            wire=tuple(candump(frame) for frame in frames),
        )

    def counter_frames(self, counter: int) -> list[Frame]:
        lost = self.stats.streams["command"].lost
        frames = []
        for unit in self.units:
            counts = DriveCounters(
                unit.node_id,
                unit.rx_ok % RX_OK_MODULUS,
                unit.rx_invalid % RX_INVALID_MODULUS,
                lost % LOST_MODULUS,
                counter,
            )
            frames += to_frames([self.codec.encode_drive_counters(counts)])
            self.stats.streams["status"].sent += 1
        return frames

    # ---- what comes back -----------------------------------------------------------------------
    def on_frame(self, frame: Frame, now: float = 0.0, lockstep: bool = True) -> list[Frame]:
        """Handle one received frame; returns frames to send back (acknowledgements)."""
        budget = self.budget
        fast = self._fast_commands.get(frame.arbitration_id)
        if fast is not None and self._take_command(fast, frame.data, now, lockstep):
            budget.lap(BOOKKEEPING)
            return []
        try:
            message = self.codec.decode(frame.arbitration_id, frame.data)
        except FrameError as exc:
            stream = self.stats.count_corrupted(frame.arbitration_id, exc)
            node = frame.arbitration_id & 0x7F
            if stream == "command" and node in self._index:
                self.units[self._index[node]].reject_command()
            budget.lap(CODEC)
            return []
        budget.lap(CODEC)
        if isinstance(message, TorqueCommand):
            self._on_command(message, now, lockstep)
            budget.lap(BOOKKEEPING)
            return []
        if isinstance(message, TorqueLimitConfig):
            return self._on_limit_config(message)
        # Frames of our own kinds (another drive's feedback on a shared bus) are not for us.
        return []

    def _take_command(self, fast: tuple[int, Any], data: bytes, now: float, lockstep: bool) -> bool:
        """The per-frame path (compiled decode, no message object): a command whose counter follows
        the last, to a configured drive, and in lockstep this cycle's first. True: taken, exactly as
        decode + _on_command take it; False: nothing changed (the general path decides)."""
        index, decode = fast
        checked = decode(data)
        if checked is None:
            return False
        counter, values = checked
        unit, cycle = self.units[index], self.cycle
        expected = cycle % COUNTER_MODULUS
        if unit.state is _NOT_CONFIGURED:
            return False
        if lockstep and (counter != expected or self.commands.have[index]):
            return False
        if not self._command_rx[index].take_next(counter):
            return False
        self.budget.lap(CODEC)
        stats = self.stats.streams["command"]
        stats.received += 1
        age = (expected - counter) % COUNTER_MODULUS  # cycles since the one it answers
        answers = cycle - age
        self.commands.mark_arrival(index, answers)
        if answers < self._latest_answered[index]:
            stats.reordered += 1
        else:
            self._latest_answered[index] = answers
        self._record_latency(counter, now)
        if not lockstep:
            if age > self.config.command_max_age_cycles:
                stats.stale += 1
                unit.reject_command()
                return True
            if age:
                stats.late += 1
        self.commands.accept(index, values[1], values[0] == 1, cycle, self.time)
        return True

    def _on_command(self, message: TorqueCommand, now: float, lockstep: bool) -> None:
        index = self._index.get(message.node_id)
        if index is None:
            return
        stats = self.stats.streams["command"]
        stats.received += 1
        check = self._command_rx[index].check(message.counter)
        expected = counter_for_cycle(self.cycle)
        # The cycle this command answers: the latest one with its alive counter (mod 15).
        answers = self.cycle - (expected - message.counter) % COUNTER_MODULUS
        self.commands.mark_arrival(index, answers)
        if answers < self._latest_answered[index]:
            stats.reordered += 1  # a command for a later cycle came first: this one was overtaken
        else:
            self._latest_answered[index] = answers
        if self.units[index].state is DriveState.NOT_CONFIGURED:
            stats.refused += 1  # rebooted and not configured again yet: no command is taken
            self.units[index].reject_command()
            return
        if lockstep:
            if message.counter == expected and self.commands.have[index]:
                stats.duplicated += 1  # this cycle's command again: never applied twice
                self.units[index].reject_command()
                return
            if message.counter != expected:
                # An answer to an earlier cycle (arrived after its timeout): never applied.
                stats.late += 1
                self.units[index].reject_command()
                return
        elif check.status is E2EStatus.REPEATED:
            stats.duplicated += 1
            self.units[index].reject_command()
            return
        elif check.status is E2EStatus.REORDERED:
            # Overtaken by a later command (counted above): applying it would roll the torque back.
            self.units[index].reject_command()
            return
        else:
            # Every answer's round trip counts, also one too old to apply (else p99 would flatter).
            self._record_latency(message.counter, now)
            age = (expected - message.counter) % COUNTER_MODULUS  # cycles since the one it answers
            if age > self.config.command_max_age_cycles:
                # Older than the freshness window (a replayed or long-held frame): never applied.
                stats.stale += 1
                self.units[index].reject_command()
                return
            if age:
                stats.late += 1  # fresh but for an earlier cycle: applied (zero-order hold), counted late
            self.commands.accept(index, message.torque_nm, message.enable, self.cycle, self.time)
            return
        self._record_latency(message.counter, now)
        self.commands.accept(index, message.torque_nm, message.enable, self.cycle, self.time)

    def reboot(self, node: int) -> None:
        """Drive ``node`` lost its power (a fault on the timeline): its state is gone, its command
        stream's counter check starts afresh, and it must be configured again before it takes a
        command (it reports NOT_CONFIGURED in its status)."""
        index = self._index[node]
        self.units[index].reboot()
        self._command_rx[index].reset()
        self.configured.discard(node)

    def sync_sent(self, at: float) -> None:
        """The current cycle's frames (its Sync last) were handed to the transport at ``at``."""
        self._sync_sent_at[counter_for_cycle(self.cycle)] = at

    def _record_latency(self, counter: int, now: float) -> None:
        """Sync of the cycle this command answers → its arrival (µs), when a wall clock is given;
        and the cycle's release → its arrival (the sensor-to-actuator latency)."""
        sent_at = self._sync_sent_at[counter]
        # Negative: the command answers an older Sync with the same 4-bit counter (> 14 cycles
        # late, aliased); it is no round trip of the Sync on record, so it is not one.
        if not math.isnan(sent_at) and now and now >= sent_at:
            self.stats.latency_us.append((now - sent_at) * 1e6)
            self.stats.release_to_command_us.append((now - self._released_at[counter]) * 1e6)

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
        return to_frames([self.codec.encode_torque_limit_ack(ack)])

    def stream_and_node(self, arbitration_id: int) -> tuple[str, int]:
        """A frame's stream and node, for the fault injector (each profile has its own ids)."""
        return fjr_stream_and_node(arbitration_id)

    def controller_view(self) -> Any:
        """What the drive host replays, with faults in lockstep, to know how many frames the
        controller will answer (bridge.cycle.faults)."""
        return ControllerView(self.codec, self.node_ids)

    def startup_frames(self, now: float) -> list[Frame]:
        """What the drives send by themselves while they wait to be configured (wall clock ``now``):
        nothing for fjr drives, which speak only when spoken to until then."""
        return []

    def accept_torques(self, torques: Sequence[float]) -> None:
        """In-process path without a wire: valid commands (enable = 1) for every joint this cycle."""
        for i in range(self.n):
            self.commands.accept(i, float(torques[i]), True, self.cycle, self.time)

    @property
    def commands_complete(self) -> bool:
        return self.commands.complete

    @property
    def cycles_without_command(self) -> int:
        return self.cycle - self.commands.last_valid_cycle

    # ---- the step ------------------------------------------------------------------------------
    def finish_cycle(self, now: float = 0.0, lockstep: bool = True) -> None:
        """Apply the drive rules and step the FMU over [t_k, t_k + dt]; then k → k + 1."""
        if lockstep:
            # In lockstep every cycle expects exactly one command per joint.
            self.stats.streams["command"].lost += self.commands.missing()
        budget = self.budget
        time_s = self.time
        torques = [unit.torque_for_step(time_s) for unit in self.units]
        self.health.observe(time_s)
        d_link, d_motor = self.disturbance.at(time_s) if self.disturbance is not None else (None, None)
        plant_state = self._values[: 4 * self.n]
        budget.lap(BOOKKEEPING)
        self.record.add_cycle(
            self.cycle,
            time_s,
            now,
            plant_state,
            self.commands.torque_nm,
            torques,
            self.units,
            d_link,
            d_motor,
        )
        budget.lap(RECORDING)
        self._step_plant(torques, d_link, d_motor)
        budget.lap(PHYSICS)
        # Zero-order hold in realtime: the last valid command stays in force, so is logged again.
        self.commands.next_cycle(hold=not lockstep)
        budget.lap(BOOKKEEPING)

    def _step_plant(
        self, torques: list[float], d_link: list[float] | None, d_motor: list[float] | None
    ) -> None:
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
        if not all(map(math.isfinite, self._values[: 4 * self.n])):
            self.fault = f"plant state became non-finite at t={self.time:.6f} s"
            raise PlantStepError(self.fault)

    # ---- what it says at the end ---------------------------------------------------------------
    @property
    def watchdog_trips(self) -> int:
        return sum(u.watchdog_trips for u in self.units)

    def summary(self) -> dict[str, Any]:
        return {
            "cycles": self.cycle,
            # "native" (compiled bit packing, bridge/protocol/_native.c) or "python": byte-identical
            "codec_implementation": self.codec.implementation,
            "sim_time_s": self.time,
            "watchdog_trips": self.watchdog_trips,
            "reboots": {str(u.node_id): u.reboots for u in self.units if u.reboots},
            "watchdog_trip_times_s": [t for u in self.units for t in u.watchdog_trip_times_s],
            "commands_rejected": sum(u.rx_invalid for u in self.units),
            "commands_applied": sum(u.rx_ok for u in self.units),
            "final_state": [u.state.name for u in self.units],
            "fault_code": [u.fault_code.name for u in self.units],
            "decode_errors": dict(self.stats.errors),
            "fault": self.fault,
            "drive_health": self.health.as_dict(),
            "missing_command_cycles": {
                str(node): self.commands.missing_ranges(i, self.cycle) for i, node in enumerate(self.node_ids)
            },
            # What the accounting needs to tell "still in flight at the stop" from "lost".
            "last_command_cycle": {
                str(node): self.commands.last_arrival(i) for i, node in enumerate(self.node_ids)
            },
            "drive_problems": [trip.line() for trip in self.trips] + self.health.problems(),
            # The drives that tripped on a measured value beyond what their frame carries (or their
            # own limit allows), each with its profile's report on the wire (docs/faults.md).
            "over_range_faults": [trip.as_dict() for trip in self.trips],
        }
