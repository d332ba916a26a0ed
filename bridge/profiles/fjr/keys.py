"""The ``fjr`` protocol's Zenoh keys and which ids each end listens to.

Zenoh keys (docs/transport.md): ``fjr/<robot>/n<node>/<message>`` for per-node messages, e.g.
``fjr/arm/n1/torque_command``, and ``fjr/<robot>/all/sync`` for the broadcast Sync. The payload is
the frame's data bytes, identical to CAN, so a gateway forwards 1:1.
"""

from __future__ import annotations

import re

from bridge.protocol import layout
from bridge.transport.keymap import KEY_PREFIX, TableKeyMap, check_segment

ROLE_DRIVE = "drive"


def _snake(name: str) -> str:
    # FeedbackLink -> feedback_link, FeedbackFD -> feedback_fd (an acronym stays one word).
    return re.sub(r"(?<=[a-z0-9])(?=[A-Z])", "_", name).lower()


class DriveKeyMap(TableKeyMap):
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
