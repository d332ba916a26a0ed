"""The ``cia402`` profile: CANopen CiA 402 cyclic synchronous torque, the object dictionary as
``cia402_cst.eds`` (in this folder) defines it; the controller host is the CANopen master
(docs/profiles.md#cia402)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, ClassVar

from pydantic import Field

from bridge.protocol.profiles import DriveProfile, ProfileOptions


class Cia402Options(ProfileOptions):
    """``[drive.cia402]``."""

    sync_window_us: Annotated[float, Field(ge=0, le=1_000_000)] = Field(
        0.0,
        description="a CANopen object (0x1007): the master writes it; a drive in OPERATION ENABLED that "
        "gets no SYNC within the cycle period + this faults (EMCY 0x8100, the 0x6007 reaction); "
        "0: not checked",
    )


class Cia402Profile(DriveProfile):
    name: ClassVar[str] = "cia402"
    protocol: ClassVar[str] = "CANopen CiA 402, cyclic synchronous torque"
    status: ClassVar[str] = (
        "runs end to end (drive.profile = 'cia402'; the controller host is the CANopen master); "
        "canopen's BaseNode402 drives the drives in tests; "
        "[faults]: commands and controller stalls, lockstep"
    )
    options = Cia402Options
    drive_keys: ClassVar[dict[str, str]] = {"sync_window_us": "sync_window_us"}
    order: ClassVar[int] = 2
    docs: ClassVar[str] = "docs/profiles.md#cia402"

    def source(self) -> Path:
        from .objects import eds_path

        return eds_path()

    def drive_side(
        self, scenario: Any, plant: Any, setup: Any, config: Any, codec: Any, disturbance: Any
    ) -> Any:
        from .sides import Cia402DriveSide

        return Cia402DriveSide(plant, codec, config, list(setup.gear_ratio), disturbance)

    def controller_side(
        self, scenario: Any, controller: Any, codec: Any, gear_ratio: list[float], record_theta: bool
    ) -> Any:
        from .sides import Cia402ControllerSide

        drive = scenario.drive
        return Cia402ControllerSide(
            controller,
            codec,
            drive.node_ids,
            scenario.timing.step_s,
            drive.torque_limit_nm,
            list(gear_ratio),
            record_theta=record_theta,
            sync_window_us=self.options_of(drive).sync_window_us,
        )

    def key_map(self, scenario: Any) -> Any:
        from .keys import Cia402KeyMap

        return Cia402KeyMap(scenario.transport.zenoh.robot)

    def receive_ids(self, scenario: Any, role: str) -> list[int]:
        from .keys import cia402_receive_ids

        return cia402_receive_ids(role, scenario.drive.node_ids)

    def closing_ids(self, scenario: Any) -> list[int]:
        return [0x380 + scenario.drive.node_ids[-1]]  # the last drive's TPDO3 ends its cycle

    def bus_load(self, scenario: Any) -> Any:
        return cia402_bus_load(
            scenario.n_joint, 1.0 / scenario.timing.step_s, bitrate=scenario.transport.bitrate
        )


def cia402_bus_load(
    n_joints: int, rate_hz: float, bitrate: int = 1_000_000, worst_case: bool = True
) -> Any:
    """Bus load of the ``cia402`` profile (classic CAN) with the EDS's PDO mapping: per cycle and
    drive TPDO1 (statusword, position, mode: 7 bytes), TPDO2 (velocity, torque: 6), TPDO3 (load
    position and velocity: 8) and RPDO1 (controlword, target torque: 4); one SYNC (no data)."""
    from bridge.protocol.busload import classic_bus_load

    schedule = [
        ("TPDO1", 7, float(n_joints)),
        ("TPDO2", 6, float(n_joints)),
        ("TPDO3", 8, float(n_joints)),
        ("RPDO1", 4, float(n_joints)),
        ("SYNC", 0, 1.0),
    ]
    return classic_bus_load(schedule, n_joints, rate_hz, bitrate, worst_case, "cia402")


PROFILE = Cia402Profile()
