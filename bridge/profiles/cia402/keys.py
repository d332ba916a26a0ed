"""The ``cia402`` profile's Zenoh keys and which COB-IDs each end listens to."""

from __future__ import annotations

from bridge.transport.keymap import KEY_PREFIX, TableKeyMap, check_segment

ROLE_DRIVE = "drive"

#: CANopen's COB-IDs by function code, as the cia402 profile's Zenoh keys name them.
CANOPEN_FUNCTIONS = {
    0x080: "emcy", 0x180: "tpdo1", 0x280: "tpdo2", 0x380: "tpdo3", 0x200: "rpdo1", 0x300: "rpdo2",
    0x580: "sdo_tx", 0x600: "sdo_rx", 0x700: "heartbeat",
}  # fmt: skip


class Cia402KeyMap(TableKeyMap):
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
