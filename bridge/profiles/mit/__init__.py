"""The ``mit`` profile: MIT mode (Ben Katz's Mini Cheetah firmware; CubeMars AK, T-Motor, Damiao in
MIT mode). Torque mode: kp = kd = 0 and the feed-forward torque. Per joint a motor id and a link
encoder id (one MIT frame carries one encoder); no Sync, no counters or CRC (docs/profiles.md#mit).

The packing ranges are the model's (``[drive.mit] model``); the sources disagree on them
(../shared/notes/mit-mode.md), so the table names its source and any range can be set by hand.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

from pydantic import Field, PositiveFloat

from bridge.protocol.profiles import DriveProfile, ProfileOptions

#: Per model: (position rad, velocity rad/s, torque N·m), symmetric; "source" says whose table.
MODELS: dict[str, tuple[float, float, float, str]] = {
    "AK80-6": (12.5, 76.0, 12.0, "most PyPI clients (one says velocity 50)"),
    "AK10-9": (12.5, 50.0, 65.0, "the older clients (V2.0 48; V3 ±12.56 / 28 / 54)"),
    "AK60-6": (12.5, 45.0, 15.0, "one client (others 50 / 15, 50 / 9)"),
    "damiao-4310": (12.5, 30.0, 10.0, "Damiao's defaults"),
    "damiao-4340": (12.5, 10.0, 28.0, "Damiao's defaults"),
}
MASTER_ID_DEFAULT = 0  # Katz firmware: CAN_MASTER


class MitOptions(ProfileOptions):
    """``[drive.mit]``."""

    model: Literal["AK80-6", "AK10-9", "AK60-6", "damiao-4310", "damiao-4340"] = Field(
        "AK10-9",
        description="the actuator model whose ranges the frames are packed in (both ends must agree: "
        "a mismatch reads as wrong values); AK10-9: ±12.5 rad, ±50 rad/s, ±65 N·m",
    )
    position_rad: PositiveFloat | None = Field(
        None, description="the position range ±, overriding the model's"
    )
    velocity_rad_s: PositiveFloat | None = Field(
        None, description="the velocity range ±, overriding the model's"
    )
    torque_nm: PositiveFloat | None = Field(None, description="the torque range ±, overriding the model's")
    link_encoder_ids: list[int] | None = Field(
        None,
        description="the MIT id per joint whose encoder gives the link angle (an encoder answering as "
        "a motor, no torque); distinct ids 1..2047 apart from drive.node_ids; default node id + 16",
    )
    master_id: Annotated[int, Field(ge=0, le=0x7FF)] = Field(
        MASTER_ID_DEFAULT, description="the id every reply is sent to (the firmware's CAN_MASTER)"
    )


def limits_of(drive: Any) -> Any:
    """The packing ranges in force (bridge.profiles.mit.codec.Limits)."""
    from .codec import Limits

    options = PROFILE.options_of(drive)
    assert isinstance(options, MitOptions)
    position, velocity, torque, _source = MODELS[options.model]
    return Limits(
        options.position_rad or position, options.velocity_rad_s or velocity, options.torque_nm or torque
    )


def link_ids(drive: Any) -> list[int]:
    options = PROFILE.options_of(drive)
    assert isinstance(options, MitOptions)
    if options.link_encoder_ids is not None:
        return list(options.link_encoder_ids)
    return [node + 16 for node in drive.node_ids]


class MitProfile(DriveProfile):
    name: ClassVar[str] = "mit"
    protocol: ClassVar[str] = "MIT mode (Mini Cheetah firmware; CubeMars AK, T-Motor, Damiao), torque mode"
    status: ClassVar[str] = (
        "runs end to end (drive.profile = 'mit'), lockstep and realtime, over Zenoh, python-can and "
        "the gateway; [faults]: commands and controller stalls, lockstep"
    )
    options = MitOptions
    order: ClassVar[int] = 3
    docs: ClassVar[str] = "docs/profiles.md#mit"

    def source(self) -> Path:
        # MIT mode has no DBC or EDS: the frame layout is the firmware's, written once in codec.py.
        return Path(__file__).with_name("codec.py")

    def check(self, drive: Any, options: Any) -> None:
        links = link_ids(drive)
        if len(links) != len(drive.node_ids):
            raise ValueError(
                f"mit.link_encoder_ids: expected one per joint ({len(drive.node_ids)}), found {len(links)}"
            )
        master = options.master_id
        ids = [*drive.node_ids, *links]
        if len(set(ids)) != len(ids) or master in ids or not all(1 <= node <= 0x7FF for node in ids):
            raise ValueError(
                f"mit.link_encoder_ids: expected distinct ids 1..2047 apart from node_ids and master_id "
                f"{master}, found node_ids {drive.node_ids}, link encoders {links}"
            )

    def drive_side(
        self, scenario: Any, plant: Any, setup: Any, config: Any, codec: Any, disturbance: Any
    ) -> Any:
        from .sides import MitDriveSide

        drive = scenario.drive
        return MitDriveSide(
            plant,
            codec,
            config,
            list(setup.gear_ratio),
            link_ids(drive),
            limits_of(drive),
            self.options_of(drive).master_id,
            disturbance,
            model=self.options_of(drive).model,
        )

    def controller_side(
        self, scenario: Any, controller: Any, codec: Any, gear_ratio: list[float], record_theta: bool
    ) -> Any:
        from .sides import MitControllerSide

        drive = scenario.drive
        return MitControllerSide(
            controller,
            codec,
            drive.node_ids,
            scenario.timing.step_s,
            drive.torque_limit_nm,
            link_ids(drive),
            limits_of(drive),
            self.options_of(drive).master_id,
            record_theta=record_theta,
        )

    def frame_decoder(self, scenario: Any) -> Any:
        from .decode import MitDecoder

        options = self.options_of(scenario.drive)
        return MitDecoder(limits_of(scenario.drive), options.master_id)

    def key_map(self, scenario: Any) -> Any:
        from .keys import MitKeyMap

        return MitKeyMap(scenario.transport.zenoh.robot, self.options_of(scenario.drive).master_id)

    def receive_ids(self, scenario: Any, role: str) -> list[int]:
        from .keys import mit_receive_ids

        drive = scenario.drive
        return mit_receive_ids(role, drive.node_ids, link_ids(drive), self.options_of(drive).master_id)

    def closing_ids(self, scenario: Any) -> list[int]:
        # Every reply has the master's id; a gateway forwards each at once.
        return [self.options_of(scenario.drive).master_id]

    def bus_load(self, scenario: Any) -> Any:
        return mit_bus_load(
            scenario.n_joint, 1.0 / scenario.timing.step_s, bitrate=scenario.transport.bitrate
        )


def mit_bus_load(n_joints: int, rate_hz: float, bitrate: int = 1_000_000, worst_case: bool = True) -> Any:
    """Bus load of the ``mit`` profile (classic CAN): per joint and cycle a torque command (8 bytes)
    and a poll of its link encoder (8), and a reply from each (6)."""
    from bridge.protocol.busload import classic_bus_load

    schedule = [
        ("command", 8, float(n_joints)),
        ("link poll", 8, float(n_joints)),
        ("reply", 6, 2.0 * n_joints),
    ]
    return classic_bus_load(schedule, n_joints, rate_hz, bitrate, worst_case, "mit")


PROFILE = MitProfile()
