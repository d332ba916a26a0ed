"""The ``fjr`` profile: the project's own drive protocol (bridge/protocol/fjr_drive.dbc; CAN and
CAN FD frames with a CRC-8 and an alive counter, a Sync from the drives).

Its two ends are the core's own cycle (bridge.cycle.drive_side.DriveSide and
bridge.cycle.controller_side.ControllerSide), which the other profiles adapt; this package is
what registers it as a profile like the others.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar, Literal

from bridge.protocol.profiles import DriveProfile


class FjrProfile(DriveProfile):
    name: ClassVar[str] = "fjr"
    protocol: ClassVar[str] = "fjr-hil drive protocol (CAN / CAN FD, CRC-8 + alive counter)"
    status: ClassVar[str] = "runs end to end over every transport"
    fault_detection: ClassVar[Literal["counters", "commands"]] = "counters"
    order: ClassVar[int] = 0
    docs: ClassVar[str] = "docs/protocol.md"

    def source(self) -> Path:
        from bridge.protocol import dbc

        return dbc.dbc_path()

    def drive_side(
        self, scenario: Any, plant: Any, setup: Any, config: Any, codec: Any, disturbance: Any
    ) -> Any:
        from bridge.cycle.drive_side import DriveSide

        return DriveSide(plant, codec, config, disturbance)

    def controller_side(
        self, scenario: Any, controller: Any, codec: Any, gear_ratio: list[float], record_theta: bool
    ) -> Any:
        from bridge.cycle.controller_side import ControllerSide

        drive = scenario.drive
        return ControllerSide(
            controller,
            codec,
            drive.node_ids,
            scenario.timing.step_s,
            drive.torque_limit_nm,
            record_theta=record_theta,
            reset_faults=drive.reset_faults,
        )

    def key_map(self, scenario: Any) -> Any:
        from .keys import DriveKeyMap

        return DriveKeyMap(scenario.transport.zenoh.robot)

    def receive_ids(self, scenario: Any, role: str) -> list[int]:
        from .keys import receive_ids

        return receive_ids(role, scenario.drive.node_ids, scenario.drive.feedback_layout)

    def closing_ids(self, scenario: Any) -> list[int]:
        from bridge.protocol import layout

        return [layout.SYNC.arbitration_id(0)]

    def bus_load(self, scenario: Any) -> Any:
        from bridge.protocol.busload import bus_load

        return bus_load(
            scenario.n_joint,
            1.0 / scenario.timing.step_s,
            bitrate=scenario.transport.bitrate,
            feedback_layout=scenario.drive.feedback_layout,
            data_bitrate=scenario.transport.data_bitrate,
            status_divider=scenario.drive.status_divider,
        )


PROFILE = FjrProfile()
