"""The drive protocol's DBC file, packaged beside this module: the single source of truth of the wire."""

from __future__ import annotations

from functools import lru_cache
from importlib import resources
from pathlib import Path

import cantools

DBC_NAME = "fjr_drive.dbc"


def dbc_path() -> Path:
    """Filesystem path of the packaged bridge/protocol/fjr_drive.dbc."""
    return Path(str(resources.files("bridge.protocol").joinpath(DBC_NAME)))


def load_database(path: str | Path | None = None) -> cantools.database.can.Database:
    """Load the drive-protocol DBC (default: the packaged one) with cantools' strict checks.

    Parsed once per file version and shared (nothing here changes a database): parsing takes
    ~0.14 s, twice per run (drive and controller side), which was a quarter of a short run's cost.
    """
    file = Path(path if path is not None else dbc_path()).resolve()
    stat = file.stat()
    return _parsed(str(file), stat.st_mtime_ns, stat.st_size)


@lru_cache(maxsize=8)
def _parsed(path: str, _mtime_ns: int, _size: int) -> cantools.database.can.Database:
    return cantools.database.load_file(path, strict=True)
