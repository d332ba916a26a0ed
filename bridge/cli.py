"""The `fjr` command line: one parser, subcommands contributed by each room.

Each room exposes ``register(subparsers)`` that adds its subcommands; a subcommand's handler
takes the parsed namespace and returns an exit code. Errors that are the user's (bad input,
bad files) are one of :func:`user_errors` and printed as one line, exit code 2; anything else is a
bug, printed with its traceback, exit code 1.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any

from fmu_plant import cli as fmu_cli

RUN_EPILOG = """exit codes: 0 completed; 1 internal error (a bug: traceback printed); 2 bad input
(scenario, FMU, transport cannot be opened); 3 peer lost (controller or drives never appeared or
stopped answering, watchdog); 4 plant FMU error; 5 controller error; 6 transport failed during the
run; 7 drive fault (a drive was torque-off after start-up); 8 records not written; 9 an [expect]
bound failed (docs/expectations.md; with an `exit_code` expectation met, 0); 130 interrupted (SIGINT);
143 terminated (SIGTERM). The run folder is written in every case (docs/results.md)."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fjr",
        description="fjr-hil: flexible-joint robot co-simulation and HIL bridge",
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _register_fmu_check(fmu_cli.register(subparsers))
    _register_run(subparsers)
    _register_hosts(subparsers)
    _register_compare(subparsers)
    _register_sweep(subparsers)
    _register_gateway(subparsers)
    _register_security(subparsers)
    _register_export(subparsers)
    _register_replay(subparsers)
    profiles = subparsers.add_parser(
        "profiles",
        help="list the drive protocols (profiles) and the file that defines each",
        description="List the drive protocols this installation speaks, with each one's source-of-truth "
        "file (DBC) inside the installed package and how far it goes (docs/profiles.md).",
    )
    profiles.set_defaults(handler=_cmd_profiles)
    return parser


def _cmd_profiles(args: argparse.Namespace) -> int:
    from bridge.protocol.profiles import profile_table

    for name, protocol, source, status in profile_table():
        print(f"{name}\t{protocol}\n\tsource: {source}\n\tstatus: {status}")
    return 0


def _register_fmu_check(commands: argparse._SubParsersAction) -> None:
    check = commands.add_parser(
        "check",
        help="check a plant FMU against the plant contract (and a scenario); print the table",
        description="Resolve every role of the plant contract (docs/plant-contract.md) in FMU: role, FMU "
        "variable, declared unit, causality, status. With --scenario, for that scenario's joints, "
        "[plant.variables] and options (what `fjr run` checks first); without, for the FMU's own joint "
        "count under the contract's names.",
        epilog="exit codes: 0 every needed role resolved (warnings allowed); 2 a mismatch (each on its own "
        "line) or an FMU that cannot be read.",
    )
    check.add_argument("fmu", help="the FMU file, or 'builtin'")
    check.add_argument("--scenario", help="scenario TOML file or bundled name")
    check.add_argument("--json", action="store_true", help="print the check as JSON instead of a table")
    check.set_defaults(handler=_cmd_fmu_check)


