"""The run folder before a run: it must exist, be writable, and have room for what the run writes.

A read-only folder or a full disk found after a 20-minute run loses the run; found before, it is
one line and exit 2.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from bridge.scenario import Scenario

#: Bytes a run writes per control cycle: plant.csv, controller.csv and timeseries.csv grow with the
#: joints, the bus logs (bus.log, bus.blf, controller_bus.log) with the frames, run.mcap with both
#: (measured on the paper scenario, 20 000 cycles of 2 joints: 34.9 MB without run.mcap, which adds
#: 0.83 MB per simulated second: 51.5 MB, 2 575 B a cycle), plus a margin.
BYTES_PER_CYCLE_FIXED = 1100
BYTES_PER_CYCLE_PER_JOINT = 750
#: Room kept free beyond the estimate (plots and reports, about 0.2 MB, and the file system).
HEADROOM_BYTES = 1024 * 1024


class RunFolderError(ValueError):
    """The run folder cannot take the run (not creatable, not writable, not enough room)."""


def estimated_run_bytes(scenario: Scenario) -> int:
    """What the run folder will hold at the end of ``scenario`` (an upper estimate)."""
    per_cycle = BYTES_PER_CYCLE_FIXED + BYTES_PER_CYCLE_PER_JOINT * scenario.n_joint
    return scenario.timing.n_steps * per_cycle


def check_run_folder(out_dir: Path, needed_bytes: int) -> None:
    """Create ``out_dir`` if needed and prove it writable with room for ``needed_bytes``."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out_dir, prefix=".fjr-write-probe-"):
            pass
    except OSError as exc:
        raise RunFolderError(f"run folder {out_dir}: not writable ({exc.strerror or exc})") from None
    free = shutil.disk_usage(out_dir).free
    if free < needed_bytes + HEADROOM_BYTES:
        raise RunFolderError(
            f"run folder {out_dir}: {free / 1e6:.1f} MB free, the run needs about "
            f"{(needed_bytes + HEADROOM_BYTES) / 1e6:.1f} MB "
            "(shorten timing.duration_s or choose --out elsewhere)"
        )
    if not os.access(out_dir, os.W_OK | os.X_OK):
        raise RunFolderError(f"run folder {out_dir}: not writable (permissions)")
