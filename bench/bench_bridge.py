"""Bridge benchmark (issue 4): lockstep real-time factor and realtime latency of the paper scenario.

Prints, in one run (no asserts):

* in-process loop without a transport (``run_closed_loop``, quantize False and True);
* lockstep over python-can ``virtual`` (drive and controller hosts as two threads of one process);
* lockstep over python-can ``udp_multicast`` between two processes inside a network namespace this
  script creates (needs root; skipped with the reason otherwise);
* realtime mode at 1 kHz for ``--realtime-seconds`` (default 60 s): command latency p50/p99/max
  (Sync sent → command received, measured by the drive host) and deadline misses.

Real-time factor (RTF) = simulated seconds / wall seconds of the cycle loop (start-up excluded).
Every transported run is a real ``bridge.run.run_scenario`` (the ``fjr run`` code path) executed in a
fresh child interpreter, so the figures are what ``fjr run`` reports in ``summary.json``.

Run: ``.venv/bin/python bench/bench_bridge.py [--duration 3] [--realtime-seconds 60] [--repeat 1]``.
The machine is shared: figures vary with its load; ``--repeat`` reports the best of N.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
#: Scenario overrides applied to every run of this benchmark (set from the command line).
COMMON_OVERRIDES: dict[str, Any] = {}


class SkippedError(Exception):
    """A measurement that cannot be made here (the message says why)."""


# ---- one run of the real orchestrator, in a child interpreter ---------------------------------
def child_run(spec_json: str, out_dir: str) -> None:
    """``run_scenario`` of paper.toml with the given overrides (called in the child)."""
    from bridge.run import run_scenario
    from bridge.scenario import load_scenario

    spec = json.loads(spec_json)
    scenario = load_scenario(PAPER).with_overrides(**spec)
    outcome = run_scenario(scenario, Path(out_dir), show_progress=False)
    if outcome.exit_code != 0:
        print(f"run failed ({outcome.exit_code}): {outcome.message}", file=sys.stderr)
    sys.exit(outcome.exit_code)


def run_transported(
    overrides: dict[str, Any], netns: str | None = None, timeout: float = 900
) -> dict[str, Any]:
    """Run the paper scenario with ``overrides`` through ``run_scenario``; return its summary.json."""
    spec = {"outputs.plots": False, **COMMON_OVERRIDES, **overrides}
    with tempfile.TemporaryDirectory(prefix="fjr-bench-") as tmp:
        command = [sys.executable, str(Path(__file__).resolve()), "--child-run", json.dumps(spec), tmp]
        if netns is not None:
            command = ["ip", "netns", "exec", netns, *command]
        result = subprocess.run(
            command, capture_output=True, text=True, timeout=timeout, check=False, cwd=ROOT
        )
        summary_path = Path(tmp) / "summary.json"
        reason = result.stderr.strip().splitlines()[-1] if result.stderr.strip() else ""
        if not summary_path.is_file():
            raise RuntimeError(f"run {spec} failed (exit {result.returncode}) without a summary: {reason}")
        summary = json.loads(summary_path.read_text())
        # A failed run still has figures worth printing (how far it got); the failure is shown too.
        summary["bench_failure"] = None if result.returncode == 0 else f"exit {result.returncode}: {reason}"
        return summary


@contextmanager
def network_namespace() -> Iterator[str]:
    """tests/netns_util.network_namespace (lo up, multicast route); SkippedError when unavailable."""
    sys.path.insert(0, str(ROOT / "tests"))
    try:
        from netns_util import NetnsUnavailableError
        from netns_util import network_namespace as make_namespace
    finally:
        sys.path.pop(0)
    try:
        context = make_namespace()
        name = context.__enter__()
    except NetnsUnavailableError as exc:
        raise SkippedError(str(exc)) from None
    try:
        yield name
    finally:
        context.__exit__(None, None, None)


# ---- measurements ------------------------------------------------------------------------------
def in_process(duration_s: float, quantize: bool) -> dict[str, Any]:
    """run_closed_loop: wall and CPU time per cycle (the CPU figure is less sensitive to load)."""
    from bridge.cycle.loop import run_closed_loop
    from bridge.scenario import load_scenario

    scenario = load_scenario(PAPER).with_overrides(**{**COMMON_OVERRIDES, "timing.duration_s": duration_s})
    run_closed_loop(scenario.with_overrides(**{"timing.duration_s": 0.1}), quantize=quantize)  # warm-up
    wall0, cpu0 = time.perf_counter(), time.process_time()
    result = run_closed_loop(scenario, quantize=quantize)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    cycles = result.drive_record.rows
    return {
        "real_time_factor": duration_s / wall,
        "wall_us_per_cycle": wall / cycles * 1e6,
        "cpu_us_per_cycle": cpu / cycles * 1e6,
    }


def lockstep(transport: str, duration_s: float, netns: str | None, bus_log: bool) -> dict[str, Any]:
    summary = run_transported(
        {
            "transport.kind": transport,
            "timing.mode": "lockstep",
            "timing.duration_s": duration_s,
            "outputs.bus_log": bus_log,
        },
        netns,
    )
    return {
        "real_time_factor": summary["real_time_factor"] or 0.0,
        "wall_us_per_cycle": summary["timing"].get("wall_s", 0.0) / max(1, summary["cycles_completed"]) * 1e6,
        "latency_us": summary["latency_us"],
        "command_lost": summary["frames"]["command"]["lost"],
        "lockstep_timeouts": summary["timing"].get("lockstep_timeouts"),
        "failure": summary["bench_failure"],
    }


def realtime(transport: str, seconds: float, netns: str | None, bus_log: bool) -> dict[str, Any]:
    summary = run_transported(
        {
            "transport.kind": transport,
            "timing.mode": "realtime",
            "timing.duration_s": seconds,
            "outputs.bus_log": bus_log,
        },
        netns,
        timeout=seconds * 3 + 120,
    )
    cycles = summary["cycles_completed"]
    misses = summary["deadline_misses"]
    return {
        "cycles": cycles,
        "deadline_misses": misses,
        "deadline_miss_percent": 100.0 * misses / cycles if cycles else None,
        "latency_us": summary["latency_us"],
        "release_lateness_us": summary["timing"].get("release_lateness_us"),
        "cycle_work_us": summary["timing"].get("cycle_work_us"),
        "command_lost": summary["frames"]["command"]["lost"],
        "command_late": summary["frames"]["command"]["late"],
        "failure": summary["bench_failure"],
    }


def best_of(repeat: int, measure: Any) -> dict[str, Any]:
    """The run with the highest real-time factor of ``repeat`` runs (the machine is shared)."""
    results = [measure() for _ in range(max(1, repeat))]
    return max(results, key=lambda r: r.get("real_time_factor") or 0.0)


# ---- printing ------------------------------------------------------------------------------------
def fmt_latency(latency: dict[str, Any] | None) -> str:
    if not latency or latency.get("p50") is None:
        return "latency n/a"
    return f"latency p50 {latency['p50']:.0f} us, p99 {latency['p99']:.0f} us, max {latency['max']:.0f} us"


def print_lockstep(label: str, result: dict[str, Any]) -> None:
    line = (
        f"  {label:<34} RTF {result['real_time_factor']:6.2f}   {result['wall_us_per_cycle']:7.1f} us/cycle"
    )
    if "cpu_us_per_cycle" in result:
        line += f" (CPU {result['cpu_us_per_cycle']:.1f} us/cycle)"
    if "latency_us" in result:
        line += f"   round trip {fmt_latency(result['latency_us'])}"
        if result.get("command_lost") or result.get("lockstep_timeouts"):
            line += f"   lost {result['command_lost']} timeouts {result['lockstep_timeouts']}"
    if result.get("failure"):
        line += f"   RUN FAILED ({result['failure']})"
    print(line, flush=True)


def print_realtime(label: str, result: dict[str, Any]) -> None:
    percent = result["deadline_miss_percent"]
    print(
        f"  {label:<34} {result['cycles']} cycles, deadline misses {result['deadline_misses']}"
        f" ({percent if percent is None else round(percent, 3)} %),"
        f" command {fmt_latency(result['latency_us'])}",
        flush=True,
    )
    if result.get("failure"):
        print(f"  {'':<34} RUN FAILED ({result['failure']})", flush=True)
    work = result.get("cycle_work_us") or {}
    late = result.get("release_lateness_us") or {}
    if work.get("p50") is not None:
        print(
            f"  {'':<34} drive cycle work p50 {work['p50']:.0f} / p99 {work['p99']:.0f} us,"
            f" release lateness p50 {late['p50']:.0f} / p99 {late['p99']:.0f} / max {late['max']:.0f} us,"
            f" commands lost {result['command_lost']} late {result['command_late']}",
            flush=True,
        )


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--feedback-layout",
        choices=("compact", "split", "fd"),
        help="drive.feedback_layout for every run (default: the scenario's)",
    )


def apply_common_arguments(args: argparse.Namespace) -> str:
    """Set COMMON_OVERRIDES from the arguments; returns the feedback layout in use."""
    from bridge.scenario import load_scenario

    if args.feedback_layout:
        COMMON_OVERRIDES["drive.feedback_layout"] = args.feedback_layout
    return load_scenario(PAPER).with_overrides(**COMMON_OVERRIDES).drive.feedback_layout


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_arguments(parser)
    parser.add_argument("--duration", type=float, default=3.0, help="simulated seconds per lockstep run")
    parser.add_argument(
        "--realtime-seconds", type=float, default=60.0, help="length of the realtime run (0: skip)"
    )
    parser.add_argument(
        "--realtime-transport",
        choices=("udp_multicast", "virtual", "zenoh"),
        default="udp_multicast",
        help="transport of the realtime run (udp_multicast runs inside a network namespace)",
    )
    parser.add_argument("--repeat", type=int, default=1, help="lockstep runs per figure; the best is shown")
    parser.add_argument("--no-bus-log", action="store_true", help="runs without the bus.log/bus.blf recorder")
    parser.add_argument("--child-run", nargs=2, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child_run:
        child_run(*args.child_run)
        return
    bus_log = not args.no_bus_log
    layout = apply_common_arguments(args)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs, load {load:.2f}; paper scenario, "
        f"{layout} feedback layout, lockstep {args.duration:g} s simulated,"
        f" bus log {'on' if bus_log else 'off'}"
    )
    print("lockstep real-time factor (simulated s / wall s):")
    for quantize in (False, True):
        result = best_of(args.repeat, lambda q=quantize: in_process(args.duration, q))
        print_lockstep(f"in-process, quantize={quantize}", result)
    result = best_of(args.repeat, lambda: lockstep("virtual", args.duration, None, bus_log))
    print_lockstep("virtual (2 threads, 1 process)", result)
    try:
        with network_namespace() as netns:
            result = best_of(args.repeat, lambda: lockstep("udp_multicast", args.duration, netns, bus_log))
            print_lockstep("udp_multicast (2 processes, netns)", result)
    except SkippedError as exc:
        print(f"  udp_multicast (2 processes, netns)  skipped: {exc}")
    if args.realtime_seconds > 0:
        kind = args.realtime_transport
        print(f"realtime at 1 kHz, {args.realtime_seconds:g} s over {kind}:")
        try:
            if kind == "udp_multicast":
                with network_namespace() as netns:
                    result = realtime(kind, args.realtime_seconds, netns, bus_log)
            else:
                result = realtime(kind, args.realtime_seconds, None, bus_log)
            print_realtime(kind, result)
        except SkippedError as exc:
            print(f"  {kind} skipped: {exc}")


if __name__ == "__main__":
    main()
