"""The two ends of a cycle for the ``cia402`` profile (CANopen CiA 402, cyclic synchronous torque).

The drive end is one emulated CST drive per joint (:class:`~bridge.profiles.cia402.drive.Cia402Drive`,
a canopen LocalNode on the EDS). The controller end is a small CANopen master: at start-up it
configures each drive by SDO (rated torque 0x6076, max torque 0x6072 = the torque limit, mode of
operation 10, cycle period 0x1006) and starts them by NMT; each cycle it walks the CiA 402 state
machine from the statusword and sends RPDO1 (controlword, target torque), then SYNC.

In CANopen the master owns the cycle. In lockstep, cycle k's TPDOs are the drive's state at t_k. The
master answers them with cycle k's RPDOs and then SYNC k+1. On SYNC k+1 the drive latches those
RPDOs, steps the FMU over [t_k, t_k+1] and sends the TPDOs of k+1. This is the timing of the fjr
protocol, with CANopen's frames.

Units: torque per mille of the rated torque (the master sets it to the torque limit at the motor,
limit / r, so ±1000 ‰ is ±the limit); positions in encoder increments, 65 536 per revolution (0x608F),
velocities increments/s; the load encoder (0x60E4 / 0x60E5) gives the link angle. Those resolutions
are this profile's quantization.
"""

from __future__ import annotations

import math
import struct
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
from bridge.cycle.plant import FmuPlant, PlantStepError
from bridge.cycle.stats import BOOKKEEPING, CODEC
from bridge.profiles.cia402.drive import Cia402Drive, FrameNetwork
from bridge.profiles.cia402.objects import (
    EMCY_DESCRIPTIONS,
    EMCY_POSITION,
    EMCY_RPDO_TIMEOUT,
    EMCY_VELOCITY,
    FAULT,
    HEARTBEAT_CONSUMER_MS,
    HEARTBEAT_MS,
    MASTER_NODE_ID,
    OPERATION_ENABLED,
    SYNC_ID,
)
from bridge.protocol import DriveCodec, DriveState, FaultCode, counter_for_cycle
from bridge.transport import Frame
from bridge.transport.frame import trusted_frame
from controller import Controller, Measurement

INCREMENTS_PER_TURN = 65536  # the EDS's 0x608F
INT32_MIN, INT32_MAX = -(1 << 31), (1 << 31) - 1  # the positions' and velocities' objects (INTEGER32)
TURN = 2.0 * math.pi
NMT, EMCY, TPDO1, TPDO2, TPDO3, RPDO1, SDO_TX, SDO_RX, HEARTBEAT = (
    0x000, 0x080, 0x180, 0x280, 0x380, 0x200, 0x580, 0x600, 0x700,
)  # fmt: skip
#: RPDO1 of every mapping (index << 16 | sub << 8 | bits): controlword, target torque.
RPDO1_MAPPING = (0x60400010, 0x60710010)
_TPDOS = frozenset((TPDO1, TPDO2, TPDO3))
_RPDO1 = struct.Struct("<Hh")
#: The struct code of each object a TPDO may carry (its CiA 402 data type).
_OBJECT_CODES = {
    0x60410010: "H",  # statusword, UNSIGNED16
    0x60610008: "b",  # modes of operation display, INTEGER8
    0x60640020: "i",  # position actual value, INTEGER32
    0x606C0020: "i",  # velocity actual value, INTEGER32
    0x60770010: "h",  # torque actual value, INTEGER16
    0x60E40120: "i",  # additional (load) position actual value, INTEGER32
    0x60E50120: "i",  # additional (load) velocity actual value, INTEGER32
}


