"""The CiA 402 (CST) profile's drive: its EDS against the CiA 402 object list, its rules in
simulated time with frames written out by hand, and canopen's own ``BaseNode402`` as the master
(a client nobody here wrote) driving two emulated drives in front of the real plant FMU.
"""

from __future__ import annotations

import math
import signal
import struct
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any, ClassVar

import can
import pytest

canopen = pytest.importorskip("canopen")

from canopen.objectdictionary import datatypes as dt  # noqa: E402
from canopen.profiles.p402 import BaseNode402  # noqa: E402

from bridge.cycle.assembly import make_plant, plant_setup  # noqa: E402
from bridge.profiles.cia402.drive import Cia402Drive, FrameNetwork  # noqa: E402
from bridge.profiles.cia402.objects import eds_path  # noqa: E402
from bridge.profiles.cia402.sides import _sdo_download  # noqa: E402
from bridge.scenario import load_scenario, scenario_path  # noqa: E402
from bridge.transport import Frame  # noqa: E402

# The CiA 402 / CiA 301 objects a CST drive needs, with their types as the standards give them
# (../shared/notes/profiles-and-faults.md §1), not as our EDS says.
OBJECTS = [
    (0x6040, 0, dt.UNSIGNED16, True),
    (0x6041, 0, dt.UNSIGNED16, True),
    (0x6060, 0, dt.INTEGER8, True),
    (0x6061, 0, dt.INTEGER8, True),
    (0x6071, 0, dt.INTEGER16, True),
    (0x6072, 0, dt.UNSIGNED16, False),
    (0x6076, 0, dt.UNSIGNED32, False),
    (0x6077, 0, dt.INTEGER16, True),
    (0x6064, 0, dt.INTEGER32, True),
    (0x606C, 0, dt.INTEGER32, True),
    (0x60E4, 1, dt.INTEGER32, True),
    (0x60E5, 1, dt.INTEGER32, True),
    (0x1006, 0, dt.UNSIGNED32, False),
    (0x1007, 0, dt.UNSIGNED32, False),
    (0x1017, 0, dt.UNSIGNED16, False),
    (0x1016, 1, dt.UNSIGNED32, False),
    (0x6007, 0, dt.INTEGER16, False),
    (0x6502, 0, dt.UNSIGNED32, False),
]


@pytest.mark.parametrize(("index", "sub", "data_type", "mappable"), OBJECTS)
def test_the_eds_has_each_cst_object_with_its_cia402_type(
    index: int, sub: int, data_type: int, mappable: bool
) -> None:
    od = canopen.import_od(str(eds_path()), 1)
    variable = od[index] if sub == 0 else od[index][sub]
    assert (variable.data_type, variable.pdo_mappable) == (data_type, mappable)


def test_the_eds_advertises_cst_and_maps_it_as_the_notes_say() -> None:
    od = canopen.import_od(str(eds_path()), 5)
    assert od[0x6502].default & 0x0200  # bit 9: cyclic synchronous torque
    assert od[0x1000].default == 0x00020192  # CiA 402 device profile
    mapping = {
        record: [od[record][s].default for s in range(1, od[record][0].default + 1)]
        for record in (0x1600, 0x1601, 0x1A00, 0x1A01, 0x1A02)
    }
    assert mapping == {
        0x1600: [0x60400010, 0x60710010],
        0x1601: [0x60600008],
        0x1A00: [0x60410010, 0x60640020, 0x60610008],
        0x1A01: [0x606C0020, 0x60770010],
        0x1A02: [0x60E40120, 0x60E50120],
    }
    assert [od[i][1].default for i in (0x1400, 0x1401, 0x1800, 0x1801, 0x1802)] == [
        0x205,
        0x305,
        0x185,
        0x285,
        0x385,
    ]


# ---- the rules, in simulated time, frames by hand ---------------------------------------------------
NODE = 4


def _drive() -> tuple[Cia402Drive, object]:
    network = FrameNetwork()
    drive = Cia402Drive(NODE, network)
    return drive, network


def _sync(drive: Cia402Drive, network: object, now_s: float, counts=(1000, -20, 300, 4)) -> list:
    network.take()
    network.receive(0x80, b"")
    drive.on_sync(now_s, lambda: counts)
    return network.take()


def _rpdo(network: object, controlword: int, torque_permille: int = 0, mode: int | None = None) -> None:
    network.receive(0x200 + NODE, struct.pack("<Hh", controlword, torque_permille))
    if mode is not None:
        network.receive(0x300 + NODE, struct.pack("<b", mode))


def _operational(drive: Cia402Drive, network: object) -> None:
    network.receive(0x000, bytes([0x01, NODE]))  # NMT start
    assert drive.node.nmt.state == "OPERATIONAL"


