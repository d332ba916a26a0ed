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
130   interrupted (SIGINT/SIGTERM or the stop event)
====  =====================================================================================
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from bridge.results.jsonio import write_json
from bridge.transport import Transport

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_CONFIG = 2
EXIT_PEER_LOST = 3
EXIT_PLANT = 4
EXIT_CONTROLLER = 5
EXIT_TRANSPORT = 6
EXIT_INTERRUPTED = 130

EXIT_MEANINGS = {
    EXIT_OK: "completed",
    EXIT_INTERNAL: "internal error",
    EXIT_CONFIG: "bad input",
    EXIT_PEER_LOST: "peer lost",
    EXIT_PLANT: "plant error",
    EXIT_CONTROLLER: "controller error",
    EXIT_TRANSPORT: "transport failed",
    EXIT_INTERRUPTED: "interrupted",
}


class HostAbortError(Exception):
    """Ends a host loop with an exit code and a one-line reason."""

    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code = code


def finish_report(path: Path, result: dict[str, Any], transport: Transport, code: int, reason: str) -> None:
    """Write a host's report with its transport counters, exit code and reason."""
    counters = transport.counters
    result["transport_counters"] = {
        "sent": counters.sent,
        "received": counters.received,
        "dropped": counters.dropped,
    }
    result["exit_code"] = code
    result["reason"] = reason
    write_json(path, result)