def _cmd_fmu_check(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from bridge.cycle.plant_check import check_fmu, check_plant, fmu_path_of
    from bridge.scenario import Scenario, load_scenario

    if args.scenario:
        scenario = load_scenario(args.scenario)
        if args.fmu != "builtin":
            scenario = scenario.with_overrides(**{"plant.fmu": str(Path(args.fmu).resolve())})
        elif scenario.plant.fmu != "builtin":
            scenario = scenario.with_overrides(**{"plant.fmu": "builtin"})
        check = check_plant(scenario)
    else:
        path = fmu_path_of(Scenario(name="fmu-check")) if args.fmu == "builtin" else Path(args.fmu)
        if not path.is_file():
            raise FileNotFoundError(f"FMU file {str(path)!r} not found")
        check = check_fmu(path)
    print(json.dumps(check.as_dict(), indent=2) if args.json else check.table())
    return 0 if check.ok else 2


def _register_run(subparsers: argparse._SubParsersAction) -> None:
    run = subparsers.add_parser(
        "run",
        help="run a scenario end to end (drive emulator and controller as two processes)",
        description="Run SCENARIO end to end: the drive emulator (plant FMU behind emulated drives) and "
        "the controller as separate processes talking drive-protocol frames over the transport.",
        epilog=RUN_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    run.add_argument(
        "scenario", help="scenario TOML file, or the name of a bundled one (e.g. paper; docs/scenarios.md)"
    )
    run.add_argument(
        "--transport",
        help="'zenoh', a python-can interface (socketcan, virtual, udp_multicast, …), or 'inprocess' "
        "(both sides in one loop of one process, lockstep, no bus: the fastest); overrides scenario",
    )
    run.add_argument("--channel", help="python-can channel, e.g. vcan0 (overrides the scenario)")
    run.add_argument("--mode", choices=("lockstep", "realtime"), help="timing mode (overrides the scenario)")
    run.add_argument("--duration", type=float, help="simulated seconds (overrides the scenario)")
    run.add_argument("--controller", choices=("bss", "fuzzy"), help="approximator (overrides the scenario)")
    run.add_argument(
        "--profile",
        metavar="PROFILE",
        help="drive protocol both ends speak, an installed profile (`fjr profiles`; overrides "
        "drive.profile; docs/profiles.md)",
    )
    run.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="set any scenario field by its dotted path, VALUE parsed as TOML (a bare word is a "
        "string): --set drive.watchdog_ms=50 --set plant.parameters.K=[80,80] (repeatable; applied "
        "after the file, before the other options)",
    )
    run.add_argument("--out", help="run folder (default: runs/<scenario name>)")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.add_argument(
        "--live",
        nargs="?",
        const="127.0.0.1:8765",
        metavar="HOST:PORT",
        help="serve the run live to Foxglove (WebSocket, subprotocol foxglove.sdk.v1) on HOST:PORT "
        "(default 127.0.0.1:8765; port 0: any free one); prints the URL; docs/results.md",
    )
    run.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="STREAM[@NODE]:KIND=VALUE[,KIND=VALUE]",
        help="add a [[faults.rule]], e.g. --fault command:loss=1 or --fault 'feedback@2:gemodel=1/20/50/0' "
        "(kinds loss, corrupt, duplicate, reorder in percent, gemodel p/r/1-h/1-k, delay_ms, jitter_ms, "
        "distribution=uniform|normal, direction=to_drive|to_controller; repeatable; docs/faults.md)",
    )
    run.add_argument("--fault-seed", type=int, metavar="N", help="the faults' seed (overrides [faults].seed)")
    run.add_argument(
        "--junit", metavar="FILE", help="write the [expect] verdicts as JUnit XML (one test case each)"
    )
    run.add_argument(
        "--expect",
        action="append",
        default=[],
        metavar="KEY=BOUND",
        help="add or override an [expect] bound, e.g. --expect max_error_after_5s_rad=0.05 (repeatable)",
    )
    run.set_defaults(handler=_cmd_run)


def _cmd_run(args: argparse.Namespace) -> int:

    from bridge.run import StopRequests

    # From here on a Ctrl-C (or SIGTERM) is a stop request the run answers with its files and a
    # summary, never a KeyboardInterrupt that could leave a host running (bridge.run.StopRequests).
    with StopRequests().installed(for_a_command=True) as stops:
        return _run(args, stops)


