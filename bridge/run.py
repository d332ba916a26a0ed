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
    EXIT_PEER_LOST,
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
    "tracking.png",
    "torque.png",
    "bus.log",
    "bus.blf",
    "controller_bus.log",
    "drive.mcap",
    "controller.mcap",
    "run.mcap",
    "live.json",
)


#: After a second SIGINT / SIGTERM, how long a host still gets to write its files before it is killed.
HURRY_S = 1.0
#: How long a host whose peer was lost (exit 3) leaves that peer to end by itself before fjr run
#: stops it: a peer that failed on its own is then the verdict, with its reason.
PEER_LOST_WAIT_S = 3.0


class StopRequests:
    """SIGINT and SIGTERM to ``fjr run`` while it runs, as flags the loops read (never an exception).

    The first signal asks the hosts to stop: it is forwarded, they flush their files, and its code
    (130 SIGINT, 143 SIGTERM) is the run's. Any later one (a terminal's second Ctrl-C, ``timeout``'s
    follow-up, a CI runner's SIGTERM) only hurries the end: a host still running after
    :data:`HURRY_S` is killed and the plots are skipped, but the orchestrator still reaps every
    host, merges what was written and says in summary.json what was not. An exception would have
    left the hosts running and the summary unwritten (issue 21, defect 5).
    """

    def __init__(self) -> None:
        self.signals: list[str] = []
        self.requested = threading.Event()
        self.hurry = threading.Event()
        self._listeners: list[Any] = []

    @property
    def first(self) -> signal.Signals | None:
        return signal.Signals[self.signals[0]] if self.signals else None

    def on_first(self, listener: Any) -> None:
        """Call ``listener(signum)`` on the first request (now, if there was one already)."""
        self._listeners.append(listener)
        if self.first is not None:
            listener(self.first)

    def _handle(self, signum: int, _frame: Any) -> None:
        self.signals.append(signal.Signals(signum).name)
        if len(self.signals) == 1:
            self.requested.set()
            for listener in self._listeners:
                listener(signal.Signals(signum))
        else:
            self.hurry.set()

    def install(self) -> dict[int, Any]:
        """Handle both signals from now on, in the main thread (elsewhere a no-op); returns the
        handlers they had."""
        if threading.current_thread() is not threading.main_thread():
            return {}
        return {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM)}

    @contextlib.contextmanager
    def installed(self, for_a_command: bool = False) -> Any:
        """:meth:`install` for a block, the previous handlers restored after it.

        ``for_a_command`` (``fjr run``, ``fjr sweep``: the block is the whole command): when a stop
        was requested, all that is left after the block is to exit, so a further request is ignored
        from then on — left to Python, whose shutdown restores the default action, it would kill
        the process mid-exit and turn the command's exit code (130 / 143) into a death by signal.
        """
        previous = self.install()
        try:
            yield self
        finally:
            for signum, handler in previous.items():
                stopped = for_a_command and self.signals
                signal.signal(signum, signal.SIG_IGN if stopped else handler)

    def as_dict(self) -> dict[str, Any]:
        return {"signals": list(self.signals), "hurried": self.hurry.is_set()}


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
        endpoint = f"{spec.zenoh.scheme}/127.0.0.1:{free_tcp_port()}"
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


