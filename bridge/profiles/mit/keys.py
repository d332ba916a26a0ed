"""The ``mit`` profile's Zenoh keys and which ids each end listens to.

Commands go to each motor's id, ``fjr/<robot>/mit/n<id>/command``; every reply goes to the
master's id, ``fjr/<robot>/mit/master/reply`` (the motor's id is in the reply's byte 0).
"""

from __future__ import annotations

from bridge.transport.keymap import KEY_PREFIX, TableKeyMap, check_segment

ROLE_DRIVE = "drive"
MAX_ID = 0x7FF  # standard (11-bit) ids


class MitKeyMap(TableKeyMap):
    what = "an MIT-mode frame"

    def __init__(self, robot: str, master_id: int) -> None:
        robot = check_segment(robot, "robot name")
        prefix = f"{KEY_PREFIX}/{robot}/mit"
        table = {node: f"{prefix}/n{node}/command" for node in range(MAX_ID + 1) if node != master_id}
        table[master_id] = f"{prefix}/master/reply"
        super().__init__(robot, table)


def mit_receive_ids(role: str, motor_ids: list[int], link_ids: list[int], master_id: int) -> list[int]:
    """The drive end hears the frames to its motors and link encoders; the master its own id."""
    return [*motor_ids, *link_ids] if role == ROLE_DRIVE else [master_id]