def _run(args: argparse.Namespace, stops: Any) -> int:
    from pathlib import Path

    from bridge.hosts.main import apply_cli_overrides
    from bridge.run import run_scenario
    from bridge.scenario import load_scenario, unworkable_defaults

    scenario = load_scenario(args.scenario)
    pitfall = unworkable_defaults(scenario)  # read before overrides: they re-set every field
    if pitfall:
        print(f"fjr run: warning: {pitfall}", file=sys.stderr)  # the first line a user sees
    scenario = apply_cli_overrides(scenario, args)
    if args.controller:
        scenario = scenario.with_overrides(**{"controller.approximator": args.controller})
    if args.expect:
        scenario = scenario.with_overrides(expect={**scenario.expect, **_bounds(args.expect)})
    if args.fault or args.fault_seed is not None:
        faults = scenario.faults.model_dump()
        faults["rule"] += [_fault_rule(text) for text in args.fault]
        if args.fault_seed is not None:
            faults["seed"] = args.fault_seed
        scenario = scenario.with_overrides(faults=faults)
    out_dir = Path(args.out) if args.out else Path("runs") / scenario.name
    show = not args.no_progress and sys.stderr.isatty()
    outcome = run_scenario(scenario, out_dir, show_progress=show, stops=stops, live=args.live)
    from bridge.expectations import Outcome, junit_xml

    outcomes = [Outcome(**item) for item in outcome.summary.get("expectations") or []]
    for item in outcomes:
        print(item.line())  # one line per expectation: value, bound, pass or FAIL
    if args.junit:
        Path(args.junit).write_bytes(junit_xml(scenario.name, outcomes, outcome.summary.get("wall_s") or 0.0))
    check = outcome.summary.get("plant_check") or {}
    for line in check.get("conversions", []):
        print(f"plant check: {line}", file=sys.stderr)  # what ran converted, said where it is seen
    for line in check.get("warnings", []):
        print(f"plant check: warning: {line}", file=sys.stderr)
    if outcome.summary.get("cycles_completed"):
        _print_summary(outcome.summary)  # figures only for a run that ran (none after a load error)
        written = sorted(
            p.name for p in outcome.out_dir.iterdir() if p.suffix in (".png", ".csv", ".log", ".blf", ".mcap")
        )
        print(f"  wrote: {', '.join(written)}")
    # The last line of stdout is the summary's path (scripts read it), when there is one.
    if (outcome.out_dir / "summary.json").is_file():
        print(outcome.out_dir / "summary.json")
    if outcome.exit_code != 0:
        print(f"fjr run: {outcome.message} (exit {outcome.exit_code})", file=sys.stderr)
    return outcome.exit_code


def _fault_rule(text: str) -> dict:
    """``STREAM[@NODE]:KIND=VALUE[,KIND=VALUE]`` as a [[faults.rule]] table (validated by the scenario)."""
    from bridge.scenario import ScenarioError

    head, sep, body = text.partition(":")
    stream, _, node = head.partition("@")
    if not sep or not stream or not body:
        raise ScenarioError(f"--fault: expected STREAM[@NODE]:KIND=VALUE[,KIND=VALUE], found {text!r}")
    rule: dict = {"stream": stream.strip()}
    try:
        if node:
            rule["node"] = int(node)
        for item in body.split(","):
            kind, eq, value = item.partition("=")
            if not eq:
                raise ValueError(item)
            kind = kind.strip()
            if kind == "gemodel":
                rule[kind] = [float(v) for v in value.split("/")]
            elif kind in ("distribution", "direction"):
                rule[kind] = value.strip()
            else:
                rule[kind] = float(value)
    except ValueError:
        raise ScenarioError(f"--fault: expected numbers as in command:loss=1, found {text!r}") from None
    return rule


