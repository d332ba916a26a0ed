"""What every host loop is given (out folder, stop event, progress), and the realtime section."""

from __future__ import annotations

import contextlib
import gc
import os
import signal
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bridge.results.spool import Spool, SpooledBusLog
from bridge.transport import Transport

ProgressFn = Callable[[int, int], None]


@dataclass
class HostOptions:
    out_dir: Path
    stop: threading.Event | None = None
    progress: ProgressFn | None = None
    bus_log: bool = True
    fifo_priority: int | None = None
    #: The signal that set ``stop`` (None: the orchestrator's stop event, or none yet).
    stop_signal: int | None = None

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


@contextlib.contextmanager
def realtime_section(enabled: bool, fifo_priority: int | None) -> Iterator[dict[str, Any]]:
    """GC off and (if asked and permitted) SCHED_FIFO for the duration of a paced loop."""
    info: dict[str, Any] = {"gc_disabled": enabled, "sched_fifo": False}
    old_policy = None
    if enabled:
        gc.collect()
        gc.freeze()  # objects from start-up are never scanned again
        gc.disable()
        if fifo_priority is not None and hasattr(os, "sched_setscheduler"):
            try:
                old_policy = (os.sched_getscheduler(0), os.sched_getparam(0))
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
                info["sched_fifo"] = True
            except (PermissionError, OSError) as exc:
                info["sched_fifo_error"] = str(exc)
                old_policy = None
    try:
        yield info
    finally:
        if enabled:
            gc.enable()
            gc.unfreeze()
            if old_policy is not None:
                with contextlib.suppress(OSError):
                    os.sched_setscheduler(0, old_policy[0], old_policy[1])


def open_bus_log(transport: Transport, out_dir: Path, spool: Spool) -> SpooledBusLog:
    """bus.log (candump) and bus.blf of every frame the transport sends and receives."""
    return SpooledBusLog(spool, str(out_dir / "bus.log"), str(out_dir / "bus.blf"), channel="fjr0").attach(
        transport
    )
