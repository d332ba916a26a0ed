"""Emulated CiA 402 servo drives in cyclic synchronous torque (CST), on the ``canopen`` package.

The object dictionary comes from ``bridge/profiles/cia402/cia402_cst.eds`` (the cia402 profile's source of
truth). Each drive is a ``canopen.LocalNode``: canopen's own SDO server, NMT slave and EMCY producer.
What ``LocalNode`` leaves to its user (canopen's docs and issues #145, #328, #558) is done here, on
simulated time:

* SYNC: on each SYNC the drive latches the RPDOs received since the last one (CiA 301 synchronous
  RPDOs act at the next SYNC), runs the CiA 402 state machine on the controlword, and sends its
  TPDOs (transmission type 1: every SYNC) with what the plant shows now;
* PDOs are packed and unpacked from the mapping records (0x1600.., 0x1A00..) as the master last
  configured them, only in NMT OPERATIONAL;
* the heartbeat producer (0x1017) runs on simulated time, and the consumer (0x1016) watches the
  master's heartbeat; a lost master heartbeat, no RPDO for ``rpdo_timeout_s``, or (with a sync
  window 0x1007 > 0) no SYNC within the cycle period 0x1006 + the window, is a fault with the
  reaction 0x6007 says, and an EMCY (0x8130, 0x8250, 0x8100).

Frames go in and out through :class:`FrameNetwork` (canopen's ``Network`` with no bus), so a host can
carry them over any transport.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from bridge.profiles.cia402.objects import (
    EMCY_HEARTBEAT,
    EMCY_RPDO_TIMEOUT,
    EMCY_SYNC,
    ERROR_REGISTER_GENERIC,
    ERROR_REGISTER_PROFILE,
    FAULT,
    MODE_CST,
    OPERATION_ENABLED,
    QUICK_STOP_ACTIVE,
    READY_TO_SWITCH_ON,
    SWITCH_ON_DISABLED,
    SWITCHED_ON,
    eds_path,
)

Frame = tuple[int, bytes, bool]  # arbitration id, data, remote
#: Half a microsecond of slack: k·dt reaching a timeout exactly counts as expired (as fjr's watchdog).
_TIME_EPS_S = 5e-7


class _SimulatedPeriodic:
    """What canopen's NMT slave starts for its heartbeat; sent by the drive on simulated time."""

    def __init__(self, can_id: int, data: bytes, period_s: float) -> None:
        self.can_id, self.data, self.period_s = can_id, bytes(data), period_s
        self.next_s: float | None = None
        self.stopped = False

    def update(self, data: bytes) -> None:
        self.data = bytes(data)

    def stop(self) -> None:
        self.stopped = True


class FrameNetwork:
    """canopen's ``Network`` without a bus: frames given to :meth:`receive`, frames sent in
    :attr:`outbox` (the transport seam: a host moves them over whatever it uses)."""

    def __new__(cls) -> Any:
        import canopen

        class _Network(canopen.Network):
            def __init__(self) -> None:
                super().__init__(bus=None)
                self.outbox: list[Frame] = []
                self.periodic: list[_SimulatedPeriodic] = []

            def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
                self.outbox.append((can_id, bytes(data), remote))

            def send_periodic(self, can_id: int, data: bytes, period: float, remote: bool = False) -> Any:
                task = _SimulatedPeriodic(can_id, data, period)
                self.periodic.append(task)
                return task

            def receive(self, can_id: int, data: bytes, timestamp: float = 0.0) -> None:
                self.notify(can_id, bytearray(data), timestamp)

            def take(self) -> list[Frame]:
                frames, self.outbox = self.outbox, []
                return frames

        return _Network()