def _bounds(pairs: list[str]) -> dict[str, float]:
    from bridge.scenario import ScenarioError

    bounds = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        try:
            bounds[key.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep:
            raise ScenarioError(f"--expect: expected KEY=NUMBER, found {pair!r}")
    return bounds


def _print_summary(summary: dict) -> None:
    tracking = summary.get("tracking") or {}
    frames = summary.get("frames", {})
    latency = summary.get("latency_us", {})

    def fmt(values: object) -> str:
        if isinstance(values, list):
            return " / ".join(fmt(v) for v in values)
        if values is None:
            return "–"
        return f"{values:.4g}" if isinstance(values, float) else str(values)

    lines = [
        f"scenario {summary.get('scenario')}: {summary.get('controller')} over {summary.get('transport')}, "
        f"{summary.get('mode')}, {summary.get('cycles_completed')}/{summary.get('cycles_planned')} cycles",
        f"  rms error 5 s–end (rad): {fmt(tracking.get('rms_error_rad'))}",
        f"  max error 5 s–end (rad): {fmt(tracking.get('max_error_after_5s_rad'))}",
        f"  max |u| after 1 s (N·m): {fmt(tracking.get('max_abs_torque_after_1s_nm'))}",
        f"  commands sent/received/lost/late: {frames.get('command', {}).get('sent')}/"
        f"{frames.get('command', {}).get('received')}/{frames.get('command', {}).get('lost')}/"
        f"{frames.get('command', {}).get('late')}",
        f"  command latency p50/p99/max (µs): {fmt(latency.get('p50'))} / {fmt(latency.get('p99'))} / "
        f"{fmt(latency.get('max'))}",
        f"  deadline misses: {summary.get('deadline_misses')}, "
        f"watchdog trips: {summary.get('watchdog_trips')}, "
        f"real-time factor: {fmt(summary.get('real_time_factor'))}",
        f"  bus load (if on CAN): {fmt(summary.get('bus_load_percent'))} %",
    ]
    print("\n".join(lines))
    warning = (summary.get("bus_load") or {}).get("warning")
    if warning:
        print(f"fjr run: warning: {warning} (summary.json bus_load)", file=sys.stderr)


def _register_hosts(subparsers: argparse._SubParsersAction) -> None:
    from bridge.hosts.main import add_host_arguments

    for name, help_text in (
        ("controller", "run only the controller process (point it at emulated or real drives)"),
        ("drive", "run only the drive emulator (plant FMU behind emulated drives)"),
    ):
        parser = subparsers.add_parser(name, help=help_text, description=help_text, epilog=RUN_EPILOG)
        add_host_arguments(parser)
        parser.set_defaults(handler=_cmd_host, role=name)


def _cmd_host(args: argparse.Namespace) -> int:
    from bridge.hosts.main import host_main
    from bridge.hosts.wiring import ROLE_CONTROLLER, ROLE_DRIVE

    return host_main(ROLE_CONTROLLER if args.role == "controller" else ROLE_DRIVE, args)


def _register_compare(subparsers: argparse._SubParsersAction) -> None:
    from bridge import compare

    compare.register(subparsers)


def _register_sweep(subparsers: argparse._SubParsersAction) -> None:
    from bridge.campaign import command

    command.register(subparsers)


def _register_gateway(subparsers: argparse._SubParsersAction) -> None:
    from bridge.hosts import gateway

    gateway.register(subparsers)


def _register_security(subparsers: argparse._SubParsersAction) -> None:
    from bridge import security_cli
    from bridge.hosts import router

    router.register(subparsers)
    security_cli.register(subparsers)


def _register_export(subparsers: argparse._SubParsersAction) -> None:
    export = subparsers.add_parser(
        "export",
        help="an existing run folder as an MCAP recording (Foxglove opens it)",
        description="Turn RUN_FOLDER's files (plant.csv, controller.csv, bus.log, scenario.json, "
        "drive.json, summary.json) into the recording fjr run writes as run.mcap: every frame raw and "
        "decoded, /joints, /events. Exit 0 written, 2 not a run folder (docs/results.md).",
    )
    export.add_argument("run_folder", help="a folder written by fjr run")
    export.add_argument("--mcap", action="store_true", required=True, help="write MCAP (the one format)")
    export.add_argument("--out", help="the file to write (default: RUN_FOLDER/run.mcap)")
    export.set_defaults(handler=_cmd_export)


def _cmd_export(args: argparse.Namespace) -> int:
    from pathlib import Path

    from bridge.results.recording import export_run_folder

    folder = Path(args.run_folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such run folder")
    try:
        written = export_run_folder(folder, args.out)
    except ValueError as exc:
        print(f"fjr export: error: {exc}", file=sys.stderr)
        return 2
    if written.get("warning"):
        print(f"fjr export: warning: {written['warning']}", file=sys.stderr)
    print(f"{written['file']}: {written['messages']} messages ({written['joints']} cycles)")
    return 0


def _register_replay(subparsers: argparse._SubParsersAction) -> None:
    replay = subparsers.add_parser(
        "replay",
        help="feed a run's recorded bus back through its controller, offline; or another controller",
        description="Read the controller's own record of the bus (RUN_FOLDER/controller_bus.log: every "
        "frame it received and sent, in that order) and feed the received frames to a fresh "
        "controller built from RUN_FOLDER/scenario.json: no transport, no clock, no plant. Every "
        "command it produces is compared bit for bit with the one recorded for the same cycle. With "
        "--set the same measurements go into another controller (a what-if, open loop): "
        "replay.png and replay.csv show both command series. A bus log of another tool (candump -L "
        ".log, .blf, .asc …) replays given --scenario. Writes replay.json and replay.csv "
        "(docs/replay.md).",
        epilog="exit codes: 0 every command equal; 10 a command differs (the first differing cycle in "
        "the last line; a what-if's commands differ by design); 2 the folder or log cannot be "
        "replayed (what is missing is named); 1 internal error.",
    )
    replay.add_argument(
        "run_folder", help="a run folder (fjr run, fjr controller), or a bus log with --scenario"
    )
    replay.add_argument(
        "--out",
        help="folder for replay.json, replay.csv, replay.png (default: RUN_FOLDER/replay; with --set "
        "RUN_FOLDER/what-if)",
    )
    replay.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a what-if: change the controller's scenario before the replay, e.g. --set "
        "controller.approximator=fuzzy (repeatable; VALUE parsed as TOML)",
    )
    replay.add_argument(
        "--scenario", help="the scenario of a bus log recorded by another tool (TOML or scenario.json)"
    )
    replay.set_defaults(handler=_cmd_replay)


def _cmd_replay(args: argparse.Namespace) -> int:
    from pathlib import Path

    from bridge.replay import EXIT_CANNOT_REPLAY, ReplayError, run_replay

    try:
        code, line, _report = run_replay(
            Path(args.run_folder),
            Path(args.out) if args.out else None,
            args.set,
            Path(args.scenario) if args.scenario else None,
        )
    except ReplayError as exc:
        print(f"fjr replay: error: {exc} (exit {EXIT_CANNOT_REPLAY})", file=sys.stderr)
        return EXIT_CANNOT_REPLAY
    print(line, file=sys.stderr if code else sys.stdout)
    return code


def user_errors() -> tuple[type[BaseException], ...]:
    """Exception types that mean "your input is wrong": printed as one line, no traceback."""
    from bridge.cycle.plant import PlantError
    from bridge.results.folder import RunFolderError
    from bridge.scenario import ScenarioError
    from bridge.transport import TransportError
    from controller.errors import OperatorParameterError, UnknownSignalError
    from fmu_plant.errors import FmuPlantError

    # Validation errors only: a bare ValueError is a bug and keeps its traceback.
    return (
        FmuPlantError,
        ScenarioError,
        PlantError,
        RunFolderError,
        TransportError,
        UnknownSignalError,
        OperatorParameterError,
        FileNotFoundError,
    )


#: One BLAS thread for fjr sweep, as Dask's nannies set it for their workers: set before numpy is
#: imported, so the client stays single-threaded until the engine starts and can fork the point
#: runners (bridge.campaign.guard.start_zygotes); the campaign does no linear algebra worth threads.
_SINGLE_THREAD_BLAS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def main(argv: Sequence[str] | None = None) -> int:
    if list(sys.argv[1:] if argv is None else argv)[:1] == ["sweep"]:
        import os

        for name in _SINGLE_THREAD_BLAS:
            os.environ.setdefault(name, "1")
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except user_errors() as exc:
        print(f"fjr {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"fjr {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # `fjr fmu info | head`: the reader left; say nothing more (stdout is gone).
        sys.stdout = None
        return 0


if __name__ == "__main__":
    sys.exit(main())