class PdoLayout:
    """A TPDO mapping the master configures and reads: per TPDO its objects, its transmission type
    (CiA 301: 1..240 every n-th SYNC, 255 event-driven) and its event timer (ms; 0: none). The
    master's cycle closes on the TPDOs of type 1."""

    def __init__(
        self, name: str, tpdos: tuple[tuple[tuple[int, ...], int], ...], event_timer_ms: tuple[int, ...]
    ) -> None:
        self.name = name
        self.tpdos = tpdos
        self.event_timer_ms = event_timer_ms
        self.structs = tuple(
            struct.Struct("<" + "".join(_OBJECT_CODES[e] for e in entries)) for entries, _ in tpdos
        )
        #: TPDO numbers (0-based) sent every SYNC: one of each per drive completes a cycle.
        self.every_sync = tuple(number for number, (_entries, kind) in enumerate(tpdos) if kind == 1)

    def schedule(self, n_joints: int, cycle_s: float) -> list[tuple[str, int, float]]:
        """(message, payload bytes, frames per cycle) of the TPDOs, for the bus load: an
        event-driven TPDO at its event timer's rate (its events, changes of state, are rare)."""
        rows = []
        for number, ((_entries, kind), timer_ms, layout) in enumerate(
            zip(self.tpdos, self.event_timer_ms, self.structs, strict=True)
        ):
            per_cycle = 1.0 / kind if 1 <= kind <= 240 else min(1.0, cycle_s * 1000.0 / timer_ms)
            rows.append((f"TPDO{number + 1}", layout.size, n_joints * per_cycle))
        return rows


def pdo_layout(name: str, status_timer_ms: int = 10) -> PdoLayout:
    """``cst`` (the default): what a CST installation of flexible joints maps at 1 kHz: TPDO1
    statusword + torque actual event-driven (type 255: on a change of state, and every
    ``status_timer_ms`` by its event timer), positions (motor, load) in TPDO2 and velocities in
    TPDO3 every SYNC; ``eds``: the EDS's own mapping, all three TPDOs every SYNC (statusword +
    position + mode, velocity + torque, load position + velocity)."""
    if name == "eds":
        return PdoLayout(
            "eds",
            (
                ((0x60410010, 0x60640020, 0x60610008), 1),
                ((0x606C0020, 0x60770010), 1),
                ((0x60E40120, 0x60E50120), 1),
            ),
            (0, 0, 0),
        )
    if name == "cst":
        return PdoLayout(
            "cst",
            (
                ((0x60410010, 0x60770010), 255),
                ((0x60640020, 0x60E40120), 1),
                ((0x606C0020, 0x60E50120), 1),
            ),
            (status_timer_ms, 0, 0),
        )
    raise ValueError(f"unknown PDO mapping {name!r}: cst or eds")


def _frames(pairs: list[tuple[int, bytes, bool]]) -> list[Frame]:
    return [trusted_frame(can_id, data, False) for can_id, data, _remote in pairs]


def _counts(value: float) -> int:
    return round(value / TURN * INCREMENTS_PER_TURN)


def cia402_stream_and_node(arbitration_id: int) -> tuple[str, int]:
    """(stream, node) of a CANopen frame of this profile, by its function code (CiA 301)."""
    function, node = arbitration_id & 0x780, arbitration_id & 0x7F
    if arbitration_id == SYNC_ID:
        return "sync", 0
    stream = _STREAM_OF_FUNCTION.get(function, "unknown")
    return stream, node


_STREAM_OF_FUNCTION = {
    NMT: "config", EMCY: "status", HEARTBEAT: "status", SDO_TX: "config", SDO_RX: "config",
    TPDO1: "feedback", TPDO2: "feedback", TPDO3: "feedback", RPDO1: "command",
}  # fmt: skip


def master_heartbeat_cycles(dt: float) -> int:
    """Every how many cycles the master sends its heartbeat (HEARTBEAT_MS at the cycle period)."""
    return max(1, round(HEARTBEAT_MS / 1000.0 / dt))


class Cia402Slots:
    """The master's feedback slots: the TPDOs sent every SYNC of each drive, in node order (a TPDO
    at a divided rate has none: the cycle does not wait for it)."""

    def __init__(self, node_ids: list[int], layout: PdoLayout) -> None:
        self._index = {node: i for i, node in enumerate(node_ids)}
        functions = (TPDO1, TPDO2, TPDO3)
        self._slot = {functions[number]: k for k, number in enumerate(layout.every_sync)}
        self.per_drive = len(layout.every_sync)

    def __call__(self, arbitration_id: int) -> int | None:
        slot = self._slot.get(arbitration_id & 0x780)
        index = self._index.get(arbitration_id & 0x7F)
        return None if slot is None or index is None else self.per_drive * index + slot


