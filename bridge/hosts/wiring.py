"""Which transport each side opens, from the scenario, and the drive protocol's Zenoh key layout.

Zenoh keys (docs/transport.md): ``fjr/<robot>/n<node>/<message>`` for per-node messages, e.g.
``fjr/arm/n1/torque_command``, and ``fjr/<robot>/all/sync`` for the broadcast Sync. The payload is
the frame's data bytes, identical to CAN, so a gateway forwards 1:1.
"""

from __future__ import annotations

import re
from typing import Any

from bridge.protocol import layout
from bridge.scenario import Scenario
from bridge.transport import Transport, open_transport
from bridge.transport.keymap import KEY_PREFIX, check_segment

ROLE_DRIVE = "drive"
ROLE_CONTROLLER = "controller"

#: Where the drive side listens and the controller connects when the scenario names no endpoint,
#: so ``fjr drive S`` and ``fjr controller S`` started by hand meet (Zenoh's usual port, loopback
#: only). ``fjr run`` instead gives each run a free port of its own.
DEFAULT_ZENOH_ENDPOINT = "tcp/127.0.0.1:7447"


def _snake(name: str) -> str:
    # FeedbackLink -> feedback_link, FeedbackFD -> feedback_fd (an acronym stays one word).
    return re.sub(r"(?<=[a-z0-9])(?=[A-Z])", "_", name).lower()


class _TableKeyMap:
    """A key map as a table built once: arbitration id ↔ Zenoh key, both ways."""

    what = "message"  # what an id that is not in the table is not

    def __init__(self, robot: str, key_by_id: dict[int, str]) -> None:
        self.robot = robot
        self._key_by_id = key_by_id
        self._id_by_key = {key: arbitration_id for arbitration_id, key in key_by_id.items()}

    def key_for(self, arbitration_id: int) -> str:
        try:
            return self._key_by_id[arbitration_id]
        except KeyError:
            raise KeyError(f"arbitration id 0x{arbitration_id:03x} is not {self.what}") from None

    def arbitration_id_for(self, key: str) -> int:
        return self._id_by_key[key]

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.robot!r})"


class DriveKeyMap(_TableKeyMap):
    """Arbitration id ↔ ``fjr/<robot>/<n<node>|all>/<message>`` for every message of the DBC."""

    what = "a drive-protocol message"

    def __init__(self, robot: str) -> None:
        robot = check_segment(robot, "robot name")
        table: dict[int, str] = {}
        for spec in layout.MESSAGE_SPECS:
            for node in layout.node_ids_of(spec):
                where = "all" if spec.function_code == layout.SYNC_FUNCTION else f"n{node}"
                table[spec.arbitration_id(node)] = f"{KEY_PREFIX}/{robot}/{where}/{_snake(spec.name)}"
        super().__init__(robot, table)


class OdriveKeyMap(_TableKeyMap):
    """The ``odrive`` profile's ids ↔ ``fjr/<robot>/odrive/n<node>/<command>`` (every command of
    ODrive's DBC, nodes 0..62), e.g. ``fjr/arm/odrive/n1/set_input_torque``."""

    what = "an ODrive CANSimple message"

    def __init__(self, robot: str) -> None:
        from bridge.protocol.odrive import MAX_NODE, OdriveCodec

        robot = check_segment(robot, "robot name")
        codec = OdriveCodec()
        table = {
            codec.arbitration_id(node, name): f"{KEY_PREFIX}/{robot}/odrive/n{node}/{name.lower()}"
            for node in range(MAX_NODE + 1)
            for name in codec.names
        }
        super().__init__(robot, table)


#: CANopen's COB-IDs by function code, as the cia402 profile's Zenoh keys name them.
CANOPEN_FUNCTIONS = {
    0x080: "emcy", 0x180: "tpdo1", 0x280: "tpdo2", 0x380: "tpdo3", 0x200: "rpdo1", 0x300: "rpdo2",
    0x580: "sdo_tx", 0x600: "sdo_rx", 0x700: "heartbeat",
}  # fmt: skip


class Cia402KeyMap(_TableKeyMap):
    """The ``cia402`` profile's COB-IDs ↔ ``fjr/<robot>/cia402/<n<node>|all>/<object>``, e.g.
    ``fjr/arm/cia402/n1/rpdo1``, ``fjr/arm/cia402/all/sync`` (nodes 1..127)."""

    what = "a CANopen object of the profile"

    def __init__(self, robot: str) -> None:
        robot = check_segment(robot, "robot name")
        prefix = f"{KEY_PREFIX}/{robot}/cia402"
        table = {0x000: f"{prefix}/all/nmt", 0x080: f"{prefix}/all/sync"}
        for function, name in CANOPEN_FUNCTIONS.items():
            for node in range(1, 128):
                table[function + node] = f"{prefix}/n{node}/{name}"
        super().__init__(robot, table)