def _run_threads(
    scenario: Scenario, out_dir: Path, progress: _Progress, stops: StopRequests, live_socket: str | None
) -> dict[str, Any]:
    """Both hosts in this process (python-can ``virtual`` is an in-process bus)."""
    stop = threading.Event()
    codes: dict[str, int] = {}
    drive_transport = open_for_role(scenario, ROLE_DRIVE)
    controller_transport = open_for_role(scenario, ROLE_CONTROLLER)
    options = {
        ROLE_DRIVE: HostOptions(out_dir, stop, lambda k, n: progress.update(k), scenario.outputs.bus_log),
        ROLE_CONTROLLER: HostOptions(out_dir, stop, None, scenario.outputs.bus_log),
    }
    for host_options in options.values():
        host_options.mcap, host_options.live_socket = scenario.outputs.mcap, live_socket

    def on_stop(signum: signal.Signals) -> None:
        for host_options in options.values():
            host_options.stop_signal = signum  # the hosts' exit code: 130 / 143
        stop.set()

    stops.on_first(on_stop)

    def host(role: str) -> None:
        try:
            runner = run_drive_host if role == ROLE_DRIVE else run_controller_host
            transport = drive_transport if role == ROLE_DRIVE else controller_transport
            codes[role] = runner(scenario, transport, options[role])
        except Exception:
            traceback.print_exc()
            codes[role] = EXIT_INTERNAL
        if codes[role] != 0:
            stop.set()

    threads = [
        threading.Thread(target=host, args=(role,), name=role) for role in (ROLE_DRIVE, ROLE_CONTROLLER)
    ]
    try:
        for thread in threads:
            thread.start()
        while any(t.is_alive() for t in threads):
            for thread in threads:
                thread.join(0.1)
    finally:
        drive_transport.close()
        controller_transport.close()
    pid = os.getpid()
    result: dict[str, Any] = {
        "drive_emulator": {"pid": pid, "exit_code": codes.get(ROLE_DRIVE), "thread": True},
        "controller": {"pid": pid, "exit_code": codes.get(ROLE_CONTROLLER), "thread": True},
    }
    if stops.first is not None:
        result["interrupted"] = stops.first.name
    return result


def _run_inprocess(
    scenario: Scenario, out_dir: Path, progress: _Progress, stops: StopRequests, live_socket: str | None
) -> dict[str, Any]:
    """Both sides in one loop of this process (``--transport inprocess``)."""
    options = HostOptions(out_dir, threading.Event(), lambda k, n: progress.update(k), False)
    options.mcap, options.live_socket = scenario.outputs.mcap, live_socket

    def on_stop(signum: signal.Signals) -> None:
        # The loop ends at the next cycle with the files written (as a host does).
        options.stop_signal = signum
        options.stop.set()  # type: ignore[union-attr]

    stops.on_first(on_stop)
    processes = run_inprocess(scenario, options)
    if stops.first is not None:
        processes["interrupted"] = stops.first.name
    return processes


def _reader(stream: Any, lines: queue.Queue) -> None:
    for line in stream:
        lines.put(line)
    lines.put(None)


class _Child:
    """One host process and the moment it ended (a waiter thread reaps it as soon as it does)."""

    def __init__(self, name: str, process: subprocess.Popen) -> None:
        self.name = name
        self.process = process
        self.ended_at: float | None = None
        #: The signal fjr run sent it and why (None: it ended on its own).
        self.stopped_by_run: str | None = None
        self.killed_by_run = False
        self._waiter = threading.Thread(target=self._wait, name=f"wait-{name}", daemon=True)
        self._waiter.start()

    def _wait(self) -> None:
        self.process.wait()
        self.ended_at = time.monotonic()

    @property
    def running(self) -> bool:
        return self.ended_at is None

    @property
    def failed(self) -> bool:
        return self.ended_at is not None and self.process.returncode != 0

    def stop(self, signum: signal.Signals, why: str) -> None:
        if self.running:
            self.stopped_by_run = self.stopped_by_run or f"{signum.name} ({why})"
            with contextlib.suppress(ProcessLookupError):
                self.process.send_signal(signum)

    def kill(self, why: str) -> None:
        if self.running:
            self.stopped_by_run = f"SIGKILL ({why})"
            self.killed_by_run = True
            with contextlib.suppress(ProcessLookupError):
                self.process.kill()

    def reap(self) -> None:
        self._waiter.join()

    def as_dict(self) -> dict[str, Any]:
        info: dict[str, Any] = {"pid": self.process.pid, "exit_code": self.process.returncode}
        if self.stopped_by_run:
            info["stopped_by_run"] = self.stopped_by_run
        return info