class Cia402Unit(AdaptedUnit):
    """A CiA 402 drive seen through the drive rules' interface (DriveUnit's)."""

    def __init__(self, drive: Cia402Drive, gear_ratio: float) -> None:
        super().__init__(drive.node_id, gear_ratio)
        self.drive = drive
        self.watchdog_trips = 0

    @property
    def state(self) -> DriveState:
        if self.drive.state == FAULT:
            return DriveState.FAULT
        return DriveState.ENABLED if self.drive.state == OPERATION_ENABLED else DriveState.DISABLED

    @property
    def fault_code(self) -> FaultCode:
        if self.drive.state != FAULT:
            return FaultCode.NONE
        code = self.drive.error_code
        if code == EMCY_RPDO_TIMEOUT:
            return FaultCode.WATCHDOG_EXPIRED
        return FaultCode.FEEDBACK_RANGE if code in (EMCY_VELOCITY, EMCY_POSITION) else FaultCode.INTERNAL

    @property
    def applied_nm(self) -> float:
        return self.gear_ratio * self.drive.applied_nm

    @property
    def torque_limit_nm(self) -> float:
        return self.gear_ratio * self.drive.get(0x6072) * self.drive.get(0x6076) / 1e6

    def torque_for_step(self, time_s: float) -> float:
        """SYNC at ``time_s``: the FMU's (link-referred) torque over the step, r × the drive's."""
        drive = self.drive
        faults = drive.faults
        torque = drive.sync(time_s)
        if drive.faults != faults and drive.error_code == EMCY_RPDO_TIMEOUT:
            self.watchdog_trips += 1
            self.watchdog_trip_times_s.append(time_s)
        limit = drive.get(0x6072)
        self.saturated = drive.state == OPERATION_ENABLED and abs(drive.get(0x6071)) > limit
        return self.gear_ratio * torque

    def trip(self, time_s: float, code: FaultCode) -> None:
        self.drive._fault(0x5000, f"emulator: {code.name}")  # CiA 301: device hardware