def test_power_on_sends_boot_up_and_nothing_cyclic_before_nmt_start() -> None:
    drive, network = _drive()
    assert network.take()[0] == (0x700 + NODE, b"\x00", False)  # boot-up
    assert _sync(drive, network, 0.001) == []  # PRE-OPERATIONAL: no PDO
    _operational(drive, network)
    frames = {frame[0]: frame[1] for frame in _sync(drive, network, 0.002)}
    assert frames[0x180 + NODE] == struct.pack("<HiB", 0x40, 1000, 0)  # SWITCH ON DISABLED, position, mode
    assert frames[0x280 + NODE] == struct.pack("<ih", -20, 0)
    assert frames[0x380 + NODE] == struct.pack("<ii", 300, 4)


@pytest.mark.parametrize(
    ("kind", "inhibit_100us", "timer_ms", "walk_at", "sent_at"),
    [
        (1, 0, 0, (), list(range(12))),  # every SYNC
        (3, 0, 0, (), [0, 3, 6, 9]),  # every 3rd SYNC, the first in OPERATIONAL included
        (255, 0, 0, (2, 5), [0, 2, 5]),  # event-driven: the first, then each change of state
        (255, 0, 4, (2,), [0, 2, 6, 10]),  # and at the latest every 4 ms (the event timer)
        (255, 25, 0, (2, 3), [0, 3]),  # 2 ms after the last, a change waits out the 2.5 ms inhibit
        (0, 0, 0, (), list(range(12))),  # acyclic: no events of its own here, every SYNC
    ],
)
def test_a_tpdo_goes_out_by_its_transmission_type_event_timer_and_inhibit_time(
    kind: int, inhibit_100us: int, timer_ms: int, walk_at: tuple[int, ...], sent_at: list[int]
) -> None:
    # CiA 301 (0x1800 sub 2, 3, 5), on TPDO1, SYNC k at k ms; a change of state is the walk's
    # first steps (SWITCH ON DISABLED -> READY -> SWITCHED ON), commanded just before SYNC k.
    drive, network = _drive()
    for sub, value in ((2, kind), (3, inhibit_100us), (5, timer_ms)):
        drive.node.sdo[0x1800][sub].raw = value
    _operational(drive, network)
    walk = iter((0x06, 0x07))
    sent = []
    for k in range(12):
        if k in walk_at:
            _rpdo(network, next(walk))
        frames = _sync(drive, network, 0.001 * k)
        sent += [k] * sum(frame[0] == 0x180 + NODE for frame in frames)
        assert sum(frame[0] == 0x280 + NODE for frame in frames) == 1  # TPDO2 keeps type 1
    assert sent == sent_at


def test_the_state_machine_walk_and_the_torque_clamped_to_max_torque() -> None:
    drive, network = _drive()
    _operational(drive, network)
    drive.set(0x6076, 50_000)  # rated 50 N·m
    drive.set(0x6072, 400)  # max 40 % of it: 20 N·m
    walk = [(0x06, 0x21), (0x07, 0x23), (0x0F, 0x27)]
    for k, (controlword, expected) in enumerate(walk):
        _rpdo(network, controlword, 900, mode=10)
        assert drive.state != expected  # RPDOs act at the next SYNC, not on arrival
        _sync(drive, network, 0.001 * (k + 1))
        assert drive.state == expected
    assert drive.applied_nm == pytest.approx(20.0)  # 90 % asked, clamped to 40 % of 50 N·m
    frames = {frame[0]: frame[1] for frame in _sync(drive, network, 0.004)}
    assert struct.unpack("<ih", frames[0x280 + NODE])[1] == 400  # torque actual, per mille
    _rpdo(network, 0x02, 0)  # quick stop from OPERATION ENABLED
    _sync(drive, network, 0.005)
    assert drive.state == 0x07 and drive.applied_nm == 0.0
    _rpdo(network, 0x00)  # disable voltage
    _sync(drive, network, 0.006)
    assert drive.state == 0x40


def test_no_torque_outside_cst() -> None:
    drive, network = _drive()
    _operational(drive, network)
    for k, controlword in enumerate((0x06, 0x07, 0x0F)):
        _rpdo(network, controlword, 100, mode=9)  # cyclic synchronous velocity: not this drive's
        _sync(drive, network, 0.001 * (k + 1))
    assert drive.state == 0x27 and drive.applied_nm == 0.0


