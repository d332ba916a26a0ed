"""The smallest complete fjr-hil drive profile: ``drive.profile = "example"``.

It speaks the fjr protocol's frames (so it can reuse the core's two cycle ends) under its own name,
Zenoh keys and options table ``[drive.example]``. A profile with frames of its own subclasses
bridge.cycle.drive_side.DriveSide and bridge.cycle.controller_side.ControllerSide instead, as
bridge/profiles/mit/ does.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

from pydantic import Field

from bridge.protocol.profiles import DriveProfile, ProfileOptions


class ExampleOptions(ProfileOptions):
    """``[drive.example]``: validated like every scenario table (unknown keys are errors)."""

    key_segment: str = Field("example", description="the Zenoh key segment after the robot's name")


class ExampleProfile(DriveProfile):
    name: ClassVar[str] = "example"
    protocol: ClassVar[str] = "the fjr frames under another name (an example plug-in)"
    status: ClassVar[str] = "an example: docs/profiles.md, 'Writing a profile'"
    options = ExampleOptions
    fault_detection: ClassVar[str] = "counters"  # the fjr frames carry counters and CRCs

    def source(self) -> Path:
        from bridge.protocol.dbc import dbc_path

        return dbc_path()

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
        )

    def key_map(self, scenario: Any) -> Any:
        from bridge.protocol import layout
        from bridge.transport.keymap import KEY_PREFIX, TableKeyMap

        robot = scenario.transport.zenoh.robot
        segment = self.options_of(scenario.drive).key_segment
        table = {
            spec.arbitration_id(node): f"{KEY_PREFIX}/{robot}/{segment}/{spec.name.lower()}/{node}"
            for spec in layout.MESSAGE_SPECS
            for node in layout.node_ids_of(spec)
        }
        return TableKeyMap(robot, table)

    def receive_ids(self, scenario: Any, role: str) -> list[int]:
        from bridge.protocol import layout

        nodes = scenario.drive.node_ids
        if role == "drive":
            return [
                spec.arbitration_id(n)
                for spec in (layout.TORQUE_COMMAND, layout.TORQUE_LIMIT_CONFIG)
                for n in nodes
            ]
        feedback = (
            layout.FEEDBACK_COMPACT,
            layout.DRIVE_STATUS,
            layout.DRIVE_COUNTERS,
            layout.TORQUE_LIMIT_ACK,
        )
        return [layout.SYNC.arbitration_id(0)] + [spec.arbitration_id(n) for spec in feedback for n in nodes]

    def closing_ids(self, scenario: Any) -> list[int]:
        from bridge.protocol import layout

        return [layout.SYNC.arbitration_id(0)]

    def bus_load(self, scenario: Any) -> Any:
        from bridge.protocol.busload import bus_load

        return bus_load(scenario.n_joint, 1.0 / scenario.timing.step_s, bitrate=scenario.transport.bitrate)


PROFILE = ExampleProfile()