class Cia402DriveSide(DriveSide):
    """The FMU behind emulated CiA 402 CST drives, one per joint, on one CANopen network."""

    values_hand_over = False  # the in-process loop runs the PDOs (their resolutions are the profile's)
    follows_master_sync = True  # in realtime the master's SYNC is the drives' clock

    def __init__(
        self,
        plant: FmuPlant,
        codec: DriveCodec,
        config: DriveConfig,
        gear_ratios: list[float],
        disturbance: DisturbanceTorques | None = None,
        layout: PdoLayout | None = None,
    ) -> None:
        super().__init__(plant, codec, config, disturbance)
        self.gear_ratios = list(gear_ratios)
        #: The mapping the master configures (the drives follow whatever it writes; the fault
        #: injector's view of the master needs to know which TPDOs complete a cycle).
        self.layout = layout or pdo_layout("cst")
        self.network = FrameNetwork()
        self.drives = [Cia402Drive(node, self.network) for node in self.node_ids]
        for drive in self.drives:
            drive.rpdo_timeout_s = config.watchdog_ms / 1000.0  # the drive's command watchdog
        self.units = [Cia402Unit(drive, r) for drive, r in zip(self.drives, self.gear_ratios, strict=True)]
        self.commands = CommandSlots(self.units)
        self.health = DriveHealth(self.units)
        self._boot_ups = _frames(self.network.take())  # power-on: each drive's boot-up message
        self._sync_seen = False
        self._sync_only = False

    def startup_frames(self, now: float) -> list[Frame]:
        """The boot-up messages (once): a CANopen master waits for them, or for a heartbeat."""
        frames, self._boot_ups = self._boot_ups, []
        return frames

    def cycle_frames(self, now: float = 0.0) -> list[Frame]:
        """The TPDOs of every drive: its state and encoders at the start of cycle k.

        A count its INTEGER32 object cannot hold (canopen refuses to encode it) faults the drive
        with EMCY 0x8400 (a velocity) or 0x8500 (a position), sent at once, and the run ends
        (DriveTripError): found where the encoding fails, nothing is checked per value.
        """
        values, n = self._values, self.n
        failed = []
        for i, (drive, r) in enumerate(zip(self.drives, self.gear_ratios, strict=True)):
            try:
                drive.transmit(
                    _counts(r * values[2 * n + i]),
                    _counts(r * values[3 * n + i]),
                    _counts(values[i]),
                    _counts(values[n + i]),
                )
            except (ValueError, OverflowError):  # canopen: "does not fit"; round(): not finite
                failed.append(i)
        if failed:
            self._range_trips(failed)
        frames = _frames(self.network.take())
        streams = self.stats.streams
        for frame in frames:  # TPDOs; EMCY and heartbeats (every HEARTBEAT_MS, 0x1017) are status
            streams["feedback" if frame.arbitration_id & 0x780 in _TPDOS else "status"].sent += 1
        self._sync_sent_at[counter_for_cycle(self.cycle)] = now
        self._released_at[counter_for_cycle(self.cycle)] = now
        self.budget.lap(CODEC)
        return frames

    def occasional_frames(self) -> list[Frame]:
        return []

    def _range_trips(self, failed: list[int]) -> None:
        """The drives of joints ``failed`` measured a count their object cannot hold: each faults
        with its EMCY (in the outbox: sent at once); raises DriveTripError with those EMCYs. A
        value that is not finite is the plant's failure, raised as such."""
        values, n = self._values, self.n
        trips = []
        for i in failed:
            drive, r = self.drives[i], self.gear_ratios[i]
            measured = (
                ("motor position", 0x6064, 0, "position actual value", r * values[2 * n + i]),
                ("motor velocity", 0x606C, 0, "velocity actual value", r * values[3 * n + i]),
                ("link position", 0x60E4, 1, "additional position actual value", values[i]),
                ("link velocity", 0x60E5, 1, "additional velocity actual value", values[n + i]),
            )
            if not all(math.isfinite(value) for *_rest, value in measured):
                raise PlantStepError(f"plant state not finite at t={self.time:.6f} s: {values}")
            for quantity, index, sub, name, value in measured:
                count = _counts(value)
                if INT32_MIN <= count <= INT32_MAX:
                    continue
                velocity = quantity.endswith("velocity")
                code = EMCY_VELOCITY if velocity else EMCY_POSITION
                drive.measured_fault(code, f"{quantity} {count} beyond INTEGER32")
                emcy = [f for f in _frames(self.network.outbox) if f.arbitration_id == EMCY + drive.node_id]
                trips.append(
                    DriveTrip(
                        node=drive.node_id,
                        joint=i + 1,
                        cycle=self.cycle,
                        time_s=self.time,
                        quantity=quantity,
                        value=float(count),
                        bound=float(INT32_MAX if count > 0 else INT32_MIN),
                        unit="increments/s" if velocity else "increments",
                        where=f"0x{index:04X}{f'.{sub}' if sub else ''} {name}, INTEGER32, "
                        f"{INCREMENTS_PER_TURN} increments per turn",
                        beyond="the feedback frame carries",
                        fault=f"EMCY 0x{code:04X} ({EMCY_DESCRIPTIONS[code]}), statusword FAULT",
                        wire=tuple(candump(frame) for frame in emcy[-1:]),
                    )
                )
                break
            else:
                raise AssertionError(f"node {drive.node_id}: a TPDO object refused a count that fits")
        # What the drives send now: their EMCYs (the TPDOs of this cycle are not sent: it ends here).
        reports = [f for f in _frames(self.network.take()) if f.arbitration_id - EMCY in self._index]
        self.stats.streams["status"].sent += len(reports)
        raise self.tripped(trips, reports)

    def follow_master_sync(self) -> None:
        """From now on a cycle ends on SYNC alone: a drive acts on the RPDOs it has latched (CiA 301),
        and an RPDO that did not come before a SYNC is no loss (the value in force holds)."""
        self._sync_only = True

    @property
    def commands_complete(self) -> bool:
        return self._sync_seen and (self._sync_only or self.commands.complete)

    def on_frame(self, frame: Frame, now: float = 0.0, lockstep: bool = True) -> list[Frame]:
        can_id, data = frame.arbitration_id, frame.data
        for drive in self.drives:
            drive.clock(self.time)  # a frame arriving in cycle k arrives at t_k (its watchdogs' time)
        self.network.receive(can_id, data)  # canopen: the SDO server, NMT, the RPDO latches
        self.budget.lap(CODEC)
        function, node = can_id & 0x780, can_id & 0x7F
        index = self._index.get(node)
        if can_id == SYNC_ID:
            self.stats.streams["sync"].received += 1
            self._sync_seen = True
            for drive in self.drives:
                drive.sync_received()
        elif function == RPDO1 and index is not None:
            stats = self.stats.streams["command"]
            stats.received += 1
            if lockstep and self.commands.have[index]:
                stats.duplicated += 1
            self.commands.mark_arrival(index, self.cycle)
            self._record_latency(counter_for_cycle(self.cycle), now)
            drive = self.drives[index]
            _controlword, permille = _RPDO1.unpack(data) if len(data) == _RPDO1.size else (0, 0)
            commanded = self.gear_ratios[index] * permille * drive.get(0x6076) / 1e6
            self.commands.accept(index, commanded, True, self.cycle, self.time)
        elif function == SDO_RX or can_id == NMT:
            self.stats.streams["config"].received += 1
        elif can_id == 0x700 + MASTER_NODE_ID:
            self.stats.streams["status"].received += 1
        for drive in self.drives:
            if drive.operational:
                self.configured.add(drive.node_id)
        self.budget.lap(BOOKKEEPING)
        replies = _frames(self.network.take())  # SDO responses
        self.stats.streams["config"].sent += len(replies)
        return replies

    def stream_and_node(self, arbitration_id: int) -> tuple[str, int]:
        """CANopen's function codes: SYNC, EMCY and heartbeat, TPDOs, RPDO1, SDO and NMT."""
        return cia402_stream_and_node(arbitration_id)

    def controller_view(self) -> FeedbackSetView:
        """The master answers each full set of TPDOs with an RPDO per drive and SYNC, and its
        heartbeat before them every ``master_heartbeat_cycles``."""
        every, n = master_heartbeat_cycles(self.dt), self.n
        slots = Cia402Slots(self.node_ids, self.layout)
        return FeedbackSetView(slots, slots.per_drive * n, lambda answer: n + 1 + (answer % every == 0))

    def finish_cycle(self, now: float = 0.0, lockstep: bool = True) -> None:
        super().finish_cycle(now, lockstep and not self._sync_only)
        self._sync_seen = False

    def reboot(self, node: int) -> None:
        raise NotImplementedError("drive_reboot is not modelled for the cia402 profile")

    def summary(self) -> dict[str, Any]:
        result = super().summary()
        result["profile"] = "cia402"
        result["emcy"] = {str(d.node_id): d.emcy_sent for d in self.drives if d.emcy_sent}
        return result