def _run_processes(
    scenario: Scenario,
    scenario_file: Path,
    out_dir: Path,
    progress: _Progress,
    stops: StopRequests,
    live_socket: str | None,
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
            *(["--live-socket", live_socket] if live_socket else []),
            *extra,
        ]

    drive_process = subprocess.Popen(
        command("drive_emulator", "--progress"), stdout=subprocess.PIPE, text=True, env=env
    )
    drive = _Child("drive_emulator", drive_process)
    controller = _Child("controller", subprocess.Popen(command("controller"), env=env))
    children = {"drive_emulator": drive, "controller": controller}
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=_reader, args=(drive_process.stdout, lines), daemon=True).start()
    drive_cycling = False
    first_failure_at: float | None = None
    stop_peer_at: float | None = None  # when the host still running after a failure is stopped
    terminated = killed = False
    # After a stop request: when the hosts still running are killed (a second request brings it near).
    stop_deadline: float | None = None
    hurried = False
    # A drive that lost its controller ends by itself once its watchdog and abort time have passed
    # in lockstep time; give it that long (plus start-up slack) before stopping it from outside.
    timing = scenario.timing
    abort_cycles = timing.abort_after_lost_ms / 1000.0 / timing.step_s
    grace_s = min(60.0, GRACE_S + abort_cycles * timing.lockstep_timeout_ms / 1000.0)
    while any(child.running for child in children.values()):
        try:
            line = lines.get(timeout=0.05)
        except queue.Empty:
            line = None
        if line:
            try:
                progress.update(int(json.loads(line)["progress"]))
                drive_cycling = True
            except (ValueError, KeyError, TypeError):
                print(line, end="")
        now = time.monotonic()
        if stops.requested.is_set() and stop_deadline is None:
            first = stops.first
            assert first is not None
            for child in children.values():
                child.stop(first, "stop request")
            stop_deadline = now + GRACE_S
        if stops.hurry.is_set() and not hurried and stop_deadline is not None:
            hurried = True
            stop_deadline = min(stop_deadline, now + HURRY_S)
        if stop_deadline is not None and now > stop_deadline:
            for child in children.values():
                child.kill("did not stop in time after the stop request")
        failed = [child for child in children.values() if child.failed]
        if failed and first_failure_at is None and stop_deadline is None:
            first_failure_at = now
            first_child = min(failed, key=lambda child: child.ended_at or now)
            first = first_child.name.replace("_", " ")
            # A host that only lost its peer most often lost it because the peer is failing and
            # still writing its files (a realtime watchdog trips within 0.1 s of the peer's
            # error): the peer gets PEER_LOST_WAIT_S to end on its own and say why.
            if first_child.process.returncode == EXIT_PEER_LOST:
                stop_peer_at = now + PEER_LOST_WAIT_S
            else:
                stop_peer_at = now
        if first_failure_at is not None and stop_peer_at is not None and now >= stop_peer_at:
            stop_peer_at = None
            # The drives notice a dead controller themselves (watchdog → safe torque off, then
            # the abort time); a controller whose drives died is stopped, and so are drives
            # still waiting at start-up for a controller that failed.
            if controller.running and stop_deadline is None:
                controller.stop(signal.SIGTERM, f"the {first} had failed")
            elif not drive_cycling and drive.running and stop_deadline is None:
                drive.stop(signal.SIGTERM, f"the {first} had failed")
        elapsed = now - first_failure_at if first_failure_at is not None else 0.0
        if first_failure_at is not None and elapsed > grace_s and not terminated:
            terminated = True
            for child in children.values():
                child.stop(signal.SIGTERM, f"still running {grace_s:g} s after the {first} had failed")
        if first_failure_at is not None and elapsed > grace_s + GRACE_S and not killed:
            killed = True
            for child in children.values():
                child.kill(f"still running {grace_s + GRACE_S:g} s after the {first} had failed")
    for child in children.values():
        child.reap()
    result: dict[str, Any] = {name: child.as_dict() for name, child in children.items()}
    # Who failed first decides the verdict: the order in which the hosts ended non-zero, except
    # that a host which only lost its peer (exit 3) comes after a peer that ended with an error
    # of its own: the peer's failure is why it was lost, even when the peer took longer to end
    # (it writes its files first; a realtime watchdog trips 0.1 s after the peer went quiet).
    ended = sorted((c for c in children.values() if c.failed), key=lambda c: c.ended_at or 0.0)
    result["ended_order"] = [child.name for child in ended]
    own = [c for c in ended if _failed_on_its_own(c.process.returncode, bool(c.stopped_by_run))]
    lost = [c for c in ended if c not in own]
    result["failure_order"] = [child.name for child in (own + lost if own else ended)]
    if stops.first is not None:
        result["interrupted"] = stops.first.name
    return result