@pytest.mark.parametrize(("option", "state"), [(1, 0x08), (2, 0x40), (3, 0x07), (0, 0x27)])
def test_no_rpdo_for_too_long_is_the_abort_connection_reaction_of_0x6007(option: int, state: int) -> None:
    drive, network = _drive()
    _operational(drive, network)
    drive.rpdo_timeout_s = 0.005
    drive.set(0x6007, option)
    for k, controlword in enumerate((0x06, 0x07, 0x0F)):
        _rpdo(network, controlword, 100, mode=10)
        _sync(drive, network, 0.001 * (k + 1))
    assert drive.state == 0x27
    frames = []
    for k in range(4, 12):  # silence: the last RPDO came at 3 ms
        frames += _sync(drive, network, 0.001 * k)
    assert drive.state == state
    emcy = [data for cob, data, _ in frames if cob == 0x80 + NODE]
    if option == 1:
        assert emcy == [struct.pack("<HB5s", 0x8250, 0x11, b"")]  # CiA 301 "RPDO timeout"
        assert drive.get(0x603F) == 0x8250
        _rpdo(network, 0x80)  # fault reset: the rising edge of bit 7
        _sync(drive, network, 0.012)
        assert drive.state == 0x40 and drive.get(0x603F) == 0
    else:
        assert emcy == []


# ---- canopen's BaseNode402 as the master, the real plant behind -------------------------------------
INCREMENTS = 65536  # 0x608F: increments per motor revolution (the load encoder alike)
PERIOD_S = 0.004


class EmulatedCia402:
    """Drives of nodes 1 and 2 in front of the paper plant, stepping it on each SYNC (harness)."""

    def __init__(self, channel: str) -> None:
        scenario = load_scenario(scenario_path("paper"))
        setup = plant_setup(scenario)
        self.plant = make_plant(scenario, setup)
        # Its twin, stepped with no torque: what the plant does by itself (gravity, springs, start
        # values), so that the test can tell the torque's effect from the plant's own motion.
        self.free = make_plant(scenario, setup)
        self.motor_angles: list[tuple[list[float], list[float]]] = []  # (driven, free) per SYNC
        self.ratios = list(setup.gear_ratio)
        self.network = FrameNetwork()
        self.drives = [Cia402Drive(node, self.network) for node in (1, 2)]
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.stop = threading.Event()
        self.syncs = 0
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _counts(self, i: int):
        v = self.plant.output_values()
        r, turn = self.ratios[i], INCREMENTS / (2 * math.pi)
        return lambda: (
            round(r * v[4 + i] * turn),
            round(r * v[6 + i] * turn),
            round(v[i] * turn),
            round(v[2 + i] * turn),
        )

    def _run(self) -> None:
        torques = [0.0, 0.0]
        while not self.stop.is_set():
            for can_id, data, remote in self.network.take():
                self.bus.send(
                    can.Message(
                        arbitration_id=can_id, data=data, is_remote_frame=remote, is_extended_id=False
                    )
                )
            message = self.bus.recv(0.001)
            if message is None:
                continue
            self.network.receive(message.arbitration_id, bytes(message.data), message.timestamp)
            if message.arbitration_id == 0x80:
                self.syncs += 1
                now_s = self.syncs * PERIOD_S
                # The step since the last SYNC ran with the torque applied then (u = r · motor torque).
                self.plant.step(PERIOD_S, [r * t for r, t in zip(self.ratios, torques, strict=True)])
                self.free.step(PERIOD_S, [0.0, 0.0])
                driven, free = self.plant.output_values(), self.free.output_values()
                self.motor_angles.append((driven[4:6], free[4:6]))
                torques = [drive.on_sync(now_s, self._counts(i)) for i, drive in enumerate(self.drives)]

    def __enter__(self) -> EmulatedCia402:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(5)
        self.bus.shutdown()
        self.plant.close()
        self.free.close()


