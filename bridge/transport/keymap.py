"""Mapping between CAN arbitration ids and Zenoh key expressions.

Layout: ``fjr/<robot>/<node_or_joint>/<message>``. Liveliness tokens live beside the
frames at ``fjr/<robot>/alive/<role>``, and frame bundles (bridge.transport.bundle) at
``fjr/<robot>/bundle/<role>``, so a key map must never produce a key whose third segment is
``alive`` or ``bundle``.
"""

from __future__ import annotations

import re
from typing import Protocol, runtime_checkable

from bridge.transport.errors import TransportError
from bridge.transport.frame import EXTENDED_ID_MAX, STANDARD_ID_MAX

#: Zenoh key segments we allow in robot and role names: no wildcards, slashes or '$'.
_SEGMENT = re.compile(r"^[A-Za-z0-9_.\-]+$")
KEY_PREFIX = "fjr"
ALIVE_SEGMENT = "alive"
BUNDLE_SEGMENT = "bundle"


def check_segment(value: str, what: str) -> str:
    """Return ``value`` if it is a valid single key-expression segment, else raise TransportError."""
    if not isinstance(value, str) or not _SEGMENT.match(value):
        raise TransportError(f"{what} must be a non-empty key segment of [A-Za-z0-9_.-], got {value!r}")
    return value


@runtime_checkable
class KeyMap(Protocol):
    """Maps arbitration ids to Zenoh keys and back, for one robot.

    ``arbitration_id_for`` raises :class:`KeyError` for a key it does not know; the Zenoh
    transport then ignores the sample.
    """

    robot: str

    def key_for(self, arbitration_id: int) -> str:
        """Key expression (no wildcards) for frames with this arbitration id."""
        ...

    def arbitration_id_for(self, key: str) -> int:
        """Arbitration id for a key produced by :meth:`key_for`; KeyError if unknown."""
        ...


class HexKeyMap:
    """Protocol-agnostic key map: ``fjr/<robot>/id/<hex id>``.

    Standard ids are written with 3 hex digits (``fjr/arm/id/02c``), 29-bit ids
    with 8 (``fjr/arm/id/18ff0001``), so the key alone tells the id width.
    """

    def __init__(self, robot: str) -> None:
        self.robot = check_segment(robot, "robot name")
        self._prefix = f"{KEY_PREFIX}/{self.robot}/id/"

    def key_for(self, arbitration_id: int) -> str:
        if not 0 <= arbitration_id <= EXTENDED_ID_MAX:
            raise TransportError(f"arbitration id {arbitration_id!r} out of range 0..0x1FFFFFFF")
        if arbitration_id <= STANDARD_ID_MAX:
            return f"{self._prefix}{arbitration_id:03x}"
        return f"{self._prefix}{arbitration_id:08x}"

    def arbitration_id_for(self, key: str) -> int:
        if not key.startswith(self._prefix):
            raise KeyError(key)
        tail = key[len(self._prefix) :]
        if len(tail) not in (3, 8):
            raise KeyError(key)
        try:
            return int(tail, 16)
        except ValueError:
            raise KeyError(key) from None

    def __repr__(self) -> str:
        return f"HexKeyMap({self.robot!r})"


def frames_key_expr(robot: str) -> str:
    """Key expression matching every frame key of ``robot`` (used when no receive filter is set)."""
    return f"{KEY_PREFIX}/{robot}/**"


def alive_key(robot: str, role: str) -> str:
    """Liveliness token key of ``role`` on ``robot``."""
    return f"{KEY_PREFIX}/{robot}/{ALIVE_SEGMENT}/{role}"


def bundle_prefix(robot: str) -> str:
    """Prefix of every frame-bundle key of ``robot``."""
    return f"{KEY_PREFIX}/{robot}/{BUNDLE_SEGMENT}/"


def bundle_key(robot: str, role: str) -> str:
    """Key on which ``role`` publishes its frame bundles."""
    return f"{bundle_prefix(robot)}{role}"


class TableKeyMap:
    """A key map as a table built once: arbitration id ↔ Zenoh key, both ways (a drive profile's
    key map: every frame of its protocol has a key that says what it is)."""

    what = "message"  # what an id that is not in the table is not

    def __init__(self, robot: str, key_by_id: dict[int, str]) -> None:
        self.robot = robot
        self._key_by_id = key_by_id
        self._id_by_key = {key: arbitration_id for arbitration_id, key in key_by_id.items()}

    def key_for(self, arbitration_id: int) -> str:
        try:
            return self._key_by_id[arbitration_id]
        except KeyError:
            raise KeyError(f"arbitration id 0x{arbitration_id:03x} is not {self.what}") from None

    def arbitration_id_for(self, key: str) -> int:
        return self._id_by_key[key]

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.robot!r})"