def _failed_on_its_own(code: int | None, stopped_by_run: bool) -> bool:
    """A host's failure was its own: not a lost peer, and not fjr run's stop (unless it then
    ended with an error of its own — plant, controller, records — so it was already failing)."""
    if code is None or code == 0 or code == EXIT_PEER_LOST:
        return False
    return not stopped_by_run or 0 < code < EXIT_INTERRUPTED


def _signal_name(code: int) -> str:
    try:
        return signal.Signals(-code).name
    except ValueError:
        return f"signal {-code}"


def _host_line(name: str, info: dict[str, Any]) -> str:
    """How one host ended, as a clause of the run's line."""
    code, reason = info.get("exit_code"), info.get("reason", "")
    label = name.replace("_", " ")
    if code is None:
        return f"{label} ended without an exit code ({reason})"
    if code < 0:
        return f"{label} was killed by signal {-code} ({_signal_name(code)})"
    return f"{label} exited with {code} ({EXIT_MEANINGS.get(code, 'error')}): {reason}"


def verdict(processes: dict[str, Any]) -> tuple[int, str]:
    """The run's exit code and its one line, from the hosts' recorded exit codes and reasons.

    The cause is the host that failed first (``failure_order``, the order the hosts ended non-zero),
    never one that ``fjr run`` itself stopped afterwards (``stopped_by_run``), nor one that only lost
    its peer (exit 3) when the peer failed on its own. Without that record
    (threads, an older summary) the drive's account comes first (it says what happened to the
    plant) and a host that ended 130 is taken for one the run stopped. A host killed by a signal is
    exit 1; no exit code is a failure.
    """
    hosts = {name: info for name, info in processes.items() if isinstance(info, dict)}
    codes = {name: info.get("exit_code") for name, info in hosts.items()}
    stopped_by = processes.get("interrupted")
    if stopped_by:
        code = EXIT_TERMINATED if stopped_by == "SIGTERM" else EXIT_INTERRUPTED
        killed = [n for n, info in hosts.items() if str(info.get("stopped_by_run", "")).startswith("SIGKILL")]
        if not killed and "failure_order" not in processes:  # an older record: a signal death was ours
            killed = [name for name, c in codes.items() if c is not None and c < 0]
        if killed:
            names = ", ".join(f"{n.replace('_', ' ')} ({_signal_name(codes[n] or -9)})" for n in killed)
            return (
                code,
                f"{stopped_by}: {names} did not stop in time and was killed; its files may be incomplete",
            )
        died = [name for name, c in codes.items() if c is not None and c < 0]
        if died:
            names = ", ".join(f"{n.replace('_', ' ')} ({_signal_name(codes[n] or -2)})" for n in died)
            return code, f"{stopped_by}: {names} ended by the signal before writing its files"
        return (
            code,
            f"{'terminated' if stopped_by == 'SIGTERM' else 'interrupted'} ({stopped_by}); files flushed",
        )
    if all(code == 0 for code in codes.values()):
        return 0, "completed"
    order = list(processes.get("failure_order") or ())
    for name in ("drive_emulator", "controller", *hosts):
        if name in hosts and name not in order:
            order.append(name)
    failed = [name for name in order if codes.get(name) != 0]
    recorded = "failure_order" in processes

    def stopped(name: str) -> bool:
        # Without the processes' record (one process: threads, in-process), 130 is the stop event.
        # A host fjr run signalled that still ended with an error of its own (plant, controller,
        # records …) was already failing: its code says so, and it is a cause.
        code = codes[name]
        if hosts[name].get("stopped_by_run"):
            return not _failed_on_its_own(code, True)
        return not recorded and code == EXIT_INTERRUPTED

    causes = [name for name in failed if not stopped(name) and codes[name] is not None]
    # A host that lost its peer (exit 3) is the cause only when no other host failed on its own:
    # the peer's failure is why it was lost, and it can be reaped first (the peer's session, and
    # with it its liveliness, closes before that process has written its files and ended).
    own = [name for name in causes if codes[name] != EXIT_PEER_LOST and (recorded or codes[name] > 0)]
    name = (own or causes or failed)[0]
    code = codes[name]
    line = _host_line(name, hosts[name])
    others = [other for other in failed if other != name]
    for other in others:
        if stopped(other):
            line += f"; the {other.replace('_', ' ')} was then stopped by fjr run"
        else:
            line += f"; then {_host_line(other, hosts[other])}"
    return (code if code is not None and code > 0 else EXIT_INTERNAL), line


