"""``fjr run``: one scenario end to end, drive emulator and controller as separate processes.

The orchestrator resolves the scenario (command-line overrides, a free loopback port for Zenoh),
writes it to the run folder, builds the FMU once, starts both hosts, shows progress, and when both
have ended merges their files into ``summary.json``, ``timeseries.csv`` and plots. On the
``virtual`` bus (in-process by nature) the two hosts run as threads of this process instead.

A child that fails ends the run: the other is told to stop (SIGTERM, then SIGKILL after a grace
period), everything written so far is kept, and the run exits non-zero with the child's reason.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bridge.closed_loop import merged_tracking, n_steps_of, plant_setup
from bridge.hosts import EXIT_INTERRUPTED, HostOptions, percentiles, run_controller_host, run_drive_host
from bridge.records import ColumnRecorder, read_csv
from bridge.scenario import Scenario
from bridge.wiring import ROLE_CONTROLLER, ROLE_DRIVE, open_for_role

SUMMARY_FORMAT = "fjr-hil/summary/1"
GRACE_S = 10.0


@dataclass
class RunOutcome:
    exit_code: int
    out_dir: Path
    summary: dict[str, Any]
    message: str


def resolve(scenario: Scenario) -> Scenario:
    """Fill in what must be decided once for both processes (the Zenoh port)."""
    spec = scenario.transport
    if spec.kind == "zenoh" and spec.zenoh.mode == "peer" and not spec.zenoh.listen:
        from bridge.transport import free_tcp_port

        endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        scenario = scenario.with_overrides(**{"transport.zenoh.listen": [endpoint]})
    if spec.kind == "virtual" and not spec.channel:
        scenario = scenario.with_overrides(
            **{"transport.channel": f"fjr-{os.getpid()}-{time.monotonic_ns()}"}
        )
    return scenario


def _child_command(module: str, scenario_file: Path, out_dir: Path, extra: list[str]) -> list[str]:
    return [sys.executable, "-m", module, str(scenario_file), "--out", str(out_dir), *extra]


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


def _run_threads(scenario: Scenario, out_dir: Path, progress: _Progress) -> dict[str, Any]:
    """Both hosts in this process (python-can ``virtual`` is an in-process bus)."""
    stop = threading.Event()
    codes: dict[str, int] = {}
    drive_transport = open_for_role(scenario, ROLE_DRIVE)
    controller_transport = open_for_role(scenario, ROLE_CONTROLLER)

    def host(role: str) -> None:
        if role == ROLE_DRIVE:
            options = HostOptions(out_dir, stop, lambda k, n: progress.update(k), scenario.outputs.bus_log)
            codes[role] = run_drive_host(scenario, drive_transport, options)
        else:
            codes[role] = run_controller_host(scenario, controller_transport, HostOptions(out_dir, stop))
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
    except KeyboardInterrupt:
        stop.set()
        for thread in threads:
            thread.join()
    finally:
        drive_transport.close()
        controller_transport.close()
    pid = os.getpid()
    return {
        "drive_emulator": {"pid": pid, "exit_code": codes.get(ROLE_DRIVE), "thread": True},
        "controller": {"pid": pid, "exit_code": codes.get(ROLE_CONTROLLER), "thread": True},
    }


def _reader(stream: Any, lines: queue.Queue) -> None:
    for line in stream:
        lines.put(line)
    lines.put(None)


def _run_processes(
    scenario: Scenario, scenario_file: Path, out_dir: Path, progress: _Progress, extra: list[str]
) -> dict[str, Any]:
    # One BLAS thread per host: the 2-joint numerics gain nothing from more, and an idle OpenBLAS
    # worker spinning beside the loop cost ~60 µs of CPU per cycle (results are unchanged).
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    drive = subprocess.Popen(
        _child_command("bridge.drive_host", scenario_file, out_dir, ["--progress", *extra]),
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    controller = subprocess.Popen(_child_command("controller", scenario_file, out_dir, extra), env=env)
    children = {"drive_emulator": drive, "controller": controller}
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=_reader, args=(drive.stdout, lines), daemon=True).start()
    interrupted = False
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
                except (ValueError, KeyError, TypeError):
                    print(line, end="")
            failed = [p for p in children.values() if p.poll() not in (None, 0)]
            if failed and first_failure_at is None:
                first_failure_at = time.monotonic()
                # The drives notice a dead controller themselves (watchdog → safe torque off, then
                # the abort time); a controller whose drives died is stopped at once.
                if controller.poll() is None:
                    controller.send_signal(signal.SIGTERM)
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
    except KeyboardInterrupt:
        interrupted = True
        for p in children.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        deadline = time.monotonic() + GRACE_S
        for p in children.values():
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
    for p in children.values():
        p.wait()
    result = {name: {"pid": p.pid, "exit_code": p.returncode} for name, p in children.items()}
    if interrupted:
        result["interrupted"] = True
    return result


def _load_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def _load_record(path: Path) -> ColumnRecorder | None:
    if not path.is_file():
        return None
    header, data = read_csv(path)
    record = ColumnRecorder(header, capacity=max(1, len(data)))
    for row in data:
        record.append(row)
    return record


def _bus_load(scenario: Scenario) -> dict[str, Any]:
    from bridge.busload import bus_load

    # On Zenoh there is no CAN bus; the figure is what the same traffic needs on one (for a gateway).
    bitrate = scenario.transport.bitrate
    load = bus_load(
        scenario.n_joint,
        1.0 / scenario.timing.step_s,
        bitrate=bitrate,
        feedback_layout=scenario.drive.feedback_layout,
        data_bitrate=scenario.transport.data_bitrate,
        status_divider=scenario.drive.status_divider,
    )
    return {
        "percent": load.percent,
        "bitrate": bitrate,
        "fd": scenario.drive.fd,
        "warning": load.warning,
        "breakdown": {item.name: item.percent for item in load.breakdown},
        "table": load.summary(),
    }


def merge_results(
    scenario: Scenario, out_dir: Path, processes: dict[str, Any], wall_s: float
) -> dict[str, Any]:
    """Join both hosts' files on the cycle number and write summary.json, timeseries.csv, plots."""
    drive = _load_json(out_dir / "drive.json")
    ctrl = _load_json(out_dir / "controller.json")
    drive_record = _load_record(out_dir / "plant.csv")
    ctrl_record = _load_record(out_dir / "controller.csv")
    tracking: dict[str, Any] = {}
    if drive_record is not None and ctrl_record is not None and drive_record.rows and ctrl_record.rows:
        tracking = merged_tracking(drive_record, ctrl_record)
        _write_timeseries(out_dir / "timeseries.csv", drive_record, ctrl_record)
        if scenario.outputs.plots:
            _write_plots(scenario, out_dir, drive_record, ctrl_record)
    streams: dict[str, Any] = {}
    # Each stream is counted where it is received (lost/corrupted/late) and where it is sent.
    direction = {"command": (ctrl, drive), "config": (ctrl, drive), "feedback": (drive, ctrl),
                 "status": (drive, ctrl), "sync": (drive, ctrl)}  # fmt: skip
    for name, (sender, receiver) in direction.items():
        sent = sender.get("streams", {}).get(name, {})
        got = receiver.get("streams", {}).get(name, {})
        streams[name] = {
            "sent": sent.get("sent", 0),
            "received": got.get("received", 0),
            "lost": got.get("lost", 0),
            "corrupted": got.get("corrupted", 0),
            "late": got.get("late", 0),
        }
    timing = drive.get("timing", {})
    processes = dict(processes)
    for name, report in (("drive_emulator", drive), ("controller", ctrl)):
        processes.setdefault(name, {})
        processes[name]["reason"] = report.get("reason", "no report written")
    summary = {
        "format": SUMMARY_FORMAT,
        "scenario": scenario.name,
        "scenario_file": scenario.source,
        "transport": scenario.transport.kind,
        "channel": scenario.transport.channel,
        "mode": scenario.timing.mode,
        "step_s": scenario.timing.step_s,
        "duration_s": scenario.timing.duration_s,
        "cycles_planned": n_steps_of(scenario),
        "cycles_completed": drive.get("cycles", 0),
        "controller": scenario.controller.approximator,
        "tracking": tracking,
        "frames": streams,
        "latency_us": drive.get("latency_us", percentiles([])),
        "feedback_age_us": ctrl.get("feedback_age_us", percentiles([])),
        "deadline_misses": timing.get("deadline_misses", 0),
        "timing": timing,
        "real_time_factor": timing.get("real_time_factor"),
        "bus_load_percent": None,
        "bus_load": None,
        "watchdog_trips": drive.get("watchdog_trips", 0),
        "watchdog_trip_times_s": drive.get("watchdog_trip_times_s", []),
        "commands_rejected": drive.get("commands_rejected", 0),
        "stale_feedback_cycles": ctrl.get("stale_feedback_cycles", 0),
        "clipped_commands": ctrl.get("clipped_commands", 0),
        "drive_final_state": drive.get("final_state"),
        "processes": processes,
        "wall_s": wall_s,
    }
    try:
        load = _bus_load(scenario)
        summary["bus_load_percent"] = load["percent"]
        summary["bus_load"] = {k: v for k, v in load.items() if k != "table"}
    except ValueError as exc:
        summary["bus_load"] = {"error": str(exc)}
    summary = _finite_or_null(summary)
    (out_dir / "summary.json").write_text(
        json.dumps(summary, indent=2, default=_json_default, allow_nan=False) + "\n"
    )
    return summary