def cia402_receive_ids(role: str, node_ids: list[int]) -> list[int]:
    """The drive end hears NMT, SYNC, its RPDOs, SDO requests and any node's heartbeat (its consumer
    heartbeat, 0x1016, may name any node: the master's); the master the drives' objects."""
    if role == ROLE_DRIVE:
        heartbeats = [0x700 + node for node in range(1, 128) if node not in node_ids]
        own = [base + node for base in (0x200, 0x300, 0x600) for node in node_ids]
        return [0x000, 0x080, *own, *heartbeats]
    return [base + node for base in (0x080, 0x180, 0x280, 0x380, 0x580, 0x700) for node in node_ids]


def key_map_for(scenario: Scenario) -> Any:
    """The Zenoh key map of the scenario's drive profile."""
    robot = scenario.transport.zenoh.robot
    profile = scenario.drive.profile
    if profile == "odrive":
        return OdriveKeyMap(robot)
    if profile == "cia402":
        return Cia402KeyMap(robot)
    return DriveKeyMap(robot)


def profile_receive_ids(scenario: Scenario, role: str) -> list[int]:
    """The ids ``role`` listens to in the scenario's drive profile."""
    drive = scenario.drive
    if drive.profile == "odrive":
        return odrive_receive_ids(role, drive.node_ids, drive.link_nodes)
    if drive.profile == "cia402":
        return cia402_receive_ids(role, drive.node_ids)
    return receive_ids(role, drive.node_ids, drive.feedback_layout)


#: What each end of the odrive profile listens to: the controller's commands, the axes' messages.
ODRIVE_TO_DRIVE = (
    "Set_Controller_Mode",
    "Set_Limits",
    "Set_Axis_State",
    "Set_Input_Torque",
    "Estop",
    "Clear_Errors",
)


def odrive_receive_ids(role: str, node_ids: list[int], link_nodes: list[int]) -> list[int]:
    from bridge.protocol.odrive import OdriveCodec

    codec = OdriveCodec()
    if role == ROLE_DRIVE:
        return [codec.arbitration_id(node, name) for node in node_ids for name in ODRIVE_TO_DRIVE]
    estimates = [codec.arbitration_id(node, "Get_Encoder_Estimates") for node in [*node_ids, *link_nodes]]
    return estimates + [codec.arbitration_id(node, "Heartbeat") for node in node_ids]


_FEEDBACK_SPECS = {
    "compact": [layout.FEEDBACK_COMPACT],
    "split": [layout.FEEDBACK_LINK, layout.FEEDBACK_MOTOR],
    "fd": [layout.FEEDBACK_FD],
}


def receive_ids(role: str, node_ids: list[int], feedback_layout: str = "compact") -> list[int]:
    """Arbitration ids a side listens to (the other side's messages for the configured nodes)."""
    if role == ROLE_DRIVE:
        specs = [layout.TORQUE_COMMAND, layout.TORQUE_LIMIT_CONFIG]
        ids = []
    else:
        specs = [
            *_FEEDBACK_SPECS[feedback_layout],
            layout.DRIVE_STATUS,
            layout.DRIVE_COUNTERS,
            layout.TORQUE_LIMIT_ACK,
        ]
        ids = [layout.SYNC.arbitration_id(0)]
    return ids + [spec.arbitration_id(node) for spec in specs for node in node_ids]


def zenoh_endpoints(scenario: Scenario, role: str) -> list[str]:
    """Peer mode: the endpoints the drive listens on, or the controller connects to."""
    zenoh = scenario.transport.zenoh
    if role == ROLE_DRIVE:
        return list(zenoh.listen or [DEFAULT_ZENOH_ENDPOINT])
    return list(zenoh.connect or zenoh.listen or [DEFAULT_ZENOH_ENDPOINT])


def open_for_role(scenario: Scenario, role: str, **extra: Any) -> Transport:
    """Open the scenario's transport for ``role`` (``drive`` or ``controller``)."""
    spec = scenario.transport
    ids = profile_receive_ids(scenario, role)
    if spec.kind == "zenoh":
        zenoh = spec.zenoh
        options: dict[str, Any] = {
            "role": role,
            "mode": zenoh.mode,
            "key_map": key_map_for(scenario),
            "receive_ids": ids,
        }
        if zenoh.mode == "peer" and role == ROLE_DRIVE:
            options["listen"] = zenoh_endpoints(scenario, role)
        elif zenoh.mode == "peer":
            options["connect"] = zenoh_endpoints(scenario, role)
        else:
            options["connect"] = zenoh.connect
        options.update(spec.options)
        options.update(extra)
        return open_transport("zenoh", zenoh.robot, **options)
    options = {"fd": scenario.drive.fd, "receive_ids": ids, **spec.options, **extra}
    return open_transport(spec.kind, spec.channel, **options)
