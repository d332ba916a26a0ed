"""The ``cia402`` profile: CANopen CiA 402 cyclic synchronous torque, the object dictionary as
``cia402_cst.eds`` (in this folder) defines it; the controller host is the CANopen master
(docs/profiles.md#cia402)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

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
    pdo_mapping: Literal["cst", "eds"] = Field(
        "cst",
        description="the TPDO mapping the master configures: 'cst' (what a CST installation of "
        "flexible joints maps: TPDO1 statusword + torque actual event-driven, on a change of state "
        "and every status_timer_ms; TPDO2 motor + load position and TPDO3 motor + load velocity "
        "every SYNC) or 'eds' (the EDS's own mapping, three TPDOs every SYNC: 99.5 % of 1 Mbit/s "
        "for two joints at 1 kHz)",
    )
    status_timer_ms: Annotated[int, Field(ge=1, le=65535)] = Field(
        10,
        description="'cst' mapping: the event timer of TPDO1 (0x1800:05): the statusword and torque "
        "actual go out at least every this many ms, and at once on a change of state",
    )

    def layout(self) -> Any:
        from .sides import pdo_layout

        return pdo_layout(self.pdo_mapping, self.status_timer_ms)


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

        layout = self.options_of(scenario.drive).layout()
        return Cia402DriveSide(plant, codec, config, list(setup.gear_ratio), disturbance, layout)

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
            layout=self.options_of(drive).layout(),
        )

    def frame_decoder(self, scenario: Any) -> Any:
        from .decode import Cia402Decoder

        return Cia402Decoder(self.options_of(scenario.drive).layout())

    def key_map(self, scenario: Any) -> Any:
        from .keys import Cia402KeyMap

        return Cia402KeyMap(scenario.transport.zenoh.robot)

    def receive_ids(self, scenario: Any, role: str) -> list[int]:
        from .keys import cia402_receive_ids

        return cia402_receive_ids(role, scenario.drive.node_ids)

    def closing_ids(self, scenario: Any) -> list[int]:
        return [0x380 + scenario.drive.node_ids[-1]]  # the last drive's TPDO3 ends its cycle

    def bus_load(self, scenario: Any) -> Any:
        options = self.options_of(scenario.drive)
        return cia402_bus_load(
            scenario.n_joint,
            1.0 / scenario.timing.step_s,
            bitrate=scenario.transport.bitrate,
            pdo_mapping=options.pdo_mapping,
            status_timer_ms=options.status_timer_ms,
        )


def cia402_bus_load(
    n_joints: int,
    rate_hz: float,
    bitrate: int = 1_000_000,
    worst_case: bool = True,
    pdo_mapping: str = "cst",
    status_timer_ms: int = 10,
) -> Any:
    """Bus load of the ``cia402`` profile (classic CAN) with the mapping the master configures:
    per drive its three TPDOs at their rates ('cst': 4 bytes every ``status_timer_ms``, 8 and 8
    every SYNC; 'eds': 7, 6 and 8 every SYNC) and RPDO1 (controlword, target torque: 4 bytes); one
    SYNC (no data) a cycle."""
    from bridge.protocol.busload import classic_bus_load

    from .sides import pdo_layout

    schedule = [
        *pdo_layout(pdo_mapping, status_timer_ms).schedule(n_joints, 1.0 / rate_hz),
        ("RPDO1", 4, float(n_joints)),
        ("SYNC", 0, 1.0),
    ]
    return classic_bus_load(schedule, n_joints, rate_hz, bitrate, worst_case, "cia402")


PROFILE = Cia402Profile()