def _finite_or_null(value: Any) -> Any:
    """NaN/inf (e.g. a 5 s–end figure of a 3 s run) become null: summary.json stays strict JSON."""
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite_or_null(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_or_null(v) for v in value]
    if isinstance(value, np.generic):
        return _finite_or_null(value.item())
    return value


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    return str(value)


def _write_timeseries(path: Path, drive_record: ColumnRecorder, ctrl_record: ColumnRecorder) -> None:
    k_drive = drive_record.column("k").astype(int)
    k_ctrl = ctrl_record.column("k").astype(int)
    position = {k: i for i, k in enumerate(k_ctrl)}
    extra = [c for c in ctrl_record.columns if c not in ("k", "t", "wall_s")]
    columns = [*drive_record.columns, *(f"ctrl_{c}" if c in drive_record.columns else c for c in extra)]
    merged = ColumnRecorder(columns, capacity=max(1, drive_record.rows))
    ctrl_data = ctrl_record.data
    extra_index = [ctrl_record.columns.index(c) for c in extra]
    nan_row = [float("nan")] * len(extra)
    for i, k in enumerate(k_drive):
        j = position.get(int(k))
        tail = nan_row if j is None else ctrl_data[j, extra_index].tolist()
        merged.append([*drive_record.data[i].tolist(), *tail])
    merged.write_csv(path)