def run_scenario(
    scenario: Scenario,
    out_dir: Path,
    show_progress: bool = True,
    stops: StopRequests | None = None,
    live: str | None = None,
) -> RunOutcome:
    """Run ``scenario`` end to end into ``out_dir``; never raises for a failed run (see exit_code).

    Raises :class:`~bridge.results.folder.RunFolderError` before anything runs when the folder
    cannot take the run, and the scenario's own load errors. SIGINT and SIGTERM are handled as
    :class:`StopRequests` for the whole run (``stops``: ones the caller installed earlier, e.g.
    ``fjr run`` before it loads the scenario): the summary is always written and no host is left
    running. ``live``: ``HOST:PORT`` of a Foxglove WebSocket view of the run (bridge.results.live).
    """
    if stops is not None:
        return _run_scenario(scenario, out_dir, show_progress, stops, live)
    with StopRequests().installed() as own:
        return _run_scenario(scenario, out_dir, show_progress, own, live)


def _interrupted_before_start(out_dir: Path, stops: StopRequests, where: str) -> RunOutcome:
    first = stops.first
    assert first is not None
    code = EXIT_TERMINATED if first == signal.SIGTERM else EXIT_INTERRUPTED
    message = f"{'terminated' if code == EXIT_TERMINATED else 'interrupted'} ({first.name}) {where}"
    summary = {
        "exit_code": code,
        "cycles_completed": 0,
        "processes": {"interrupted": first.name},
        "interruption": stops.as_dict(),
        "verdict": {"exit_code": code, "message": message},
    }
    write_json(out_dir / "summary.json", summary)
    return RunOutcome(code, out_dir, summary, message)


