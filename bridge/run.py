"""``fjr run``: one scenario end to end, drive emulator and controller as separate processes.

The orchestrator resolves the scenario (command-line overrides, a free loopback port for Zenoh, the
gear ratios both sides must agree on), writes it to the run folder, builds the FMU once, starts
both hosts, shows progress, and when both have ended merges their files into ``summary.json``,
``timeseries.csv`` and plots. On the ``virtual`` bus (in-process by nature) the two hosts run as
threads of this process instead.

A child that fails ends the run: the other is told to stop (SIGTERM, then SIGKILL after a grace
period), everything written so far is kept, and the run exits non-zero with the child's reason.
A child with no exit code (a host thread that died) is a failure, never a success.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bridge.cycle.assembly import plant_setup
from bridge.cycle.plant_check import check_plant
from bridge.expectations import evaluate
from bridge.hosts.controller_host import run_controller_host
from bridge.hosts.drive_host import run_drive_host
from bridge.hosts.inprocess_host import run_inprocess
from bridge.hosts.options import HostOptions
from bridge.hosts.report import (
    EXIT_CONFIG,
    EXIT_EXPECTATION,
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    EXIT_MEANINGS,
    EXIT_RECORDS,
    EXIT_TERMINATED,
)
from bridge.hosts.wiring import ROLE_CONTROLLER, ROLE_DRIVE, open_for_role
from bridge.results.folder import check_run_folder, estimated_run_bytes
from bridge.results.jsonio import write_json
from bridge.results.merge import merge_results
from bridge.scenario import Scenario
from bridge.transport import free_tcp_port

GRACE_S = 10.0
#: ``transport.kind`` of the one-process run (no transport at all).
INPROCESS = "inprocess"
#: The host processes, by their name in summary.json's ``processes``.
CHILD_MODULES = {
    "drive_emulator": "bridge.hosts.drive_process",
    "controller": "bridge.hosts.controller_process",
}
#: Files of an earlier run in the same folder that must not be mistaken for this run's.
RUN_FILES = (
    "summary.json",
    "drive.json",
    "controller.json",
    "plant.csv",
    "controller.csv",
    "timeseries.csv",
    "plant_check.json",
)


class _Terminated(KeyboardInterrupt):
    """SIGTERM to ``fjr run``, raised in the main thread: handled as Ctrl-C is, with its own code."""


def _stop_signal_of(exc: KeyboardInterrupt) -> signal.Signals:
    return signal.SIGTERM if isinstance(exc, _Terminated) else signal.SIGINT


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Any:
    """While the hosts run, SIGTERM interrupts like SIGINT (forwarded, files flushed, exit 143)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    raised = False

    def on_sigterm(_signum: int, _frame: Any) -> None:
        nonlocal raised
        if not raised:  # a second SIGTERM while the children wind down changes nothing
            raised = True
            raise _Terminated()

    previous = signal.signal(signal.SIGTERM, on_sigterm)
    try:
        yield
    finally:
        # Until the run folder is merged, a late SIGTERM must not cut the merge short.
        signal.signal(signal.SIGTERM, signal.SIG_IGN if raised else previous)


@dataclass
class RunOutcome:
    exit_code: int
    out_dir: Path
    summary: dict[str, Any]
    message: str


def resolve(scenario: Scenario) -> Scenario:
    """Fill in what must be decided once for both processes (the Zenoh port, the gear ratios)."""
    spec = scenario.transport
    if spec.kind == "zenoh" and spec.zenoh.mode == "peer" and not spec.zenoh.listen:
        endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        scenario = scenario.with_overrides(**{"transport.zenoh.listen": [endpoint]})
    if spec.kind == "virtual" and not spec.channel:
        scenario = scenario.with_overrides(
            **{"transport.channel": f"fjr-{os.getpid()}-{time.monotonic_ns()}"}
        )
    if scenario.drive.gear_ratio is None:
        # Builds the FMU once here and fails early on a bad plant; the controller then reads the
        # drives' gear ratios from the resolved scenario, never from the FMU.
        scenario = scenario.with_overrides(**{"drive.gear_ratio": plant_setup(scenario).gear_ratio})
    else:
        plant_setup(scenario)
    return scenario


