"""Process entry points of the two hosts.

``python -m bridge.drive_host --scenario FILE --out DIR`` runs the drive emulator;
``python -m controller --scenario FILE --out DIR`` (or ``fjr controller``) runs the controller.
``FILE`` is a scenario TOML or the resolved ``scenario.json`` that ``fjr run`` writes into the run
folder. ``--transport/--channel/--mode`` override the scenario, so the same controller can be pointed
at real drives (``--transport socketcan --channel can0``) by configuration alone.

SIGINT and SIGTERM end the loop at the next cycle; the host still writes its files and exits 130.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from bridge.hosts import (
    EXIT_CONFIG,
    HostOptions,
    ProgressFn,
    run_controller_host,
    run_drive_host,
)
from bridge.scenario import Scenario, ScenarioError, load_scenario
from bridge.transport import Transport, TransportError
from bridge.wiring import ROLE_CONTROLLER, ROLE_DRIVE, open_for_role


def load_any(path: str | Path) -> Scenario:
    """A scenario from TOML, or from the resolved JSON a run folder holds."""
    path = Path(path)
    if path.suffix == ".json":
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ScenarioError(f"{path}: cannot read resolved scenario: {exc}") from None
        source = data.pop("source", None) or str(path)
        scenario = Scenario.model_validate(data)
        return scenario.model_copy(update={"source": source})
    return load_scenario(path)


def apply_cli_overrides(scenario: Scenario, args: argparse.Namespace) -> Scenario:
    overrides: dict[str, Any] = {}
    if getattr(args, "transport", None):
        overrides["transport.kind"] = args.transport
    if getattr(args, "channel", None):
        overrides["transport.channel"] = args.channel
    if getattr(args, "mode", None):
        overrides["timing.mode"] = args.mode
    if getattr(args, "duration", None):
        overrides["timing.duration_s"] = args.duration
    return scenario.with_overrides(**overrides) if overrides else scenario


def add_host_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", nargs="?", help="scenario TOML or resolved scenario.json")
    parser.add_argument("--scenario", dest="scenario_option", help=argparse.SUPPRESS)
    parser.add_argument("--out", default=".", help="folder for this host's files (default: .)")
    parser.add_argument("--transport", help="'zenoh' or a python-can interface name (overrides the scenario)")
    parser.add_argument("--channel", help="python-can channel, e.g. vcan0 or can0 (overrides the scenario)")
    parser.add_argument(
        "--mode", choices=("lockstep", "realtime"), help="timing mode (overrides the scenario)"
    )
    parser.add_argument("--duration", type=float, help="simulated seconds (overrides the scenario)")
    parser.add_argument("--no-bus-log", action="store_true", help="do not write bus.log/bus.blf")
    parser.add_argument("--progress", action="store_true", help="print progress as JSON lines on stdout")
    parser.add_argument("--sched-fifo", type=int, metavar="PRIORITY", help="try SCHED_FIFO at this priority")


def _progress_printer() -> ProgressFn:
    def progress(k: int, n: int) -> None:
        print(json.dumps({"progress": k, "of": n}), flush=True)

    return progress


def host_main(role: str, args: argparse.Namespace) -> int:
    source = args.scenario or args.scenario_option
    if not source:
        print(f"fjr {role}: error: a scenario file is required", file=sys.stderr)
        return EXIT_CONFIG
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, on_signal)
    try:
        scenario = apply_cli_overrides(load_any(source), args)
    except ScenarioError as exc:
        print(f"fjr {role}: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    options = HostOptions(
        out_dir=out_dir,
        stop=stop,
        progress=_progress_printer() if args.progress else None,
        bus_log=not args.no_bus_log and role == ROLE_DRIVE and scenario.outputs.bus_log,
        fifo_priority=args.sched_fifo,
    )
    runner: Callable[[Scenario, Transport, HostOptions], int] = (
        run_drive_host if role == ROLE_DRIVE else run_controller_host
    )
    try:
        transport = open_for_role(scenario, role)
    except TransportError as exc:
        print(f"fjr {role}: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    with transport:
        code = runner(scenario, transport, options)
    report = out_dir / ("drive.json" if role == ROLE_DRIVE else "controller.json")
    if code != 0:
        try:
            reason = json.loads(report.read_text()).get("reason", "")
        except (OSError, json.JSONDecodeError):
            reason = ""
        print(f"fjr {role}: {reason} (exit {code})", file=sys.stderr)
    return code


def main(role: str, argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bridge.drive_host" if role == ROLE_DRIVE else "python -m controller",
        description="fjr-hil drive emulator (plant side)"
        if role == ROLE_DRIVE
        else "fjr-hil controller process",
    )
    add_host_arguments(parser)
    return host_main(role, parser.parse_args(argv))


def drive_main(argv: Sequence[str] | None = None) -> int:
    return main(ROLE_DRIVE, argv)


def controller_main(argv: Sequence[str] | None = None) -> int:
    return main(ROLE_CONTROLLER, argv)