def _sdo_download(node: int, index: int, sub: int, value: int, size: int) -> Frame:
    """An expedited SDO download (CiA 301): command 0x23 / 0x2B / 0x2F for 4 / 2 / 1 bytes."""
    command = {4: 0x23, 2: 0x2B, 1: 0x2F}[size]
    payload = value.to_bytes(size, "little", signed=value < 0).ljust(4, b"\0")
    return trusted_frame(SDO_RX + node, bytes([command, index & 0xFF, index >> 8, sub]) + payload, False)


class Cia402ControllerSide(ControllerSide):
    """A CANopen master in front of the controller: configures the drives, walks their state machine,
    answers each full set of TPDOs with RPDOs and SYNC."""

    def __init__(
        self,
        controller: Controller,
        codec: DriveCodec,
        node_ids: list[int],
        dt: float,
        torque_limit_nm: float,
        gear_ratios: list[float],
        record_theta: bool = False,
        sync_window_us: float = 0.0,
        layout: PdoLayout | None = None,
    ) -> None:
        super().__init__(controller, codec, node_ids, dt, torque_limit_nm, record_theta=record_theta)
        self.gear_ratios = list(gear_ratios)
        self.sync_window_us = sync_window_us
        self.layout = layout or pdo_layout("cst")
        self._slots = Cia402Slots(node_ids, self.layout)
        self._statusword = [0] * self.n
        self._have = [False] * (self._slots.per_drive * self.n)
        self._pending: dict[int, list[tuple[int, int, int, int]]] | None = None  # unanswered downloads
        self._next_cycle = 0
        self._heartbeat_cycles = master_heartbeat_cycles(dt)
        self.sdo_aborts: list[str] = []
        self.emergencies: dict[int, list[int]] = {}
        #: Realtime: the SYNC period of the master's clock (None: SYNC follows the RPDOs at once).
        self.sync_period_s: float | None = None
        self._clock_origin: float | None = None
        self.pending_sync: tuple[float, Frame] | None = None

    def _configuration(self, node: int, ratio: float) -> list[tuple[int, int, int, int]]:
        """(index, sub, value, size) of every SDO download to ``node``, in order: the PDO mapping
        the master relies on (CiA 301's procedure: PDO invalid, count 0, entries, count, the
        transmission type (n: every n-th SYNC), valid), then the drive's CST settings."""
        rated_mnm = round(self.torque_limit_nm / ratio * 1000.0)
        writes: list[tuple[int, int, int, int]] = []
        layout = self.layout
        tpdos = [
            (0x1800 + number, base + node, entries, kind, timer_ms)
            for number, (base, (entries, kind), timer_ms) in enumerate(
                zip((TPDO1, TPDO2, TPDO3), layout.tpdos, layout.event_timer_ms, strict=True)
            )
        ]
        pdos = [(0x1400, RPDO1 + node, RPDO1_MAPPING, 1, 0), *tpdos]
        for communication, cob_id, entries, kind, timer_ms in pdos:
            mapping = communication + 0x200
            writes.append((communication, 1, cob_id | 0x80000000, 4))
            writes.append((mapping, 0, 0, 1))
            writes += [(mapping, sub, entry, 4) for sub, entry in enumerate(entries, start=1)]
            writes.append((mapping, 0, len(entries), 1))
            writes.append((communication, 2, kind, 1))
            if timer_ms:
                writes.append((communication, 5, timer_ms, 2))  # event timer, ms
            writes.append((communication, 1, cob_id, 4))
        return writes + [
            (0x1017, 0, HEARTBEAT_MS, 2),  # the drive's heartbeat, every 100 ms
            (0x1016, 1, MASTER_NODE_ID << 16 | HEARTBEAT_CONSUMER_MS, 4),  # it watches the master's
            (0x6076, 0, rated_mnm, 4),  # rated torque = the limit at the motor: ±1000 ‰ is ±the limit
            (0x6072, 0, 1000, 2),  # max torque: 100 % of that (the torque limit)
            (0x6060, 0, 10, 1),  # modes of operation: cyclic synchronous torque
            (0x1006, 0, round(self.dt * 1e6), 4),  # communication cycle period, µs
            (0x1007, 0, round(self.sync_window_us), 4),  # synchronous window, µs (0: not checked)
        ]

    def startup_frames(self) -> list[Frame]:
        """The SDO download each drive has outstanding (the first of its configuration at first),
        or, once every download is acknowledged, the NMT start (should the first have been lost).

        SDO is a confirmed service with one request outstanding per server (CiA 301): each
        acknowledgement brings that drive's next download (:meth:`on_frame`), and the host calls
        this again only after ``CONFIG_RESEND_S`` without progress, which resends the outstanding
        ones. Pipelining the whole configuration overran a slow drive's receive queue on vcan0 in
        the emulated VM: resent copies of the mapping procedure arrived after its last step and
        left a PDO invalid.
        """
        if self._pending is None:
            self._pending = {
                node: list(self._configuration(node, ratio))
                for node, ratio in zip(self.node_ids, self.gear_ratios, strict=True)
            }
        frames = [_sdo_download(node, *writes[0]) for node, writes in self._pending.items() if writes]
        if not frames:  # all answered: the start may not have reached the drives
            frames = [self._nmt_start()]
        self.stats.streams["config"].sent += len(frames)
        return frames

    def _nmt_start(self) -> Frame:
        return trusted_frame(NMT, bytes([0x01, 0x00]), False)  # start remote node: all

    @property
    def last_sync_cycle(self) -> int | None:
        return self.last_cycle

    def on_frame(self, frame: Frame, now: float = 0.0) -> list[Frame]:
        can_id, data = frame.arbitration_id, frame.data
        function, node = can_id & 0x780, can_id & 0x7F
        index = self._index.get(node)
        self.budget.lap(CODEC)
        if index is None:
            return []
        if function == SDO_TX:
            self.stats.streams["config"].received += 1
            writes = (self._pending or {}).get(node, [])
            answered = (data[1] | data[2] << 8, data[3])
            if not writes or answered != writes[0][:2]:
                return []  # a resent download's second answer, or a download of someone else's
            if data[:1] == b"\x80":  # refused: stays outstanding (resent; start-up times out)
                code = int.from_bytes(data[4:8], "little")
                what = f"0x{answered[0]:04X}:{answered[1]:02X} = 0x{writes[0][2]:X}"
                abort = f"node {node} refused the SDO download {what} (abort code 0x{code:08X})"
                if abort not in self.sdo_aborts:
                    self.sdo_aborts.append(abort)
                return []
            if data[:1] != b"\x60":
                return []
            del writes[0]
            if writes:
                self.stats.streams["config"].sent += 1
                return [_sdo_download(node, *writes[0])]
            if node not in self.acknowledged:
                self.acknowledged[node] = self.torque_limit_nm
                if len(self.acknowledged) == self.n:  # every drive configured: start them
                    self.ever_configured = True
                    self.stats.streams["config"].sent += 1
                    return [self._nmt_start()]
            return []
        if function == EMCY:
            self.stats.streams["status"].received += 1
            self.emergencies.setdefault(node, []).append(int.from_bytes(data[:2], "little"))
            return []
        number = {TPDO1: 0, TPDO2: 1, TPDO3: 2}.get(function)
        if number is None:
            if function == HEARTBEAT:  # (a boot-up too: state 0)
                self.stats.streams["status"].received += 1
            return []
        i, r = index, self.gear_ratios[index]
        layout = self.layout.structs[number]
        if len(data) != layout.size:
            return []  # not the mapping this master configured (a drive not yet configured)
        per_increment = TURN / INCREMENTS_PER_TURN
        for entry, value in zip(self.layout.tpdos[number][0], layout.unpack(data), strict=True):
            if entry == 0x60410010:
                self._statusword[i] = value
            elif entry == 0x60640020:
                self._qm[i] = value * per_increment / r
            elif entry == 0x606C0020:
                self._qmd[i] = value * per_increment / r
            elif entry == 0x60E40120:
                self._q[i] = value * per_increment
            elif entry == 0x60E50120:
                self._qd[i] = value * per_increment
        self.stats.streams["feedback"].received += 1
        slot = self._slots(can_id)  # (the slots Cia402Slots gives, which the view replays)
        if slot is None:
            return []  # a TPDO at a divided rate: its values hold until the next
        self._have[slot] = True
        self.budget.lap(BOOKKEEPING)
        return self._answer(now) if all(self._have) else []

    def _controlword(self, statusword: int) -> int:
        """The next step of the state machine walk to OPERATION ENABLED (CiA 402 transitions)."""
        if statusword & 0x4F == 0x40:  # switch on disabled
            return 0x06  # shutdown
        if statusword & 0x6F == 0x21:  # ready to switch on
            return 0x07  # switch on
        if statusword & 0x4F == 0x08:  # fault: stays (no automatic reset, as fjr's reset_faults = false)
            return 0x00
        return 0x0F  # switched on, operation enabled, quick stop active: enable operation

    def _answer(self, now: float) -> list[Frame]:
        self._have = [False] * len(self._have)
        k = self._next_cycle
        self._next_cycle += 1
        measurement = Measurement.of(self._q[:], self._qd[:], self._qm[:], self._qmd[:])
        torques = self._compute_values(k, measurement, now, 0.0)
        limit = self.torque_limit_nm
        frames = []
        for i, node in enumerate(self.node_ids):
            permille = max(-1000, min(1000, round(torques[i] / limit * 1000.0)))
            frames.append(
                trusted_frame(RPDO1 + node, _RPDO1.pack(self._controlword(self._statusword[i]), permille))
            )
        sync = trusted_frame(SYNC_ID, b"", False)  # SYNC k+1: the drives act on these RPDOs
        self.stats.streams["command"].sent += self.n
        self.stats.streams["sync"].sent += 1
        if k % self._heartbeat_cycles == 0:  # the master's own heartbeat, on its cycle count
            frames.insert(0, trusted_frame(0x700 + MASTER_NODE_ID, b"\x05", False))  # OPERATIONAL
            self.stats.streams["status"].sent += 1
        self.budget.lap(CODEC)
        if self.sync_period_s is None:
            return [*frames, sync]
        # Realtime: the master's clock owns the cycle. SYNC k+1 is due one period after SYNC k; the
        # host sends it then (take_due_sync).
        if self._clock_origin is None:
            self._clock_origin = now
        self.pending_sync = (self._clock_origin + (k + 1) * self.sync_period_s, sync)
        return frames

    def take_due_sync(self) -> tuple[float, Frame] | None:
        """Realtime: (when it is due, the SYNC frame) of the cycle just answered, once."""
        pending, self.pending_sync = self.pending_sync, None
        return pending

    def summary(self) -> dict[str, Any]:
        result = super().summary()
        result["profile"] = "cia402"
        result["sdo_aborts"] = self.sdo_aborts
        result["emergencies"] = {str(node): codes for node, codes in self.emergencies.items()}
        return result