class _Progress:
    """A rich progress bar on a terminal, quiet otherwise."""

    def __init__(self, enabled: bool, total: int, label: str) -> None:
        self._bar = None
        if enabled:
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            self._bar = Progress(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                TextColumn("{task.completed}/{task.total} cycles"),
                TimeElapsedColumn(),
                transient=False,
            )
            self._task = self._bar.add_task(label, total=total)
            self._bar.start()

    def update(self, k: int) -> None:
        if self._bar is not None:
            self._bar.update(self._task, completed=k)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None


def _run_threads(scenario: Scenario, out_dir: Path, progress: _Progress) -> dict[str, Any]:
    """Both hosts in this process (python-can ``virtual`` is an in-process bus)."""
    stop = threading.Event()
    codes: dict[str, int] = {}
    drive_transport = open_for_role(scenario, ROLE_DRIVE)
    controller_transport = open_for_role(scenario, ROLE_CONTROLLER)

    def host(role: str) -> None:
        try:
            if role == ROLE_DRIVE:
                options = HostOptions(
                    out_dir, stop, lambda k, n: progress.update(k), scenario.outputs.bus_log
                )
                codes[role] = run_drive_host(scenario, drive_transport, options)
            else:
                codes[role] = run_controller_host(scenario, controller_transport, HostOptions(out_dir, stop))
        except Exception:
            traceback.print_exc()
            codes[role] = EXIT_INTERNAL
        if codes[role] != 0:
            stop.set()

    threads = [
        threading.Thread(target=host, args=(role,), name=role) for role in (ROLE_DRIVE, ROLE_CONTROLLER)
    ]
    interrupted: str | None = None
    try:
        for thread in threads:
            thread.start()
        while any(t.is_alive() for t in threads):
            for thread in threads:
                thread.join(0.1)
    except KeyboardInterrupt as exc:
        interrupted = _stop_signal_of(exc).name
        stop.set()
        for thread in threads:
            thread.join()
    finally:
        drive_transport.close()
        controller_transport.close()
    pid = os.getpid()
    result: dict[str, Any] = {
        "drive_emulator": {"pid": pid, "exit_code": codes.get(ROLE_DRIVE), "thread": True},
        "controller": {"pid": pid, "exit_code": codes.get(ROLE_CONTROLLER), "thread": True},
    }
    if interrupted:
        result["interrupted"] = interrupted
    return result


def _run_inprocess(scenario: Scenario, out_dir: Path, progress: _Progress) -> dict[str, Any]:
    """Both sides in one loop of this process (``--transport inprocess``)."""
    options = HostOptions(out_dir, threading.Event(), lambda k, n: progress.update(k), False)
    previous: dict[int, Any] = {}

    def on_signal(signum: int, _frame: Any) -> None:
        # The loop ends at the next cycle with the files written (as a host does).
        if options.stop_signal is None:
            options.stop_signal = signum
        options.stop.set()  # type: ignore[union-attr]

    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGINT, signal.SIGTERM):
            previous[signum] = signal.signal(signum, on_signal)
    try:
        processes = run_inprocess(scenario, options)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    if options.stop_signal is not None:
        processes["interrupted"] = signal.Signals(options.stop_signal).name
    return processes


def _reader(stream: Any, lines: queue.Queue) -> None:
    for line in stream:
        lines.put(line)
    lines.put(None)


