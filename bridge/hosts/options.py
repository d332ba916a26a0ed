"""What every host loop is given (out folder, stop event, progress, bus log)."""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bridge.results.spool import HandledFrames, Spool, SpooledBusLog
from bridge.transport import Transport

ProgressFn = Callable[[int, int], None]


@dataclass
class HostOptions:
    out_dir: Path
    stop: threading.Event | None = None
    progress: ProgressFn | None = None
    #: The host's record of the bus: the drive's bus.log / bus.blf (every frame its transport
    #: passed), the controller's controller_bus.log (every frame it handled, in that order).
    bus_log: bool = True
    fifo_priority: int | None = None
    #: The signal that set ``stop`` (None: the orchestrator's stop event, or none yet).
    stop_signal: int | None = None
    #: ``fjr drive`` on its own in realtime (not under ``fjr run``): the drives behave as powered
    #: drives for any master — each node on its own, a silent master gets each drive's own reaction
    #: and the process stays up — unless ``exit_on_controller_lost``.
    standalone: bool = False
    exit_on_controller_lost: bool = False
    #: Write the host's part of run.mcap (scenario ``outputs.mcap``; docs/results.md).
    mcap: bool = True
    #: The live view's socket (``fjr run --live``): the recording is also streamed there.
    live_socket: str | None = None

    @property
    def stopped(self) -> bool:
        return self.stop is not None and self.stop.is_set()

    @property
    def interrupt_code(self) -> int:
        """Exit code of a stopped host: 128 + the signal (SIGTERM 143), else 130 (as for SIGINT)."""
        if self.stop_signal is not None and self.stop_signal != signal.SIGINT:
            return 128 + int(self.stop_signal)
        return 130

    def interrupt_reason(self, where: str = "") -> str:
        """The reason of a loop told to stop: what told it, and where the loop was."""
        name = signal.Signals(self.stop_signal).name if self.stop_signal is not None else "stop request"
        verb = "terminated" if self.stop_signal == signal.SIGTERM else "interrupted"
        return f"{verb} ({name}) {where}".strip()


def open_bus_log(transport: Transport, out_dir: Path, spool: Spool) -> SpooledBusLog:
    """bus.log (candump) and bus.blf of every frame the transport sends and receives."""
    return SpooledBusLog(spool, str(out_dir / "bus.log"), str(out_dir / "bus.blf"), channel="fjr0").attach(
        transport
    )


def open_handled_frames(out_dir: Path, spool: Spool, name: str) -> HandledFrames:
    """``name`` (candump): the frames this host handled, in the order it handled them."""
    return HandledFrames(SpooledBusLog(spool, str(out_dir / name), None, channel="fjr0"))


def open_recording(
    spool: Spool,
    path: Path,
    scenario: Any,
    records: dict[str, Any],
    bus_log: SpooledBusLog | None,
    live_socket: str | None,
) -> int:
    """The host's part of run.mcap, written by its spool from the same records and frames as the CSVs
    and bus.log (``records``: record name → streamed ColumnRecorder). Returns the key to close it by."""
    key = spool.new_key()
    offset = bus_log.offset if bus_log is not None else None
    spool.send(("mcap_open", key, str(path), scenario.model_dump(mode="json"), offset, live_socket))
    for name, record in records.items():
        spool.send(("mcap_record", key, record.stream_key, name))
    if bus_log is not None:
        spool.send(("mcap_bus", key, bus_log.key))
    return key


def close_recording(spool: Spool, key: int | None) -> None:
    """After the records and the bus log are closed: the recording places its last frames and closes."""
    if key is not None:
        spool.send(("mcap_close", key))
