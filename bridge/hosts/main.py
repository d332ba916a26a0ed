"""Process entry points of the two hosts: ``fjr drive`` / ``fjr controller`` and their ``python -m`` forms.

``python -m bridge.hosts.drive_process SCENARIO --out DIR`` runs the drive emulator;
``python -m bridge.hosts.controller_process SCENARIO --out DIR`` (or ``fjr controller``) the
controller. ``SCENARIO`` is a scenario TOML, a bundled scenario's name, or the resolved
``scenario.json`` that ``fjr run`` writes into the run folder. ``--transport/--channel/--mode``
and ``--listen/--connect`` override the scenario, so the same controller can be pointed at real
drives (``--transport socketcan --channel can0``) by configuration alone.

SIGINT and SIGTERM end the loop at the next cycle; the host still writes its files and exits 130.
A host prints one line when it fails, with the exit code it returns (bridge.hosts.report).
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

from bridge.hosts.controller_host import run_controller_host
from bridge.hosts.drive_host import run_drive_host
from bridge.hosts.options import HostOptions, ProgressFn
from bridge.hosts.report import EXIT_CONFIG
from bridge.hosts.wiring import ROLE_DRIVE, open_for_role, zenoh_endpoints
from bridge.results.folder import RunFolderError, check_run_folder, estimated_run_bytes
from bridge.results.jsonio import read_json
from bridge.scenario import Scenario, ScenarioError, assignment_overrides, load_scenario
from bridge.transport import Transport, TransportError


def load_any(path: str | Path) -> Scenario:
    """A scenario from TOML (or a bundled name), or from the resolved JSON a run folder holds."""
    path = Path(path)
    if path.suffix == ".json":
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ScenarioError(f"{path}: cannot read resolved scenario: {exc}") from None
        source = data.pop("source", None) or str(path)
        try:
            scenario = Scenario.model_validate(data)
        except ValueError as exc:  # pydantic's ValidationError: a hand-edited or foreign JSON
            raise ScenarioError(f"{path}: not a resolved scenario: {exc}") from None
        return scenario.model_copy(update={"source": source})
    return load_scenario(path)


def apply_cli_overrides(scenario: Scenario, args: argparse.Namespace) -> Scenario:
    """``--set KEY=VALUE`` (in order), then the named options (``--transport``, ``--mode`` …), validated
    together (``--set drive.odrive.… --profile odrive`` is one scenario, not two)."""
    overrides: dict[str, Any] = assignment_overrides(getattr(args, "set", None) or ())
    if getattr(args, "transport", None):
        overrides["transport.kind"] = args.transport
    if getattr(args, "channel", None):
        overrides["transport.channel"] = args.channel
    if getattr(args, "mode", None):
        overrides["timing.mode"] = args.mode
    if getattr(args, "duration", None):
        overrides["timing.duration_s"] = args.duration
    if getattr(args, "listen", None):
        overrides["transport.zenoh.listen"] = args.listen
    if getattr(args, "connect", None):
        overrides["transport.zenoh.connect"] = args.connect
    if getattr(args, "profile", None):
        overrides["drive.profile"] = args.profile
    return scenario.with_overrides(**overrides) if overrides else scenario


def add_host_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", nargs="?", help="scenario TOML, bundled scenario name, or scenario.json")
    parser.add_argument("--scenario", dest="scenario_option", help=argparse.SUPPRESS)
    parser.add_argument("--out", default=".", help="folder for this host's files (default: .)")
    parser.add_argument("--transport", help="'zenoh' or a python-can interface name (overrides the scenario)")
    parser.add_argument("--channel", help="python-can channel, e.g. vcan0 or can0 (overrides the scenario)")
    parser.add_argument(
        "--mode", choices=("lockstep", "realtime"), help="timing mode (overrides the scenario)"
    )
    parser.add_argument("--duration", type=float, help="simulated seconds (overrides the scenario)")
    parser.add_argument(
        "--profile",
        metavar="PROFILE",
        help="drive protocol both ends speak, an installed profile (`fjr profiles`; overrides "
        "drive.profile; docs/profiles.md)",
    )
    parser.add_argument(
        "--listen", action="append", metavar="ENDPOINT",
        help="Zenoh endpoint the drive side listens on (default tcp/127.0.0.1:7447; repeatable)",
    )  # fmt: skip
    parser.add_argument(
        "--connect", action="append", metavar="ENDPOINT",
        help="Zenoh endpoint the controller connects to (default: the drive's listen endpoint)",
    )  # fmt: skip
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="set any scenario field by its dotted path, VALUE parsed as TOML (repeatable)",
    )  # fmt: skip
    parser.add_argument(
        "--no-bus-log",
        action="store_true",
        help="do not write this host's record of the bus (drive: bus.log, bus.blf; controller: "
        "controller_bus.log)",
    )
    parser.add_argument("--no-mcap", action="store_true", help="do not write this host's part of run.mcap")
    parser.add_argument(
        "--live-socket",
        metavar="PATH",
        help="also stream the recording to the live view listening on this Unix socket (fjr run --live)",
    )
    parser.add_argument("--progress", action="store_true", help="print progress as JSON lines on stdout")
    parser.add_argument("--sched-fifo", type=int, metavar="PRIORITY", help="try SCHED_FIFO at this priority")
    parser.add_argument(
        "--exit-on-controller-lost", action="store_true",
        help="drive, realtime: end (exit 3) when no valid command came for timing.abort_after_lost_ms, "
        "as under fjr run; without it the drives stay up for the master to clear and re-enable them",
    )  # fmt: skip
    # Started by `fjr run`, which prints the run's one line itself (and keeps its verdicts).
    parser.add_argument("--quiet-exit", action="store_true", help=argparse.SUPPRESS)


def _progress_printer() -> ProgressFn:
    reader_gone = False

    def progress(k: int, n: int) -> None:
        nonlocal reader_gone
        if reader_gone:
            return
        try:
            print(json.dumps({"progress": k, "of": n}), flush=True)
        except (BrokenPipeError, ValueError):  # the orchestrator is gone: keep running, say nothing
            reader_gone = True
            sys.stdout = None  # type: ignore[assignment]  # no flush-at-exit traceback either

    return progress


def _say(role: str, text: str) -> None:
    print(f"fjr {role}: {text}", file=sys.stderr, flush=True)


def host_main(role: str, args: argparse.Namespace, early_signals: Sequence[int] = ()) -> int:
    """Run one host; ``early_signals``: SIGINT / SIGTERM received before this was called."""
    options = HostOptions(out_dir=Path(args.out), stop=threading.Event())

    def on_signal(signum: int, _frame: Any) -> None:
        # SIGINT and SIGTERM both end the loop at the next cycle with the files written; the
        # first signal names the exit code (130 / 143).
        if options.stop_signal is None:
            options.stop_signal = signum
        options.stop.set()

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, on_signal)
    if early_signals:
        on_signal(early_signals[0], None)
    source = args.scenario or args.scenario_option
    if not source:
        _say(role, f"error: a scenario file is required (exit {EXIT_CONFIG})")
        return EXIT_CONFIG
    try:
        scenario = apply_cli_overrides(load_any(source), args)
    except ScenarioError as exc:
        _say(role, f"error: {exc} (exit {EXIT_CONFIG})")
        return EXIT_CONFIG
    out_dir = options.out_dir
    try:
        check_run_folder(out_dir, estimated_run_bytes(scenario) // 2)  # this host's share
    except RunFolderError as exc:
        _say(role, f"error: {exc} (exit {EXIT_CONFIG})")
        return EXIT_CONFIG
    if role != ROLE_DRIVE:
        _write_scenario(out_dir, scenario, Path(source))
    options.progress = _progress_printer() if args.progress else None
    options.bus_log = not args.no_bus_log and scenario.outputs.bus_log
    options.mcap = not args.no_mcap and scenario.outputs.mcap
    options.live_socket = args.live_socket
    options.fifo_priority = args.sched_fifo
    # Under fjr run (--quiet-exit) a lost controller ends the run; alone, the drives stay powered.
    options.standalone = role == ROLE_DRIVE and not args.quiet_exit and scenario.timing.mode == "realtime"
    options.exit_on_controller_lost = bool(getattr(args, "exit_on_controller_lost", False))
    runner: Callable[[Scenario, Transport, HostOptions], int] = (
        run_drive_host if role == ROLE_DRIVE else run_controller_host
    )
    try:
        transport = open_for_role(scenario, role)
    except TransportError as exc:
        _say(role, f"error: cannot open the transport: {exc} (exit {EXIT_CONFIG})")
        return EXIT_CONFIG
    if scenario.transport.kind == "zenoh" and scenario.transport.zenoh.mode == "peer" and not args.quiet_exit:
        endpoints = ", ".join(zenoh_endpoints(scenario, role))
        verb = "listening on" if role == ROLE_DRIVE else "connecting to"
        _say(role, f"Zenoh peer {verb} {endpoints}")
    with transport:
        code = runner(scenario, transport, options)
    if code != 0 and not args.quiet_exit:
        reason = read_json(out_dir / f"{role}.json").get("reason", "")
        _say(role, f"{reason} (exit {code})")
    return code


def _write_scenario(out_dir: Path, scenario: Scenario, started_from: Path) -> None:
    """The controller's folder says what ran (fjr replay rebuilds the controller from it): its
    scenario.json, unless that is the very file it was started from (fjr run's, which the drive
    may be reading at this moment)."""
    path = out_dir / "scenario.json"
    if path.exists() and started_from.exists() and started_from.resolve() == path.resolve():
        return
    data = scenario.model_dump(mode="json")
    data["source"] = scenario.source
    path.write_text(json.dumps(data, indent=2) + "\n")


def main(role: str, argv: Sequence[str] | None = None, early_signals: Sequence[int] = ()) -> int:
    parser = argparse.ArgumentParser(
        prog=f"python -m bridge.hosts.{role}_process",
        description="fjr-hil drive emulator (plant side)"
        if role == ROLE_DRIVE
        else "fjr-hil controller process",
    )
    add_host_arguments(parser)
    return host_main(role, parser.parse_args(argv), early_signals)