def _write_plots(
    scenario: Scenario, out_dir: Path, drive_record: ColumnRecorder, ctrl_record: ColumnRecorder
) -> None:
    from bridge.plots import plot_torque, plot_tracking

    k_drive = drive_record.column("k").astype(int)
    k_ctrl = ctrl_record.column("k").astype(int)
    _, i_drive, i_ctrl = np.intersect1d(k_drive, k_ctrl, return_indices=True)
    t = drive_record.column("t")[i_drive]
    controller, transport = scenario.controller.approximator, scenario.transport.kind
    title = f"{scenario.name}: {controller}, {transport}, {scenario.timing.mode}"
    plot_tracking(
        out_dir / "tracking.png",
        t,
        drive_record.columns_matching("q")[i_drive],
        ctrl_record.columns_matching("q_d")[i_ctrl],
        title,
    )
    plot_torque(
        out_dir / "torque.png",
        drive_record.column("t"),
        drive_record.columns_matching("tau_applied"),
        scenario.drive.torque_limit_nm,
        title + " (applied torque)",
    )


def run_scenario(scenario: Scenario, out_dir: Path, show_progress: bool = True) -> RunOutcome:
    """Run ``scenario`` end to end into ``out_dir``; never raises for a failed run (see exit_code)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in (
        "summary.json",
        "drive.json",
        "controller.json",
        "plant.csv",
        "controller.csv",
        "timeseries.csv",
    ):
        (out_dir / stale).unlink(missing_ok=True)
    scenario = resolve(scenario)
    plant_setup(scenario)  # builds the FMU once here and fails early on a bad plant
    scenario_file = out_dir / "scenario.json"
    data = scenario.model_dump(mode="json")
    data["source"] = scenario.source
    scenario_file.write_text(json.dumps(data, indent=2) + "\n")
    progress = _Progress(show_progress, n_steps_of(scenario), f"{scenario.name} [{scenario.transport.kind}]")
    started = time.monotonic()
    try:
        if scenario.transport.kind == "virtual":
            processes = _run_threads(scenario, out_dir, progress)
        else:
            processes = _run_processes(scenario, scenario_file, out_dir, progress, [])
    finally:
        progress.close()
    wall = time.monotonic() - started
    summary = merge_results(scenario, out_dir, processes, wall)
    codes = {name: info.get("exit_code") for name, info in processes.items() if isinstance(info, dict)}
    if processes.get("interrupted"):
        return RunOutcome(EXIT_INTERRUPTED, out_dir, summary, "interrupted; files flushed")
    failed = {name: code for name, code in codes.items() if code not in (0, None)}
    # Prefer a side's own account (the drive's says what happened to the plant), then signals.
    for name in ("drive_emulator", "controller"):
        code = failed.get(name)
        if code is not None and code > 0:
            reason = processes[name].get("reason", "")
            return RunOutcome(
                code, out_dir, summary, f"{name.replace('_', ' ')} exited with {code}: {reason}"
            )
    for name, code in failed.items():
        if code is not None and code < 0:
            signame = signal.Signals(-code).name
            return RunOutcome(1, out_dir, summary, f"{name.replace('_', ' ')} was killed by {signame}")
    return RunOutcome(0, out_dir, summary, "completed")
