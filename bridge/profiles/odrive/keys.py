"""The ``odrive`` profile's Zenoh keys and which ids each end listens to."""

from __future__ import annotations

from bridge.transport.keymap import KEY_PREFIX, TableKeyMap, check_segment

from .codec import MAX_NODE, OdriveCodec

ROLE_DRIVE = "drive"

#: What each end of the odrive profile listens to: the controller's commands, the axes' messages.
ODRIVE_TO_DRIVE = (
    "Set_Controller_Mode",
    "Set_Limits",
    "Set_Axis_State",
    "Set_Input_Torque",
    "Estop",
    "Clear_Errors",
)


class OdriveKeyMap(TableKeyMap):
    """The ``odrive`` profile's ids ↔ ``fjr/<robot>/odrive/n<node>/<command>`` (every command of
    ODrive's DBC, nodes 0..62), e.g. ``fjr/arm/odrive/n1/set_input_torque``."""

    what = "an ODrive CANSimple message"

    def __init__(self, robot: str) -> None:
        robot = check_segment(robot, "robot name")
        codec = OdriveCodec()
        table = {
            codec.arbitration_id(node, name): f"{KEY_PREFIX}/{robot}/odrive/n{node}/{name.lower()}"
            for node in range(MAX_NODE + 1)
            for name in codec.names
        }
        super().__init__(robot, table)


#: The queries (remote frames) an emulated axis answers, as a real ODrive answers every Get_*.
ODRIVE_QUERIES = ("Heartbeat", "Get_Encoder_Estimates", "Get_Torques", "Get_Error")


def odrive_receive_ids(role: str, node_ids: list[int], link_nodes: list[int]) -> list[int]:
    codec = OdriveCodec()
    if role == ROLE_DRIVE:
        names = (*ODRIVE_TO_DRIVE, *ODRIVE_QUERIES)
        return [codec.arbitration_id(node, name) for node in node_ids for name in names]
    estimates = [codec.arbitration_id(node, "Get_Encoder_Estimates") for node in [*node_ids, *link_nodes]]
    # ... and the answers to every query an axis answers (a master on the far side of a gateway
    # asks; this project's controller host ignores them).
    answers = [name for name in ODRIVE_QUERIES if name != "Get_Encoder_Estimates"]
    return estimates + [codec.arbitration_id(node, name) for node in node_ids for name in answers]