@pytest.mark.slow
def test_canopen_basenode402_brings_the_emulated_drives_to_cst_and_torques_the_plant() -> None:
    channel = f"cia402-{uuid.uuid4().hex[:8]}"
    with EmulatedCia402(channel) as emulated:
        master = canopen.Network()
        master.connect(interface="virtual", channel=channel)
        heartbeat = None
        try:
            nodes = [BaseNode402(node, str(eds_path())) for node in (1, 2)]
            emergencies: list[tuple[int, int]] = []
            for node in nodes:
                master.add_node(node)
                node.emcy.add_callback(lambda error, n=node.id: emergencies.append((n, error.code)))
                node.nmt.state = "PRE-OPERATIONAL"
                node.sdo[0x6076].raw = 2000  # rated 2 N·m, so per mille = 2 mN·m
                node.sdo[0x1016][1].raw = (0x7F << 16) | 100  # watch the master's heartbeat: 100 ms
                node.setup_402_state_machine(read_pdos=True)
                node.nmt.state = "OPERATIONAL"
            heartbeat = master.send_periodic(0x77F, [0x05], 0.01)  # the master's own heartbeat
            # A 4 ms cycle: canopen's SYNC and PDO senders are Python threads, and BaseNode402 polls
            # in a busy loop; at 1 ms they starve each other on 2 cores (the drive does not mind).
            master.sync.start(PERIOD_S)
            for node in nodes:
                for number in (1, 2):
                    node.rpdo[number].start(PERIOD_S)  # BaseNode402 sends no synchronous RPDO by itself
            time.sleep(0.05)
            for node in nodes:
                node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
                node.state = "OPERATION ENABLED"
            reasons = [(d.state, d.fault_reason, d.emcy_sent) for d in emulated.drives]
            assert [node.state for node in nodes] == ["OPERATION ENABLED"] * 2, reasons
            start = len(emulated.motor_angles)
            nodes[0].rpdo["Target torque"].raw = 100  # +0.2 N·m
            nodes[1].rpdo["Target torque"].raw = -250  # -0.5 N·m
            time.sleep(0.4)
            torque_actual = [node.tpdo_values[0x6077] for node in nodes]
            (driven_0, free_0), (driven_1, free_1) = emulated.motor_angles[start], emulated.motor_angles[-1]
            # The torque's share of the motion: driven minus free (the same plant, no torque).
            moved = [(driven_1[i] - driven_0[i]) - (free_1[i] - free_0[i]) for i in (0, 1)]
            heartbeat.stop()  # the master falls silent: each drive must fault (0x6007 = 1)
            heartbeat = None
            time.sleep(0.5)
            states = [node.state for node in nodes]
        finally:
            if heartbeat is not None:
                heartbeat.stop()
            for node in nodes:
                for number in (1, 2):
                    node.rpdo[number].stop()
            master.sync.stop()
            master.disconnect()
    assert torque_actual == [100, -250]
    assert [d.applied_nm for d in emulated.drives] == [0.0, 0.0]  # faulted: torque off
    assert moved[0] > 0 > moved[1]  # each motor turned further the way its torque pushed
    assert states == ["FAULT", "FAULT"]
    assert sorted(emergencies) == [(1, 0x8130), (2, 0x8130)]  # CiA 301 heartbeat error


# ---- our master against a slave that is not ours ----------------------------------------------------
def _independent_cst_od() -> canopen.ObjectDictionary:
    """A CST drive's object dictionary written here from the CiA 402 / CiA 301 object lists, not from
    bridge/profiles/cia402/cia402_cst.eds, and unlike it: every PDO invalid and unmapped by default, so
    nothing works unless the master configures it."""
    from canopen.objectdictionary import ODRecord, ODVariable

    od = canopen.ObjectDictionary()

    def variable(name: str, index: int, sub: int, data_type: int, default: int = 0) -> ODVariable:
        var = ODVariable(name, index, sub)
        var.data_type, var.access_type, var.default, var.pdo_mappable = data_type, "rw", default, True
        return var

    for index, name, data_type, default in [
        (0x1000, "Device type", dt.UNSIGNED32, 0x00020192),
        (0x1001, "Error register", dt.UNSIGNED8, 0),
        (0x1006, "Communication cycle period", dt.UNSIGNED32, 0),
        (0x1007, "Synchronous window length", dt.UNSIGNED32, 0),
        (0x1017, "Producer heartbeat time", dt.UNSIGNED16, 0),
        (0x6040, "Controlword", dt.UNSIGNED16, 0),
        (0x6041, "Statusword", dt.UNSIGNED16, 0x40),
        (0x6060, "Modes of operation", dt.INTEGER8, 0),
        (0x6061, "Modes of operation display", dt.INTEGER8, 0),
        (0x6064, "Position actual value", dt.INTEGER32, 0),
        (0x606C, "Velocity actual value", dt.INTEGER32, 0),
        (0x6071, "Target torque", dt.INTEGER16, 0),
        (0x6072, "Max torque", dt.UNSIGNED16, 0),
        (0x6076, "Motor rated torque", dt.UNSIGNED32, 0),
        (0x6077, "Torque actual value", dt.INTEGER16, 0),
        (0x6502, "Supported drive modes", dt.UNSIGNED32, 0x0200),
    ]:
        od.add_object(variable(name, index, 0, data_type, default))
    for index, name in (
        (0x1016, "Consumer heartbeat time"),
        (0x60E4, "Additional position actual value"),
        (0x60E5, "Additional velocity actual value"),
    ):
        record = ODRecord(name, index)
        record.add_member(variable("Highest sub-index", index, 0, dt.UNSIGNED8, 1))
        record.add_member(variable(f"{name} 1", index, 1, dt.UNSIGNED32 if index == 0x1016 else dt.INTEGER32))
        od.add_object(record)
    for communication in (0x1400, 0x1800, 0x1801, 0x1802):
        record = ODRecord(f"PDO communication 0x{communication:04X}", communication)
        record.add_member(variable("Highest sub-index", communication, 0, dt.UNSIGNED8, 2))
        record.add_member(variable("COB-ID", communication, 1, dt.UNSIGNED32, 0x80000000))  # invalid
        record.add_member(variable("Transmission type", communication, 2, dt.UNSIGNED8, 0xFF))
        if communication >= 0x1800:  # a TPDO's: highest sub-index 5 (CiA 301), sub 4 reserved
            record[0].default = 5
            record.add_member(variable("Inhibit time", communication, 3, dt.UNSIGNED16))
            record.add_member(variable("Event timer", communication, 5, dt.UNSIGNED16))
        od.add_object(record)
        mapping = ODRecord(f"PDO mapping 0x{communication + 0x200:04X}", communication + 0x200)
        mapping.add_member(variable("Number of mapped objects", communication + 0x200, 0, dt.UNSIGNED8, 0))
        for sub in range(1, 9):
            mapping.add_member(variable(f"Mapped object {sub}", communication + 0x200, sub, dt.UNSIGNED32))
        od.add_object(mapping)
    return od


