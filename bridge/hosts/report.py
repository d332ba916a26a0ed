"""What a host says when it ends: its exit code, one line of reason, and its JSON report.

Exit codes of every host process and of ``fjr run`` (docs/results.md):

====  =====================================================================================
0     completed
1     internal error: a bug; the traceback is printed and the report says ``internal error``
2     bad input (scenario, FMU, transport cannot be opened, controller parameters)
3     peer lost: the other side never appeared, or stopped answering (watchdog / idle timeout)
4     plant FMU error during the run
5     controller error during the run (e.g. non-finite torque)
6     transport failed during the run (the bus or session raised while sending or receiving)
7     drive fault: the run ran to its end, but a drive tripped its watchdog, faulted, or was
      torque-off for some cycle after it first came up (or never came up)
8     records could not be written (the disk filled up, the record writer died)
130   interrupted (SIGINT or the orchestrator's stop event)
143   terminated (SIGTERM); handled like SIGINT, files flushed
====  =====================================================================================
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bridge.results.jsonio import write_json
from bridge.transport import Transport, TransportError

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_CONFIG = 2
EXIT_PEER_LOST = 3
EXIT_PLANT = 4
EXIT_CONTROLLER = 5
EXIT_TRANSPORT = 6
EXIT_DRIVE_FAULT = 7
EXIT_RECORDS = 8
EXIT_EXPECTATION = 9
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143

EXIT_MEANINGS = {
    EXIT_OK: "completed",
    EXIT_INTERNAL: "internal error",
    EXIT_CONFIG: "bad input",
    EXIT_PEER_LOST: "peer lost",
    EXIT_PLANT: "plant error",
    EXIT_CONTROLLER: "controller error",
    EXIT_TRANSPORT: "transport failed",
    EXIT_DRIVE_FAULT: "drive fault",
    EXIT_EXPECTATION: "expectation failed",
    EXIT_RECORDS: "records not written",
    EXIT_INTERRUPTED: "interrupted",
    EXIT_TERMINATED: "terminated",
}


class HostAbortError(Exception):
    """Ends a host loop with an exit code and a one-line reason."""

    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code = code


@dataclass
class Ending:
    """How a host loop ended. Until the loop says it completed, an end is a bug."""

    code: int = EXIT_INTERNAL
    reason: str = "internal error (traceback on stderr)"

    def complete(self) -> None:
        self.code, self.reason = EXIT_OK, "completed"

    @contextlib.contextmanager
    def closing(self, what: str) -> Iterator[None]:
        """Close ``what`` (a record, the spool); a failure is said and, after a success, exit 8."""
        try:
            yield
        except OSError as exc:
            if self.code == EXIT_OK:
                self.code, self.reason = EXIT_RECORDS, f"{what} could not be written: {exc}"
            else:
                self.reason += f"; {what} could not be written: {exc}"


@contextlib.contextmanager
def recorded_ending(ending: Ending, cycle: Callable[[], int | None]) -> Iterator[None]:
    """Record how the host loop inside ends; a bug is recorded and re-raised with its traceback.

    ``cycle`` says where the loop was, for the reason of a transport failure.
    """
    try:
        yield
    except HostAbortError as exc:
        ending.code, ending.reason = exc.code, str(exc)
    except TransportError as exc:
        k = cycle()
        where = f" at cycle {k}" if k is not None else ""
        ending.code, ending.reason = EXIT_TRANSPORT, f"transport failed{where}: {exc}"
    except KeyboardInterrupt:
        ending.code, ending.reason = EXIT_INTERRUPTED, "interrupted (KeyboardInterrupt)"
    except Exception as exc:
        ending.reason = f"internal error: {type(exc).__name__}: {exc}"
        raise


def finish_report(path: Path, result: dict[str, Any], transport: Transport | None, ending: Ending) -> int:
    """Write a host's report with its transport counters, exit code and reason; returns the code.

    A report that cannot be written (a full disk) is said on stderr, and a run that had completed
    then ends with exit 8: it never reports success for files it could not write.
    """
    if transport is not None:  # None: the in-process run has no transport
        counters = transport.counters
        result["transport_counters"] = {
            "sent": counters.sent,
            "received": counters.received,
            "dropped": counters.dropped,
        }
    result["exit_code"] = ending.code
    result["reason"] = ending.reason
    try:
        write_json(path, result)
    except OSError as exc:
        print(f"{path.name} could not be written: {exc} (its reason was: {ending.reason})", file=sys.stderr)
        if ending.code == EXIT_OK:
            ending.code, ending.reason = EXIT_RECORDS, f"{path.name} could not be written: {exc}"
    return ending.code