def _run_processes(
    scenario: Scenario, scenario_file: Path, out_dir: Path, progress: _Progress
) -> dict[str, Any]:
    # One BLAS thread per host: the 2-joint numerics gain nothing from more, and an idle OpenBLAS
    # worker spinning beside the loop cost ~60 µs of CPU per cycle (results are unchanged).
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}

    def command(name: str, *extra: str) -> list[str]:
        module = CHILD_MODULES[name]
        return [
            sys.executable,
            "-m",
            module,
            str(scenario_file),
            "--out",
            str(out_dir),
            "--quiet-exit",
            *extra,
        ]

    drive = subprocess.Popen(
        command("drive_emulator", "--progress"), stdout=subprocess.PIPE, text=True, env=env
    )
    controller = subprocess.Popen(command("controller"), env=env)
    children = {"drive_emulator": drive, "controller": controller}
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=_reader, args=(drive.stdout, lines), daemon=True).start()
    interrupted: str | None = None
    drive_cycling = False
    first_failure_at: float | None = None
    terminated = killed = False
    # A drive that lost its controller ends by itself once its watchdog and abort time have passed
    # in lockstep time; give it that long (plus start-up slack) before stopping it from outside.
    timing = scenario.timing
    abort_cycles = timing.abort_after_lost_ms / 1000.0 / timing.step_s
    grace_s = min(60.0, GRACE_S + abort_cycles * timing.lockstep_timeout_ms / 1000.0)
    try:
        while any(p.poll() is None for p in children.values()):
            try:
                line = lines.get(timeout=0.1)
            except queue.Empty:
                line = None
            if line:
                try:
                    progress.update(int(json.loads(line)["progress"]))
                    drive_cycling = True
                except (ValueError, KeyError, TypeError):
                    print(line, end="")
            failed = [p for p in children.values() if p.poll() not in (None, 0)]
            if failed and first_failure_at is None:
                first_failure_at = time.monotonic()
                # The drives notice a dead controller themselves (watchdog → safe torque off, then
                # the abort time); a controller whose drives died is stopped at once, and so are
                # drives still waiting at start-up for a controller that failed.
                if controller.poll() is None:
                    controller.send_signal(signal.SIGTERM)
                elif not drive_cycling and drive.poll() is None:
                    drive.send_signal(signal.SIGTERM)
            elapsed = time.monotonic() - first_failure_at if first_failure_at is not None else 0.0
            if first_failure_at is not None and elapsed > grace_s and not terminated:
                terminated = True
                for p in children.values():
                    if p.poll() is None:
                        p.send_signal(signal.SIGTERM)
            if first_failure_at is not None and elapsed > grace_s + GRACE_S and not killed:
                killed = True
                for p in children.values():
                    if p.poll() is None:
                        p.kill()
    except KeyboardInterrupt as exc:
        stop_signal = _stop_signal_of(exc)
        interrupted = stop_signal.name
        for p in children.values():
            if p.poll() is None:
                p.send_signal(stop_signal)
        deadline = time.monotonic() + GRACE_S
        for p in children.values():
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
    for p in children.values():
        p.wait()
    result: dict[str, Any] = {name: {"pid": p.pid, "exit_code": p.returncode} for name, p in children.items()}
    if interrupted:
        result["interrupted"] = interrupted
    return result


def verdict(processes: dict[str, Any]) -> tuple[int, str]:
    """The run's exit code and its one line, from the hosts' recorded exit codes and reasons.

    The drive's account comes first (it says what happened to the plant); a host stopped by the
    orchestrator after the other failed (130) is not the cause. No exit code is a failure.
    """
    hosts = {name: info for name, info in processes.items() if isinstance(info, dict)}
    codes = {name: info.get("exit_code") for name, info in hosts.items()}
    stopped_by = processes.get("interrupted")
    if stopped_by:
        code = EXIT_TERMINATED if stopped_by == "SIGTERM" else EXIT_INTERRUPTED
        killed = [name for name, c in codes.items() if c is not None and c < 0]
        if killed:
            names = ", ".join(f"{n.replace('_', ' ')} ({signal.Signals(-codes[n]).name})" for n in killed)
            return (
                code,
                f"{stopped_by}: {names} did not stop within {GRACE_S:g} s and was killed; "
                "its files may be incomplete",
            )
        return (
            code,
            f"{'terminated' if stopped_by == 'SIGTERM' else 'interrupted'} ({stopped_by}); files flushed",
        )
    if all(code == 0 for code in codes.values()):
        return 0, "completed"

    def line(name: str) -> str:
        code, reason = codes[name], hosts[name].get("reason", "")
        label = name.replace("_", " ")
        if code is None:
            return f"{label} ended without an exit code ({reason})"
        if code < 0:
            return f"{label} was killed by {signal.Signals(-code).name}"
        return f"{label} exited with {code} ({EXIT_MEANINGS.get(code, 'error')}): {reason}"

    failed = [name for name in ("drive_emulator", "controller") if codes.get(name) != 0]
    causes = [name for name in failed if codes[name] not in (EXIT_INTERRUPTED, None) and codes[name] > 0]
    name = (causes or failed)[0]
    code = codes[name]
    return (code if code is not None and code > 0 else EXIT_INTERNAL), line(name)


