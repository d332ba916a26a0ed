"""The drive protocol's DBC file, packaged beside this module: the single source of truth of the wire."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import cantools

DBC_NAME = "fjr_drive.dbc"


def dbc_path() -> Path:
    """Filesystem path of the packaged bridge/protocol/fjr_drive.dbc."""
    return Path(str(resources.files("bridge.protocol").joinpath(DBC_NAME)))


def load_database(path: str | Path | None = None) -> cantools.database.can.Database:
    """Load the drive-protocol DBC (default: the packaged one) with cantools' strict checks."""
    return cantools.database.load_file(str(path if path is not None else dbc_path()), strict=True)