def _run_scenario(
    scenario: Scenario, out_dir: Path, show_progress: bool, stops: StopRequests, live: str | None
) -> RunOutcome:
    check_run_folder(out_dir, estimated_run_bytes(scenario))
    for stale in RUN_FILES:
        (out_dir / stale).unlink(missing_ok=True)
    if stops.requested.is_set():
        return _interrupted_before_start(out_dir, stops, "before the run started; no host started")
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
    if stops.requested.is_set():
        return _interrupted_before_start(out_dir, stops, "during the plant check; no host started")
    scenario = resolve(scenario)
    scenario_file = out_dir / "scenario.json"
    data = scenario.model_dump(mode="json")
    data["source"] = scenario.source
    scenario_file.write_text(json.dumps(data, indent=2) + "\n")
    if stops.requested.is_set():
        return _interrupted_before_start(out_dir, stops, "while the plant was built; no host started")
    progress = _Progress(
        show_progress, scenario.timing.n_steps, f"{scenario.name} [{scenario.transport.kind}]"
    )
    view = None
    if live is not None:
        from bridge.results.live import LiveView

        try:
            view = LiveView.start(live, out_dir, scenario.timing.mode == "realtime")
        except (OSError, ValueError) as exc:
            summary = {"exit_code": EXIT_CONFIG, "cycles_completed": 0}
            return RunOutcome(EXIT_CONFIG, out_dir, summary, f"--live {live}: {exc}")
        print(f"fjr run: live view at {view.url} (Foxglove: Open connection, Foxglove WebSocket)", flush=True)
    live_socket = view.socket_path if view is not None else None
    started = time.monotonic()
    try:
        if scenario.transport.kind == INPROCESS:
            processes = _run_inprocess(scenario, out_dir, progress, stops, live_socket)
        elif scenario.transport.kind == "virtual":
            processes = _run_threads(scenario, out_dir, progress, stops, live_socket)
        else:
            processes = _run_processes(scenario, scenario_file, out_dir, progress, stops, live_socket)
    finally:
        progress.close()
        live_stats = view.stop() if view is not None else None

    def skip_plots() -> str | None:
        # A second stop request hurries the end: the plots are what can wait.
        return "a second stop request (SIGINT/SIGTERM) hurried the end" if stops.hurry.is_set() else None

    try:
        summary = merge_results(scenario, out_dir, processes, time.monotonic() - started, skip_plots)
    except OSError as exc:  # the folder filled up or went away during the run
        summary = {"processes": processes, "cycles_completed": 0}
        message = f"the run folder could not be written: {exc}"
        return RunOutcome(EXIT_RECORDS, out_dir, summary, message)
    code, message = verdict(summary["processes"])
    problems = summary.get("drive_problems") or []
    if problems and code not in (0, 7):
        # The run ended for another reason, but the arm was unpowered before: the line says both.
        message += f"; before that, {problems[0]}" + (
            f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        )
    if stops.signals:
        summary["interruption"] = stops.as_dict()
        first = stops.first
        assert first is not None
        if "interrupted" not in processes:  # after the hosts had ended: during the merge
            code = EXIT_TERMINATED if first == signal.SIGTERM else EXIT_INTERRUPTED
            message = f"{first.name} during the merge, after the hosts had ended ({message})"
        missing = [name for name, info in (summary.get("files") or {}).items() if not info["written"]]
        if missing:
            message += f"; not written: {', '.join(missing)} (summary.json: files)"
    summary["verdict"] = {"exit_code": code, "message": message}
    if live_stats is not None:
        summary["live"] = live_stats
    if scenario.expect:
        code, message = _judge(scenario, out_dir, summary, code, message)
        summary["verdict"] = {"exit_code": code, "message": message}
    with contextlib.suppress(OSError):  # merge_results wrote it already: this adds the verdict
        write_json(out_dir / "summary.json", summary)
    if scenario.outputs.mcap:
        code, message = _write_recording(out_dir, summary, code, message)
    return RunOutcome(code, out_dir, summary, message)


def _write_recording(out_dir: Path, summary: dict[str, Any], code: int, message: str) -> tuple[int, str]:
    """run.mcap from the hosts' parts (which are then removed); a part cut short by a killed host is
    joined up to its last chunk and said so. A recording that cannot be written fails the run."""
    from bridge.results.recording import PART_FILES, write_run_recording

    try:
        written = write_run_recording(out_dir, PART_FILES)
    except Exception as exc:  # the recording is a result: never a silent success without it
        summary.setdefault("files", {})["run.mcap"] = {
            "written": False,
            "why": f"{type(exc).__name__}: {exc}",
        }
        if code == 0:
            code, message = EXIT_RECORDS, f"run.mcap could not be written: {exc}"
        summary["verdict"] = {"exit_code": code, "message": message}
    else:
        summary["recording"] = written
        summary.setdefault("files", {})["run.mcap"] = {
            "written": True, "bytes": (out_dir / "run.mcap").stat().st_size,
        }  # fmt: skip
        if all(written["parts_complete"].values()):
            for name in PART_FILES.values():
                (out_dir / name).unlink(missing_ok=True)
    with contextlib.suppress(OSError):
        write_json(out_dir / "summary.json", summary)
    return code, message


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
