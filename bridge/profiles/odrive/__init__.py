"""The ``odrive`` profile: ODrive CANSimple (firmware 0.6, torque control) as the DBC ODrive
publishes defines it (shipped in the ``odrive-can`` package). Per joint a motor axis and a link
encoder node; no Sync, no counters or CRC (docs/profiles.md#odrive)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

from pydantic import Field, PositiveFloat

from bridge.protocol.profiles import DriveProfile, ProfileOptions

#: Every how long an axis sends its Heartbeat: ODrive's default ``heartbeat_msg_rate_ms`` (100).
HEARTBEAT_PERIOD_S = 0.1
#: The same in cycles at 1 kHz (the bus load's default).
HEARTBEAT_CYCLES = 100


def heartbeat_cycles(step_s: float) -> int:
    """Every how many cycles of ``step_s`` the drive end sends each axis's Heartbeat (100 ms)."""
    return max(1, round(HEARTBEAT_PERIOD_S / step_s))


class OdriveOptions(ProfileOptions):
    """``[drive.odrive]``."""

    link_encoder_node_ids: list[int] | None = Field(
        None,
        description="the ODrive node per joint whose encoder gives the link angle (one axis has one "
        "encoder); distinct ids 0..62 apart from drive.node_ids; default node id + 16",
    )
    torque_constant_nm_per_a: PositiveFloat = Field(
        0.08, description="motor torque per ampere; the current limit is torque limit / r / this"
    )


def link_nodes(drive: Any) -> list[int]:
    """The link encoder node of each joint."""
    options = PROFILE.options_of(drive)
    assert isinstance(options, OdriveOptions)
    if options.link_encoder_node_ids is not None:
        return list(options.link_encoder_node_ids)
    return [node + 16 for node in drive.node_ids]


class OdriveProfile(DriveProfile):
    name: ClassVar[str] = "odrive"
    protocol: ClassVar[str] = "ODrive CANSimple, firmware 0.6 (torque control)"
    status: ClassVar[str] = (
        "runs end to end (drive.profile = 'odrive'); odrive-can's ODriveCAN drives the axes in tests; "
        "[faults]: commands and controller stalls, lockstep"
    )
    options = OdriveOptions
    drive_keys: ClassVar[dict[str, str]] = {
        "link_encoder_node_ids": "link_encoder_node_ids",
        "torque_constant_nm_per_a": "torque_constant_nm_per_a",
    }
    order: ClassVar[int] = 1
    docs: ClassVar[str] = "docs/profiles.md#odrive"

    def source(self) -> Path:
        from .codec import dbc_path

        return dbc_path()

    def check(self, drive: Any, options: Any) -> None:
        links = link_nodes(drive)
        if len(links) != len(drive.node_ids):
            raise ValueError(
                f"link_encoder_node_ids: expected one per joint ({len(drive.node_ids)}), found {len(links)}"
            )
        clash = sorted(set(links) & set(drive.node_ids))
        if clash or len(set(links)) != len(links) or not all(0 <= node <= 62 for node in links):
            raise ValueError(
                f"link_encoder_node_ids: expected distinct ODrive node ids 0..62 apart from node_ids, "
                f"found {links}"
            )

    def drive_side(
        self, scenario: Any, plant: Any, setup: Any, config: Any, codec: Any, disturbance: Any
    ) -> Any:
        from .sides import OdriveDriveSide

        options = self.options_of(scenario.drive)
        return OdriveDriveSide(
            plant,
            codec,
            config,
            list(setup.gear_ratio),
            link_nodes(scenario.drive),
            options.torque_constant_nm_per_a,
            disturbance,
        )

    def controller_side(
        self, scenario: Any, controller: Any, codec: Any, gear_ratio: list[float], record_theta: bool
    ) -> Any:
        from .sides import OdriveControllerSide

        drive = scenario.drive
        return OdriveControllerSide(
            controller,
            codec,
            drive.node_ids,
            scenario.timing.step_s,
            drive.torque_limit_nm,
            list(gear_ratio),
            link_nodes(drive),
            self.options_of(drive).torque_constant_nm_per_a,
            record_theta=record_theta,
        )

    def frame_decoder(self, scenario: Any) -> Any:
        from .decode import OdriveDecoder

        return OdriveDecoder()

    def key_map(self, scenario: Any) -> Any:
        from .keys import OdriveKeyMap

        return OdriveKeyMap(scenario.transport.zenoh.robot)

    def receive_ids(self, scenario: Any, role: str) -> list[int]:
        from .keys import odrive_receive_ids

        return odrive_receive_ids(role, scenario.drive.node_ids, link_nodes(scenario.drive))

    def closing_ids(self, scenario: Any) -> list[int]:
        # No Sync: the encoder estimate of the last joint's link node ends a cycle.
        from .codec import OdriveCodec

        return [OdriveCodec().arbitration_id(link_nodes(scenario.drive)[-1], "Get_Encoder_Estimates")]

    def bus_load(self, scenario: Any) -> Any:
        step_s = scenario.timing.step_s
        return odrive_bus_load(
            scenario.n_joint,
            1.0 / step_s,
            bitrate=scenario.transport.bitrate,
            heartbeat_cycles=heartbeat_cycles(step_s),
        )


def odrive_bus_load(
    n_joints: int,
    rate_hz: float,
    bitrate: int = 1_000_000,
    heartbeat_cycles: int = HEARTBEAT_CYCLES,
    worst_case: bool = True,
) -> Any:
    """Bus load of the ``odrive`` profile (classic CAN): per cycle Get_Encoder_Estimates of the motor
    axis and of the link encoder node of each joint and one Set_Input_Torque per joint; a Heartbeat per
    joint every ``heartbeat_cycles``. The DLCs are those of ODrive's DBC."""
    from bridge.protocol.busload import classic_bus_load

    from .codec import OdriveCodec

    codec = OdriveCodec()
    schedule = [
        ("Get_Encoder_Estimates", codec.dlc("Get_Encoder_Estimates"), 2.0 * n_joints),
        ("Set_Input_Torque", codec.dlc("Set_Input_Torque"), float(n_joints)),
        ("Heartbeat", codec.dlc("Heartbeat"), n_joints / heartbeat_cycles if heartbeat_cycles else 0.0),
    ]
    return classic_bus_load(schedule, n_joints, rate_hz, bitrate, worst_case, "odrive")


PROFILE = OdriveProfile()