class Cia402Drive:
    """One emulated CST drive (a canopen LocalNode) in front of one joint."""

    def __init__(self, node_id: int, network: Any, od_path: Path | None = None) -> None:
        import canopen

        self.node_id = node_id
        self.network = network
        self.node = canopen.LocalNode(node_id, canopen.import_od(str(od_path or eds_path()), node_id))
        network.add_node(self.node)
        self.od = self.node.object_dictionary
        self._variables: dict[tuple[int, int], Any] = {}
        self._pdo_cache: dict[int, Any] = {}
        self._syncs_operational = 0  # SYNCs seen in OPERATIONAL: the n of type-n TPDOs counts them
        self._tpdo_sent: dict[int, tuple[float, int]] = {}  # TPDO number: (when, state) last sent
        self.state = SWITCH_ON_DISABLED
        self.error_code = 0
        self.fault_reason = ""
        self.applied_nm = 0.0
        self._controlword = 0
        self._latched: dict[tuple[int, int], bytes] = {}  # RPDO values since the last SYNC
        self._last_rpdo_s: float | None = None
        self._last_master_heartbeat_s: float | None = None
        self._last_sync_s: float | None = None  # simulated time of the last SYNC received
        self.rpdo_timeout_s = 0.0  # 0: off
        self.faults = 0
        self.emcy_sent: list[int] = []
        for cob_id in self._rpdo_cob_ids():
            network.subscribe(cob_id, self._on_rpdo)
        self._watched_heartbeat: int | None = None
        self._watch_heartbeat_of(self._consumer_entry())
        self.node.add_write_callback(self._on_write)
        self._now_s = 0.0
        # Power on: boot-up message, then PRE-OPERATIONAL (the heartbeat starts there).
        self.node.nmt.send_command(0x81)
        self.node.nmt.send_command(0x80)

    # ---- the object dictionary ------------------------------------------------------------------------
    def get(self, index: int, sub: int = 0) -> Any:
        """An object's value, from the LocalNode's data (what an SDO upload would read)."""
        variable = self._variables.get((index, sub))
        if variable is None:
            entry = self.od[index]  # a variable, or a record / array whose sub-index is asked
            variable = self._variables[index, sub] = entry if hasattr(entry, "decode_raw") else entry[sub]
        return variable.decode_raw(self.node.get_data(index, sub, check_readable=False))

    def set(self, index: int, value: Any, sub: int = 0) -> None:
        variable = self.od[index] if sub == 0 else self.od[index][sub]
        self.node.set_data(index, sub, variable.encode_raw(value), check_writable=False)

    def _mapping(self, record: int) -> list[tuple[int, int, int]]:
        """(index, sub, bits) of a PDO mapping record, as last configured (kept until a write to
        a PDO object: reading it by SDO for every PDO cost most of a cycle)."""
        mapping = self._pdo_cache.get(record)
        if mapping is None:
            entries = [self.get(record, sub) for sub in range(1, self.get(record, 0) + 1)]
            mapping = [(entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF) for entry in entries]
            self._pdo_cache[record] = mapping
        return mapping

    def _cob_id(self, communication: int) -> int:
        cob_id = self._pdo_cache.get(communication)
        if cob_id is None:
            cob_id = self._pdo_cache[communication] = self.get(communication, 1)
        return cob_id

    def _rpdo_cob_ids(self) -> list[int]:
        return [self._cob_id(index) & 0x7FF for index in (0x1400, 0x1401)]

    def _consumer_entry(self) -> tuple[int, float] | None:
        entry = self.node.sdo[0x1016][1].raw
        node, ms = entry >> 16 & 0x7F, entry & 0xFFFF
        return (node, ms / 1000.0) if node and ms else None

    @property
    def operational(self) -> bool:
        return self.node.nmt.state == "OPERATIONAL"

    # ---- frames in ---------------------------------------------------------------------------------
    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if not self.operational:
            return
        record = 0x1600 + self._rpdo_cob_ids().index(can_id)
        offset = 0
        for index, sub, bits in self._mapping(record):
            size = bits // 8
            self._latched[(index, sub)] = bytes(data[offset : offset + size])
            offset += size
        self._last_rpdo_s = self._now_s

    def sync_received(self) -> None:
        """A SYNC frame came (at the time of :meth:`clock`): the sync window is watched from the first."""
        self._last_sync_s = self._now_s

    def _on_master_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self._last_master_heartbeat_s = self._now_s

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        """An SDO download (or our own update): a PDO's configuration is read afresh; a new consumer
        heartbeat entry is watched."""
        if 0x1400 <= index <= 0x1BFF:
            self._pdo_cache.clear()
        if index == 0x1016 and subindex == 1:
            entry = int.from_bytes(bytes(data)[:4], "little")
            node, ms = entry >> 16 & 0x7F, entry & 0xFFFF
            self._watch_heartbeat_of((node, ms / 1000.0) if node and ms else None)

    def _watch_heartbeat_of(self, consumer: tuple[int, float] | None) -> None:
        if self._watched_heartbeat is not None:
            self.network.unsubscribe(0x700 + self._watched_heartbeat, self._on_master_heartbeat)
            self._watched_heartbeat = None
        if consumer is not None:
            self._watched_heartbeat = consumer[0]
            self._last_master_heartbeat_s = None  # watched from its first heartbeat on
            self.network.subscribe(0x700 + consumer[0], self._on_master_heartbeat)

    # ---- the cycle ---------------------------------------------------------------------------------
    def clock(self, now_s: float) -> None:
        """The simulated time frames arrive at until the next SYNC (a host's cycle time)."""
        self._now_s = now_s

    def on_sync(self, now_s: float, measured: Callable[[], tuple[int, int, int, int]]) -> float:
        """SYNC at ``now_s`` as a drive on a bus sees it: :meth:`sync`, then :meth:`transmit` of what
        ``measured()`` shows now. Returns the torque (N·m) to apply until the next SYNC."""
        torque = self.sync(now_s)
        self.transmit(*measured())
        return torque

    def sync(self, now_s: float) -> float:
        """SYNC at ``now_s``: latch the RPDOs received since the last one, run the state machine;
        returns the torque (N·m) to apply until the next SYNC."""
        self._now_s = now_s
        self._heartbeat(now_s)
        for (index, sub), raw in self._latched.items():
            self.node.set_data(index, sub, raw, check_writable=False)
        self._latched.clear()
        self._watch(now_s)
        self._state_machine(self.get(0x6040))
        self.set(0x6061, self.get(0x6060))
        torque = self._torque()
        self.applied_nm = torque
        rated = self.get(0x6076) / 1000.0
        self.set(0x6077, round(torque / rated * 1000.0) if rated else 0)
        return torque

    def transmit(self, position: int, velocity: int, load_position: int, load_velocity: int) -> None:
        """The TPDOs (in NMT OPERATIONAL), with the encoders' counts now: motor position and velocity,
        load position and velocity, in increments (/s)."""
        self.set(0x6041, self.state)
        self.set(0x6064, position)
        self.set(0x606C, velocity)
        self.set(0x60E4, load_position, sub=1)
        self.set(0x60E5, load_velocity, sub=1)
        if self.operational:
            for number in range(3):
                if self._tpdo_due(number):
                    self._send_tpdo(number)
                    self._tpdo_sent[number] = (self._now_s, self.state)
            self._syncs_operational += 1
        else:
            self._syncs_operational = 0
            self._tpdo_sent.clear()

    def _tpdo_due(self, number: int) -> bool:
        """Whether TPDO ``number`` goes out at this SYNC, by its transmission type (CiA 301):
        1..240 on every n-th SYNC (the first in OPERATIONAL included); 254/255 (event-driven) on
        this drive's event, a change of state (the statusword), no sooner than its inhibit time
        (sub 3, 100 µs) after the last, and at the latest its event timer (sub 5, ms; 0: none)
        after the last; 0 and the others every SYNC (this drive has no other events)."""
        communication = 0x1800 + number
        kind = self._pdo_entry(communication, 2)
        if 1 <= kind <= 240:
            return self._syncs_operational % kind == 0
        if kind not in (254, 255):
            return True
        last = self._tpdo_sent.get(number)
        if last is None:
            return True
        elapsed_s = self._now_s - last[0] + _TIME_EPS_S
        if elapsed_s < self._pdo_entry(communication, 3) / 10_000.0:
            return False
        timer_ms = self._pdo_entry(communication, 5)
        return last[1] != self.state or (timer_ms > 0 and elapsed_s >= timer_ms / 1000.0)

    def _pdo_entry(self, communication: int, sub: int) -> int:
        """A sub-index of a PDO communication record, kept until a write to a PDO object."""
        value = self._pdo_cache.get(communication | sub << 16)
        if value is None:
            value = self._pdo_cache[communication | sub << 16] = self.get(communication, sub)
        return value

    def _send_tpdo(self, number: int) -> None:
        cob_id = self._cob_id(0x1800 + number)
        if cob_id & 0x80000000:
            return  # PDO not valid (bit 31)
        data = b"".join(
            bytes(self.node.get_data(index, sub, check_readable=False))[: bits // 8]
            for index, sub, bits in self._mapping(0x1A00 + number)
        )
        self.network.send_message(cob_id & 0x7FF, data)

    def _heartbeat(self, now_s: float) -> None:
        for task in self.network.periodic:
            if task.stopped or task.can_id != 0x700 + self.node_id:
                continue
            if task.next_s is None or now_s >= task.next_s - 1e-9:
                self.network.send_message(task.can_id, task.data)
                task.next_s = now_s + task.period_s

    def _watch(self, now_s: float) -> None:
        """Lost master heartbeat / SYNC outside its window / RPDO timeout in OPERATION ENABLED → the
        0x6007 reaction."""
        if self.state != OPERATION_ENABLED:
            return
        consumer = self._consumer_entry()
        if consumer is not None and self._last_master_heartbeat_s is not None:
            if now_s - self._last_master_heartbeat_s + _TIME_EPS_S >= consumer[1]:
                self._abort_connection(EMCY_HEARTBEAT, "master heartbeat lost")
                return
        window_us = self.get(0x1007)
        if window_us and self._last_sync_s is not None:
            # The next SYNC is due one cycle period (0x1006) after the last; 0x1007 is the tolerance.
            allowed_s = (self.get(0x1006) + window_us) / 1e6
            if now_s - self._last_sync_s > allowed_s + _TIME_EPS_S:
                self._abort_connection(EMCY_SYNC, "no SYNC within the cycle period + sync window")
                return
        if self.rpdo_timeout_s > 0 and self._last_rpdo_s is not None:
            if now_s - self._last_rpdo_s + _TIME_EPS_S >= self.rpdo_timeout_s:
                self._abort_connection(EMCY_RPDO_TIMEOUT, "no RPDO")

    def _abort_connection(self, code: int, reason: str) -> None:
        option = self.get(0x6007)
        if option == 1:
            self._fault(code, reason)
        elif option == 2:
            self.state = SWITCH_ON_DISABLED
        elif option == 3:
            self.state = QUICK_STOP_ACTIVE

    def _fault(self, code: int, reason: str, register: int = 0x11) -> None:
        """FAULT with EMCY ``code`` (0x603F) and ``register`` (0x1001; default generic +
        communication, the connection faults'); no torque from now on."""
        self.state = FAULT
        self.error_code = code
        self.fault_reason = reason
        self.faults += 1
        self.applied_nm = 0.0
        self.set(0x603F, code)
        self.set(0x1001, register)
        self.node.emcy.send(code, register)
        self.emcy_sent.append(code)

    def measured_fault(self, code: int, reason: str) -> None:
        """A measured value beyond what the drive reports (a velocity, a position its INTEGER32
        object cannot hold): FAULT with EMCY ``code`` (device profile specific), the fault reaction
        disable drive (the torque is removed at once; 0x605E is not modelled)."""
        self._fault(code, reason, ERROR_REGISTER_GENERIC | ERROR_REGISTER_PROFILE)

    def _state_machine(self, controlword: int) -> None:
        """The CiA 402 transition a new controlword asks for (fault reset on the rising edge of
        bit 7). A controlword repeated by every RPDO asks nothing new: after a fault reaction (a
        quick stop, a disable voltage) the master must walk the state machine again."""
        previous, self._controlword = self._controlword, controlword
        if controlword == previous:
            return
        state = self.state
        if state == FAULT:
            if controlword & 0x80 and not previous & 0x80:
                self.state = SWITCH_ON_DISABLED
                self.error_code = 0
                self.set(0x603F, 0)
                self.set(0x1001, 0)
            return
        if controlword & 0x80:
            return
        command = controlword & 0x0F
        if not controlword & 0x02:  # disable voltage
            self.state = SWITCH_ON_DISABLED
        elif not controlword & 0x04:  # quick stop (active low)
            self.state = QUICK_STOP_ACTIVE if state == OPERATION_ENABLED else SWITCH_ON_DISABLED
        elif command in (0x06, 0x0E):  # shutdown
            if state in (SWITCH_ON_DISABLED, SWITCHED_ON, OPERATION_ENABLED, READY_TO_SWITCH_ON):
                self.state = READY_TO_SWITCH_ON
        elif command == 0x07:  # switch on (from OPERATION ENABLED: disable operation)
            if state in (READY_TO_SWITCH_ON, OPERATION_ENABLED, SWITCHED_ON):
                self.state = SWITCHED_ON
        elif command == 0x0F:  # enable operation
            if state in (SWITCHED_ON, QUICK_STOP_ACTIVE, OPERATION_ENABLED):
                self.state = OPERATION_ENABLED

    def _torque(self) -> float:
        """Target torque (per mille of rated) clamped to 0x6072, in N·m; 0 unless CST is on."""
        if self.state != OPERATION_ENABLED or self.get(0x6061) != MODE_CST:
            return 0.0
        limit = self.get(0x6072)
        target = max(-limit, min(limit, self.get(0x6071)))
        return target * self.get(0x6076) / 1e6  # per mille of mN·m