class IndependentSlave:
    """A CST drive written here: canopen's LocalNode (SDO server, NMT) on the independent object
    dictionary, and this test's own PDO packing and state transitions on SYNC."""

    #: (statusword, controlword) -> statusword: CiA 402's walk to OPERATION ENABLED, as this test reads it.
    TRANSITIONS: ClassVar[dict[tuple[int, int], int]] = {
        (0x40, 0x06): 0x21,
        (0x21, 0x07): 0x23,
        (0x23, 0x0F): 0x27,
        (0x27, 0x0F): 0x27,
    }

    def __init__(self, node: int) -> None:
        self.network = FrameNetwork()
        self.node = canopen.LocalNode(node, _independent_cst_od())
        self.network.add_node(self.node)
        self.node.nmt.send_command(0x81)
        self.node.nmt.send_command(0x80)
        self.id = node
        self.latched: bytes | None = None
        self.received_torques: list[int] = []

    def _raw(self, index: int, sub: int = 0) -> int:
        return (
            self.node.sdo[index].raw
            if sub == 0 and index not in (0x60E4, 0x60E5)
            else self.node.sdo[index][sub].raw
        )

    def _mapping(self, record: int) -> list[tuple[int, int, int]]:
        entries = [self.node.sdo[record][sub].raw for sub in range(1, self.node.sdo[record][0].raw + 1)]
        return [(e >> 16, (e >> 8) & 0xFF, e & 0xFF) for e in entries]

    def receive(self, can_id: int, data: bytes) -> list[tuple[int, bytes]]:
        self.network.receive(can_id, data)
        rpdo = self.node.sdo[0x1400][1].raw
        if can_id == rpdo & 0x7FF and not rpdo & 0x80000000 and self.node.nmt.state == "OPERATIONAL":
            self.latched = bytes(data)
        if can_id == 0x80:
            self.sync()
        return [(c, d) for c, d, _ in self.network.take()]

    def sync(self) -> None:
        if self.latched is not None:
            offset = 0
            for index, _sub, bits in self._mapping(0x1600):  # (sub-index 0 for these two objects)
                size = bits // 8
                value = int.from_bytes(self.latched[offset : offset + size], "little", signed=index == 0x6071)
                self.node.sdo[index].raw = value
                offset += size
            state = self.node.sdo[0x6041].raw
            self.node.sdo[0x6041].raw = self.TRANSITIONS.get((state, self.node.sdo[0x6040].raw), state)
            self.received_torques.append(self.node.sdo[0x6071].raw)
            self.latched = None
        self.node.sdo[0x6061].raw = self.node.sdo[0x6060].raw
        self.node.sdo[0x6064].raw = 1000 * self.id
        self.node.sdo[0x60E4][1].raw = 500 * self.id
        for number in range(3):
            cob_id = self.node.sdo[0x1800 + number][1].raw
            if cob_id & 0x80000000 or self.node.nmt.state != "OPERATIONAL":
                continue
            data = b"".join(
                bytes(self.node.get_data(index, sub))[: bits // 8]
                for index, sub, bits in self._mapping(0x1A00 + number)
            )
            self.network.send_message(cob_id & 0x7FF, data)


#: The TPDO mappings (0x1A00..0x1A02) and (transmission type, event timer) of 0x1800..0x1802 the
#: master must configure, written from docs/profiles.md#cia402's table.
MASTER_MAPPINGS = {
    "cst": (
        ([0x60410010, 0x60770010], [0x60640020, 0x60E40120], [0x606C0020, 0x60E50120]),
        ((255, 10), (1, 0), (1, 0)),
    ),
    "eds": (
        ([0x60410010, 0x60640020, 0x60610008], [0x606C0020, 0x60770010], [0x60E40120, 0x60E50120]),
        ((1, 0), (1, 0), (1, 0)),
    ),
}


@pytest.mark.parametrize("mapping", ["cst", "eds"])
def test_our_master_configures_and_drives_a_slave_that_is_not_ours(mapping: str) -> None:
    from bridge.cycle.assembly import make_controller_side

    scenario = load_scenario(scenario_path("paper")).with_overrides(
        **{"drive.profile": "cia402", "drive.cia402.pdo_mapping": mapping}
    )
    master = make_controller_side(scenario)
    slaves = {node: IndependentSlave(node) for node in (1, 2)}
    for slave in slaves.values():
        slave.network.take()  # boot-up

    def deliver(frames: list) -> list:
        answers = []
        for frame in frames:
            for node, slave in slaves.items():
                if frame.arbitration_id in (0x000, 0x080) or frame.arbitration_id & 0x7F == node:
                    answers += slave.receive(frame.arbitration_id, frame.data)
        return answers

    frames = master.startup_frames()  # each answer brings that drive's next download, the last NMT start
    while frames:
        frames = [back for can_id, data in deliver(frames) for back in master.on_frame(Frame(can_id, data))]
    assert master.ever_configured and master.sdo_aborts == []
    for node, slave in slaves.items():
        sdo = slave.node.sdo
        assert (sdo[0x6072].raw, sdo[0x6060].raw, sdo[0x1006].raw) == (1000, 10, 1000)
        ratio = master.gear_ratios[master.node_ids.index(node)]
        assert sdo[0x6076].raw == round(50.0 / ratio * 1000)  # the 50 N·m limit at the motor, mN·m
        entries, kinds = MASTER_MAPPINGS[mapping]
        for number in range(3):
            record = sdo[0x1A00 + number]
            assert [record[s].raw for s in range(1, record[0].raw + 1)] == entries[number]
            assert (sdo[0x1800 + number][2].raw, sdo[0x1800 + number][5].raw) == kinds[number]
            assert sdo[0x1800 + number][1].raw == 0x180 + 0x100 * number + node  # valid
        assert sdo[0x1400][1].raw == 0x200 + node
        assert slave.node.nmt.state == "OPERATIONAL"
    for slave in slaves.values():
        slave.sync()  # SYNC 0: the first TPDOs
    tpdos = [frame for slave in slaves.values() for frame in slave.network.take()]
    for _cycle in range(6):
        answers = []
        for can_id, data, _remote in tpdos:
            answers += master.on_frame(Frame(can_id, data))
        assert answers[-1].arbitration_id == 0x80  # the RPDOs, then SYNC
        tpdos = [(c, d, False) for c, d in deliver(answers)]
    assert [slave.node.sdo[0x6041].raw for slave in slaves.values()] == [0x27, 0x27]  # walked to OE
    u = master.record.column("u[1]")
    assert slaves[1].received_torques == [max(-1000, min(1000, round(v / 50.0 * 1000))) for v in u]


def _master_and_independent_slaves() -> tuple[Any, dict[int, IndependentSlave]]:
    from bridge.cycle.assembly import make_controller_side

    scenario = load_scenario(scenario_path("paper")).with_overrides(**{"drive.profile": "cia402"})
    slaves = {node: IndependentSlave(node) for node in (1, 2)}
    for slave in slaves.values():
        slave.network.take()  # boot-up
    return make_controller_side(scenario), slaves


def test_the_master_keeps_one_sdo_download_outstanding_per_drive_and_resends_only_that() -> None:
    # Seen on vcan0 in the VM: a master that sent the whole configuration at once, and again every
    # 0.5 s, overran a slow drive's receive queue; copies of the mapping procedure that came after
    # its last step left TPDO1 invalid, and the run stalled. Here every download is resent before
    # its answer comes (a drive slower than the resend timer): both copies reach the slave, both
    # answers the master.
    master, slaves = _master_and_independent_slaves()
    first = master.startup_frames()
    assert [frame.arbitration_id for frame in first] == [0x601, 0x602]  # one download per drive
    assert first[0].data[:4] == bytes([0x23, 0x00, 0x14, 0x01])  # 0x1400:01 = RPDO1 invalid: step one
    seen: dict[int, list[bytes]] = {1: [], 2: []}
    outstanding, starts = first, 0
    for _round in range(200):
        if not outstanding:
            break
        resent = [] if master.ever_configured else master.startup_frames()
        assert resent == [f for f in outstanding if f.arbitration_id != 0x000] or master.ever_configured
        answers = []
        for frame in outstanding + resent:
            if frame.arbitration_id == 0x000:
                starts += 1
            for node, slave in slaves.items():
                if frame.arbitration_id == 0x000 or frame.arbitration_id == 0x600 + node:
                    if frame.arbitration_id != 0x000:
                        seen[node].append(frame.data)
                    answers += slave.receive(frame.arbitration_id, frame.data)
        outstanding = [back for can_id, data in answers for back in master.on_frame(Frame(can_id, data))]
        per_node = [f.arbitration_id for f in outstanding if f.arbitration_id != 0x000]
        assert len(per_node) == len(set(per_node))  # never two downloads of one drive at once
    assert master.ever_configured and starts == 1 and master.sdo_aborts == []
    for node, slave in slaves.items():
        ratio = master.gear_ratios[master.node_ids.index(node)]
        expected = [_sdo_download(node, *write).data for write in master._configuration(node, ratio)]
        assert seen[node] == [data for data in expected for _copy in (1, 2)]  # in order, each twice
        sdo = slave.node.sdo
        assert [sdo[0x1800 + n][1].raw for n in range(3)] == [0x180 + node, 0x280 + node, 0x380 + node]
        assert sdo[0x1400][1].raw == 0x200 + node and slave.node.nmt.state == "OPERATIONAL"
    assert master.startup_frames() == [Frame(0x000, bytes([0x01, 0x00]))]  # only the start, should it be lost


def test_a_refused_sdo_download_is_reported_and_stays_outstanding() -> None:
    master, _slaves = _master_and_independent_slaves()
    first = master.startup_frames()
    request = first[0].data
    abort = bytes([0x80, request[1], request[2], request[3]]) + (0x06090030).to_bytes(4, "little")
    assert master.on_frame(Frame(0x581, abort)) == []
    assert master.sdo_aborts == [
        "node 1 refused the SDO download 0x1400:01 = 0x80000201 (abort code 0x06090030)"
    ]
    assert master.startup_frames() == first and not master.ever_configured


# ---- canopen's BaseNode402 against `fjr drive --profile cia402` in realtime --------------------------
def _basenode402_master(group: str) -> None:
    """(child, in the netns) canopen's own master on udp_multicast: configure, start, walk to CST,
    torque, then silence its heartbeat; prints what it saw, and keeps SYNC running until killed."""
    import json

    network = canopen.Network()
    network.connect(interface="udp_multicast", channel=group)
    nodes = [BaseNode402(node, str(eds_path())) for node in (1, 2)]
    emergencies: list[list[int]] = []
    for node in nodes:
        network.add_node(node)
        node.emcy.add_callback(lambda error, n=node.id: emergencies.append([n, error.code]))
        node.nmt.state = "PRE-OPERATIONAL"
        node.sdo[0x1016][1].raw = (0x7F << 16) | 100  # watch the master's heartbeat: 100 ms
        node.setup_402_state_machine(read_pdos=True)
        node.nmt.state = "OPERATIONAL"  # the drive host starts following SYNC
    heartbeat = network.send_periodic(0x77F, [0x05], 0.01)
    network.sync.start(0.002)
    for node in nodes:
        for number in (1, 2):
            node.rpdo[number].start(0.002)
    time.sleep(0.1)
    for node in nodes:
        node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
        node.state = "OPERATION ENABLED"
    result = {"enabled": [node.state for node in nodes]}
    nodes[0].rpdo["Target torque"].raw = 100
    nodes[1].rpdo["Target torque"].raw = -250
    time.sleep(0.3)
    result["torque_actual"] = [node.tpdo_values[0x6077] for node in nodes]
    heartbeat.stop()
    time.sleep(0.5)
    result["after_silence"] = [node.state for node in nodes]
    result["emergencies"] = sorted(emergencies)
    print(json.dumps(result), flush=True)
    time.sleep(30)  # SYNC goes on until the test ends this process


@pytest.mark.slow
def test_canopen_basenode402_drives_fjr_drive_in_realtime_following_its_sync(tmp_path: Path) -> None:
    import json

    from netns_util import NetnsUnavailableError, netns_popen, network_namespace

    scenario = load_scenario(scenario_path("paper")).with_overrides(
        **{"drive.profile": "cia402", "timing.lockstep_timeout_ms": 50.0}
    )
    scenario_file = tmp_path / "scenario.json"
    scenario_file.write_text(scenario.model_dump_json())
    try:
        namespace = network_namespace()
        name = namespace.__enter__()
    except NetnsUnavailableError as exc:
        pytest.skip(str(exc))
    group = "239.74.163.13"
    try:
        drive = netns_popen(
            name,
            [
                "-m", "bridge.cli", "drive", str(scenario_file), "--transport", "udp_multicast",
                "--channel", group, "--mode", "realtime", "--duration", "2", "--out", str(tmp_path / "drive"),
            ],
        )  # fmt: skip
        master = None
        try:
            time.sleep(3.0)  # the drive host is up and waits for its master
            master = netns_popen(name, [__file__, "basenode402-master", group])
            assert master.stdout is not None
            line = master.stdout.readline()
            assert line, master.communicate(timeout=10)[1][-3000:]
            result = json.loads(line)
            _out, drive_err = drive.communicate(timeout=60)
        finally:
            for process in (drive, master):
                if process is not None and process.poll() is None:
                    process.kill()
    finally:
        namespace.__exit__(None, None, None)
    assert result["enabled"] == ["OPERATION ENABLED"] * 2
    assert result["torque_actual"] == [100, -250]
    assert result["after_silence"] == ["FAULT", "FAULT"]
    assert result["emergencies"] == [[1, 0x8130], [2, 0x8130]]  # heartbeat error
    report = json.loads((tmp_path / "drive" / "drive.json").read_text())
    assert report["timing"]["clock"] == "the master's SYNC" and report["cycles"] == 2000
    # Faulted on purpose: the run says the drives were torque-off after they came up (exit 7).
    assert drive.returncode == 7 and "torque-off" in drive_err, drive_err[-2000:]


def _basenode402_one_node(group: str) -> None:
    """(child, in the netns) canopen's master starting node 1 alone: its TPDOs flow, the CiA 402
    walk into CST, torque; a pause longer than the RPDO timeout; fault reset, enable, torque again."""
    import json

    network = canopen.Network()
    network.connect(interface="udp_multicast", channel=group)
    node = BaseNode402(1, str(eds_path()))
    network.add_node(node)
    emergencies: list[int] = []
    node.emcy.add_callback(lambda error: emergencies.append(error.code))
    node.nmt.state = "PRE-OPERATIONAL"
    node.setup_402_state_machine(read_pdos=True)
    seen = {"tpdo": 0}
    node.tpdo[1].add_callback(lambda _map: seen.__setitem__("tpdo", seen["tpdo"] + 1))
    node.nmt.state = "OPERATIONAL"  # node 1 only: node 2 is never started
    network.sync.start(0.002)
    for number in (1, 2):
        node.rpdo[number].start(0.002)
    time.sleep(0.2)
    result: dict = {"tpdos_before_enable": seen["tpdo"], "state_before": node.state}
    node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
    node.state = "OPERATION ENABLED"
    node.rpdo["Target torque"].raw = 100
    time.sleep(0.3)
    result["torque"] = node.tpdo_values[0x6077]
    for number in (1, 2):
        node.rpdo[number].stop()  # the master pauses: no RPDO for longer than the drive allows
    time.sleep(0.3)
    result["after_pause"] = node.state
    result["emergencies"] = list(emergencies)
    for number in (1, 2):
        node.rpdo[number].start(0.002)
    node.rpdo["Target torque"].raw = -250
    node.state = "SWITCH ON DISABLED"  # the fault reset (controlword bit 7)
    node.state = "OPERATION ENABLED"
    time.sleep(0.3)
    result["again"] = node.state
    result["torque_again"] = node.tpdo_values[0x6077]
    print(json.dumps(result), flush=True)
    time.sleep(30)  # SYNC goes on until the test ends this process


@pytest.mark.slow
def test_fjr_drive_alone_serves_a_master_that_starts_one_node_and_waits_to_be_reset(tmp_path: Path) -> None:
    # `fjr drive --profile cia402` alone: each node on its own (node 1 started alone gets its TPDOs),
    # no RPDO watchdog before OPERATION ENABLED, and after a fault the drive waits for the master to
    # reset and enable it again; the process stays up until it is told to stop.
    import json

    from netns_util import NetnsUnavailableError, netns_popen, network_namespace

    scenario = load_scenario(scenario_path("paper")).with_overrides(
        **{"drive.profile": "cia402", "drive.watchdog_ms": 20.0}
    )
    scenario_file = tmp_path / "scenario.json"
    scenario_file.write_text(scenario.model_dump_json())
    try:
        namespace = network_namespace()
        name = namespace.__enter__()
    except NetnsUnavailableError as exc:
        pytest.skip(str(exc))
    group = "239.74.163.15"
    try:
        drive = netns_popen(
            name,
            [
                "-m", "bridge.cli", "drive", str(scenario_file), "--transport", "udp_multicast",
                "--channel", group, "--mode", "realtime", "--duration", "60",
                "--out", str(tmp_path / "drive"),
            ],
        )  # fmt: skip
        master = None
        try:
            time.sleep(3.0)
            master = netns_popen(name, [__file__, "basenode402-one-node", group])
            assert master.stdout is not None
            line = master.stdout.readline()
            assert line, master.communicate(timeout=10)[1][-3000:]
            result = json.loads(line)
            assert drive.poll() is None, "the drive process ended on its own"
            drive.send_signal(signal.SIGTERM)
            _out, drive_err = drive.communicate(timeout=60)
        finally:
            for process in (drive, master):
                if process is not None and process.poll() is None:
                    process.kill()
    finally:
        namespace.__exit__(None, None, None)
    assert result["tpdos_before_enable"] > 20 and result["state_before"] == "SWITCH ON DISABLED"
    assert result["torque"] == 100
    assert result["after_pause"] == "FAULT" and 0x8250 in result["emergencies"]  # RPDO timeout
    assert result["again"] == "OPERATION ENABLED" and result["torque_again"] == -250
    assert drive.returncode == 143, drive_err[-2000:]


if __name__ == "__main__":
    if sys.argv[1] == "basenode402-one-node":
        _basenode402_one_node(sys.argv[2])
    else:
        _basenode402_master(sys.argv[2])
