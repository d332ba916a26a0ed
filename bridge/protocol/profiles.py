"""The drive protocols (profiles) this installation speaks, each with its source-of-truth file.

``fjr`` is the project's own protocol (``fjr_drive.dbc``); ``odrive`` is ODrive CANSimple as the DBC
that ODrive publishes defines it (shipped in the ``odrive-can`` package); ``cia402`` is CANopen CiA 402
as ``cia402_cst.eds`` defines its object dictionary. ``status`` says honestly how
far each one goes (docs/profiles.md).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from bridge.protocol import cia402, dbc, odrive


@dataclass(frozen=True)
class Profile:
    name: str
    protocol: str
    source: Callable[[], Path]  # the file the profile's frames (DBC) or objects (EDS) are defined by
    status: str


PROFILES: tuple[Profile, ...] = (
    Profile(
        "fjr",
        "fjr-hil drive protocol (CAN / CAN FD, CRC-8 + alive counter)",
        dbc.dbc_path,
        "runs end to end over every transport",
    ),
    Profile(
        "odrive",
        "ODrive CANSimple, firmware 0.6 (torque control)",
        odrive.dbc_path,
        "runs end to end (drive.profile = 'odrive'); odrive-can's ODriveCAN drives the axes in tests; "
        "[faults]: commands and controller stalls, lockstep",
    ),
    Profile(
        "cia402",
        "CANopen CiA 402, cyclic synchronous torque",
        cia402.eds_path,
        "runs end to end (drive.profile = 'cia402'; the controller host is the CANopen master); "
        "canopen's BaseNode402 drives the drives in tests; "
        "[faults]: commands and controller stalls, lockstep",
    ),
)


def profile_table() -> list[tuple[str, str, str, str]]:
    """(name, protocol, source file, status) per profile, for ``fjr profiles``."""
    return [(p.name, p.protocol, str(p.source()), p.status) for p in PROFILES]