def run_scenario(scenario: Scenario, out_dir: Path, show_progress: bool = True) -> RunOutcome:
    """Run ``scenario`` end to end into ``out_dir``; never raises for a failed run (see exit_code).

    Raises :class:`~bridge.results.folder.RunFolderError` before anything runs when the folder
    cannot take the run, and the scenario's own load errors.
    """
    check_run_folder(out_dir, estimated_run_bytes(scenario))
    for stale in RUN_FILES:
        (out_dir / stale).unlink(missing_ok=True)
    # The plant check before any process starts: the table goes into the run folder either way.
    check = check_plant(scenario)
    write_json(out_dir / "plant_check.json", check.as_dict())
    if not check.ok:
        # Nothing started: the run folder says why (summary.json), the message names every mismatch.
        summary = {"exit_code": EXIT_CONFIG, "plant_check": check.as_dict(), "cycles_completed": 0}
        write_json(out_dir / "summary.json", summary)
        if len(check.errors) == 1:
            message = f"plant check: {check.errors[0]}"
        else:
            message = f"plant check: {len(check.errors)} mismatches:\n  " + "\n  ".join(check.errors)
        return RunOutcome(EXIT_CONFIG, out_dir, summary, message)
    scenario = resolve(scenario)
    scenario_file = out_dir / "scenario.json"
    data = scenario.model_dump(mode="json")
    data["source"] = scenario.source
    scenario_file.write_text(json.dumps(data, indent=2) + "\n")
    progress = _Progress(
        show_progress, scenario.timing.n_steps, f"{scenario.name} [{scenario.transport.kind}]"
    )
    started = time.monotonic()
    previous_sigterm = signal.getsignal(signal.SIGTERM)
    try:
        with _sigterm_as_interrupt():
            if scenario.transport.kind == INPROCESS:
                processes = _run_inprocess(scenario, out_dir, progress)
            elif scenario.transport.kind == "virtual":
                processes = _run_threads(scenario, out_dir, progress)
            else:
                processes = _run_processes(scenario, scenario_file, out_dir, progress)
        progress.close()
        try:
            summary = merge_results(scenario, out_dir, processes, time.monotonic() - started)
        except OSError as exc:  # the folder filled up or went away during the run
            summary = {"processes": processes, "cycles_completed": 0}
            message = f"the run folder could not be written: {exc}"
            return RunOutcome(EXIT_RECORDS, out_dir, summary, message)
    finally:
        progress.close()
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, previous_sigterm)
    code, message = verdict(summary["processes"])
    problems = summary.get("drive_problems") or []
    if problems and code not in (0, 7):
        # The run ended for another reason, but the arm was unpowered before: the line says both.
        message += f"; before that, {problems[0]}" + (
            f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        )
    if scenario.expect:
        code, message = _judge(scenario, out_dir, summary, code, message)
    return RunOutcome(code, out_dir, summary, message)


def _judge(
    scenario: Scenario, out_dir: Path, summary: dict[str, Any], code: int, message: str
) -> tuple[int, str]:
    """The scenario's [expect] against the run; summary.json gets ``expectations``.

    With an ``exit_code`` expectation the expectations are the verdict: 0 when all hold, else 9.
    Without, a run that failed keeps its own code (its failure comes first); a run that completed
    exits 9 when an expectation fails.
    """
    summary["run_exit_code"] = code
    outcomes = evaluate(scenario.expect, summary)
    summary["expectations"] = [outcome.as_dict() for outcome in outcomes]
    write_json(out_dir / "summary.json", summary)
    failed = [outcome for outcome in outcomes if not outcome.passed]
    reasons = "; ".join(outcome.line().removeprefix("expect ").removesuffix("  FAIL") for outcome in failed)
    expected_code = "exit_code" in scenario.expect
    if code != 0 and not expected_code:
        return code, message + (f"; and {len(failed)} expectation(s) failed: {reasons}" if failed else "")
    if failed:
        return EXIT_EXPECTATION, f"{len(failed)} of {len(outcomes)} expectations failed: {reasons}"
    if expected_code and code != 0:
        return 0, f"completed as expected: exit {code} ({message})"
    return 0, message
