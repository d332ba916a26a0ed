"""The drive profiles installed, found by entry point (group ``fjr_hil.profiles``), as python-can finds
its interfaces.

A profile is everything one drive protocol needs: its source-of-truth file (DBC / EDS), codec, the
emulated drive, the controller-host side, its Zenoh key map, what its faults can detect and its bus
load. The core (cycle loop, hosts, run, faults, results, scenario) reaches a profile only through
:func:`get_profile` and the :class:`DriveProfile` interface, and names none (an import-linter
contract in pyproject.toml says so). The bundled profiles (``bridge/profiles/<name>/``) register
themselves in this package's own pyproject.toml, exactly as a profile from another package does
(docs/profiles.md, "Writing a profile").
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from functools import cache
from importlib import metadata
from pathlib import Path
from typing import Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict

ENTRY_POINT_GROUP = "fjr_hil.profiles"
_NAME = re.compile(r"^[a-z][a-z0-9_]*$")


class ProfileError(ValueError):
    """A profile that is not installed, or an installed one that breaks the interface."""


class ProfileOptions(BaseModel):
    """Base of a profile's options, the scenario's ``[drive.<profile>]`` table: unknown keys are
    errors, as everywhere in a scenario."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class DriveProfile:
    """What a drive profile is to the core. A plug-in subclasses it and registers an instance (or
    the class) under the entry point group ``fjr_hil.profiles``; the entry point's name is the
    profile's :attr:`name`.

    The methods get the validated scenario and return the profile's own objects; each imports its
    heavy parts when called, so that listing profiles or validating a scenario stays cheap.
    """

    #: ``drive.profile = "<name>"``; also the name of its options table ``[drive.<name>]``.
    name: ClassVar[str] = ""
    #: One line: the protocol it speaks.
    protocol: ClassVar[str] = ""
    #: How far it goes, honestly (``fjr profiles`` prints it).
    status: ClassVar[str] = ""
    #: The model of ``[drive.<name>]``; None: the profile takes no options.
    options: ClassVar[type[ProfileOptions] | None] = None
    #: Older spellings: a key of ``[drive]`` that is now this option of ``[drive.<name>]``.
    drive_keys: ClassVar[Mapping[str, str]] = {}
    #: ``counters``: every frame carries an alive counter and a CRC, so every ``[faults]`` rule can be
    #: detected; ``commands``: only command loss, bursts and duplicates and controller stalls, in
    #: lockstep (the drive knows per cycle which command did not come; docs/faults.md#profiles).
    fault_detection: ClassVar[Literal["counters", "commands"]] = "commands"
    #: Where its documentation is.
    docs: ClassVar[str] = "docs/profiles.md"
    #: Where ``fjr profiles`` lists it (then by name): the bundled ones first.
    order: ClassVar[int] = 100

    def source(self) -> Path:
        """The file its frames (DBC) or objects (EDS) are defined by."""
        raise NotImplementedError

    def check(self, drive: Any, options: ProfileOptions | None) -> None:
        """Checks across ``[drive]`` and the profile's options (raise ValueError with one line)."""

    def drive_side(
        self, scenario: Any, plant: Any, setup: Any, config: Any, codec: Any, disturbance: Any
    ) -> Any:
        """The drive end of a cycle (a bridge.cycle.drive_side.DriveSide) in front of ``plant``."""
        raise NotImplementedError

    def controller_side(
        self, scenario: Any, controller: Any, codec: Any, gear_ratio: list[float], record_theta: bool
    ) -> Any:
        """The controller end of a cycle (a bridge.cycle.controller_side.ControllerSide)."""
        raise NotImplementedError

    def key_map(self, scenario: Any) -> Any:
        """Arbitration id ↔ Zenoh key for every frame of the profile (bridge.transport.keymap), for
        the robot ``scenario.transport.zenoh.robot``."""
        raise NotImplementedError

    def receive_ids(self, scenario: Any, role: str) -> list[int]:
        """The ids ``role`` (``drive`` or ``controller``) listens to."""
        raise NotImplementedError

    def closing_ids(self, scenario: Any) -> list[int]:
        """The frames that end a drive cycle on a CAN bus (the gateway forwards a cycle at once)."""
        raise NotImplementedError

    def bus_load(self, scenario: Any) -> Any:
        """The run's load of one CAN bus (a bridge.protocol.busload.BusLoad)."""
        raise NotImplementedError

    def frame_decoder(self, scenario: Any) -> Any:
        """Frames to named signals in SI units (a bridge.protocol.decode.FrameDecoder), read by the
        profile's source of truth, for recordings. Default: the DBC at :meth:`source`."""
        from bridge.protocol.decode import DbcDecoder

        return DbcDecoder(self.source())

    def options_of(self, drive: Any) -> ProfileOptions | None:
        """The scenario's ``[drive.<name>]`` table, or its defaults when the scenario has none."""
        if self.options is None:
            return None
        given = getattr(drive, self.name, None)
        return given if given is not None else self.options()


@cache
def _entry_points() -> dict[str, metadata.EntryPoint]:
    found: dict[str, metadata.EntryPoint] = {}
    for point in metadata.entry_points(group=ENTRY_POINT_GROUP):
        found.setdefault(point.name, point)  # the first distribution wins, as importlib orders them
    return found


def profile_names() -> list[str]:
    """The installed profiles' names, by name."""
    return sorted(_entry_points())


@cache
def get_profile(name: str) -> DriveProfile:
    """The installed profile ``name``; an unknown one is one line listing the installed ones."""
    points = _entry_points()
    if name not in points:
        if not points:
            raise ProfileError(
                f"drive profile {name!r}: no drive profile is registered (entry point group "
                f"{ENTRY_POINT_GROUP!r}): fjr-hil's package metadata is missing or stale; reinstall it "
                "(make setup, or pip install -e .)"
            )
        raise ProfileError(
            f"drive profile {name!r} is not installed; installed: {', '.join(profile_names())} "
            f"(a profile registers under the entry point group {ENTRY_POINT_GROUP!r})"
        )
    point = points[name]
    try:
        loaded = point.load()
    except Exception as error:  # a broken plug-in must name itself, not crash the scenario's load
        raise ProfileError(f"drive profile {name!r} ({point.value}) does not load: {error}") from error
    profile = loaded() if isinstance(loaded, type) else loaded
    if not isinstance(profile, DriveProfile):
        raise ProfileError(
            f"drive profile {name!r} ({point.value}) is not a bridge.protocol.profiles.DriveProfile"
        )
    if profile.name != name or not _NAME.match(name):
        raise ProfileError(
            f"drive profile {point.value}: registered as {name!r} but named {profile.name!r}; a profile's "
            "name is lower-case letters, digits and _ and equals its entry point's name"
        )
    if profile.options is not None and not issubclass(profile.options, ProfileOptions):
        raise ProfileError(f"drive profile {name!r}: its options must subclass ProfileOptions")
    return profile


def installed_profiles() -> list[DriveProfile]:
    """Every installed profile, the bundled ones first."""
    return sorted((get_profile(name) for name in profile_names()), key=lambda p: (p.order, p.name))


def profile_table() -> list[tuple[str, str, str, str]]:
    """(name, protocol, source file, status) per installed profile, for ``fjr profiles``."""
    return [(p.name, p.protocol, str(p.source()), p.status) for p in installed_profiles()]
