"""The two host loops that move frames between a side and a transport.

``run_drive_host`` is the drive emulator (plant side): it owns the cycle and simulation time.
``run_controller_host`` is the controller process: it answers each Sync with torque commands.

Both are the same code in every deployment: two processes (``python -m bridge.drive_host`` and
``python -m controller``), two threads of one process (the ``virtual`` bus), or the controller host
alone against real drives. Each writes its own files into the run folder and returns an exit code:

====  =====================================================================================
0     completed
2     configuration error (bad scenario, transport cannot be opened, bad FMU)
3     peer lost: the other side never appeared, or stopped answering (watchdog / idle timeout)
4     plant FMU error during the run
5     controller error during the run (e.g. non-finite torque)
130   interrupted (SIGINT/SIGTERM or the stop event)
====  =====================================================================================
"""

from __future__ import annotations

import contextlib
import gc
import json
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bridge.closed_loop import make_controller_side, make_drive_side, make_plant, n_steps_of, plant_setup
from bridge.plant import PlantError, PlantStepError
from bridge.protocol import FrameError
from bridge.scenario import Scenario
from bridge.transport import Transport

EXIT_OK = 0
EXIT_CONFIG = 2
EXIT_PEER_LOST = 3
EXIT_PLANT = 4
EXIT_CONTROLLER = 5
EXIT_INTERRUPTED = 130

ProgressFn = Callable[[int, int], None]


class HostAbortError(Exception):
    """Ends a host loop with an exit code and a one-line reason."""

    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code = code


def percentiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p99": None, "max": None, "count": 0}
    array = np.asarray(values)
    return {
        "p50": float(np.percentile(array, 50)),
        "p99": float(np.percentile(array, 99)),
        "max": float(array.max()),
        "count": len(values),
    }


def _finish_report(path: Path, result: dict[str, Any], transport: Transport, code: int, reason: str) -> None:
    """Write a host's report with its transport counters, exit code and reason."""
    counters = transport.counters
    result["transport_counters"] = {
        "sent": counters.sent,
        "received": counters.received,
        "dropped": counters.dropped,
    }
    result["exit_code"] = code
    result["reason"] = reason
    _write_json(path, result)


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str) + "\n")
    tmp.replace(path)


@contextlib.contextmanager
def _realtime_section(enabled: bool, fifo_priority: int | None) -> Any:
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


@dataclass
class HostOptions:
    out_dir: Path
    stop: threading.Event | None = None
    progress: ProgressFn | None = None
    bus_log: bool = True
    fifo_priority: int | None = None


def _stopped(options: HostOptions) -> bool:
    return options.stop is not None and options.stop.is_set()


def _open_recorder(transport: Transport, out_dir: Path) -> Any:
    import can

    from bridge.transport import BusRecorder

    writers = [can.CanutilsLogWriter(str(out_dir / "bus.log")), can.BLFWriter(str(out_dir / "bus.blf"))]
    return BusRecorder(writers, channel="fjr0", buffered=True).attach(transport)


def run_drive_host(scenario: Scenario, transport: Transport, options: HostOptions) -> int:
    """The drive emulator: FMU + drives on ``transport`` until the scenario's duration is done."""
    out_dir = options.out_dir
    timing = scenario.timing
    lockstep = timing.mode == "lockstep"
    result: dict[str, Any] = {"role": "drive", "pid": os.getpid(), "mode": timing.mode}
    recorder = None
    drive = None
    plant = None
    code = EXIT_OK
    reason = "completed"
    timing_stats: dict[str, Any] = {}
    try:
        setup = plant_setup(scenario)
        plant = make_plant(scenario, setup)
        drive = make_drive_side(scenario, plant, setup)
        if options.bus_log:
            recorder = _open_recorder(transport, out_dir)
        n_steps = n_steps_of(scenario)
        dt = timing.step_s
        _wait_for_configuration(drive, transport, timing.startup_timeout_s, options)
        abort_cycles = max(1, round(timing.abort_after_lost_ms / 1000.0 / dt))
        if lockstep:
            timing_stats = _drive_lockstep(drive, transport, n_steps, abort_cycles, options, timing)
        else:
            with _realtime_section(True, options.fifo_priority) as rt_info:
                timing_stats = _drive_realtime(drive, transport, n_steps, abort_cycles, options, dt)
            timing_stats.update(rt_info)
    except HostAbortError as exc:
        code, reason = exc.code, str(exc)
    except (PlantError, FrameError) as exc:
        code, reason = (EXIT_CONFIG if drive is None else EXIT_PLANT), str(exc)
    except PlantStepError as exc:
        code, reason = EXIT_PLANT, str(exc)
    except KeyboardInterrupt:
        code, reason = EXIT_INTERRUPTED, "interrupted"
    finally:
        if recorder is not None:
            recorder.stop()
        if drive is not None:
            drive.record.write_csv(out_dir / "plant.csv")
            result.update(drive.summary())
            result["streams"] = {name: s.as_dict() for name, s in drive.stats.streams.items()}
            result["latency_us"] = percentiles(drive.stats.latency_us)
        if plant is not None:
            result["fmu_messages"] = plant.messages[-20:]
            plant.close()
        result["timing"] = timing_stats
        _finish_report(out_dir / "drive.json", result, transport, code, reason)
    return code


def _wait_for_configuration(drive: Any, transport: Transport, timeout_s: float, options: HostOptions) -> None:
    deadline = time.monotonic() + timeout_s
    wanted = set(drive.node_ids)
    while not wanted <= drive.configured:
        if _stopped(options):
            raise HostAbortError(EXIT_INTERRUPTED, "interrupted while waiting for the controller")
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            missing = sorted(wanted - drive.configured)
            raise HostAbortError(
                EXIT_PEER_LOST,
                f"no controller configured drive(s) {missing} within {timeout_s:g} s "
                f"(is it running on the same transport and channel?)",
            )
        frame = transport.recv(min(remaining, 0.1))
        if frame is None:
            continue
        for reply in drive.on_frame(frame, frame.timestamp or time.monotonic()):
            transport.send(reply)


def _drive_lockstep(
    drive: Any, transport: Transport, n_steps: int, abort_cycles: int, options: HostOptions, timing: Any
) -> dict[str, Any]:
    timeout_s = timing.lockstep_timeout_ms / 1000.0
    monotonic = time.monotonic
    wall_start = monotonic()
    last_progress = 0.0
    timeouts = 0
    for k in range(n_steps):
        if _stopped(options):
            raise HostAbortError(EXIT_INTERRUPTED, f"interrupted at cycle {k}")
        now = monotonic()
        for frame in drive.cycle_frames(now):
            transport.send(frame)
        # Zenoh liveliness: once the controller's token is gone, do not wait for its commands; the
        # watchdog and the abort rule then end the run in simulated time without wall-clock waits.
        controller_vanished = transport.peer_alive("controller") is False
        deadline = now + (0.0 if controller_vanished else timeout_s)
        while not drive.commands_complete:
            remaining = deadline - monotonic()
            if remaining <= 0:
                timeouts += 1
                break
            frame = transport.recv(remaining)
            if frame is None:
                timeouts += 1
                break
            for reply in drive.on_frame(frame, frame.timestamp or monotonic(), True):
                transport.send(reply)
        drive.finish_cycle(now, True)
        if drive.cycles_without_command >= abort_cycles:
            raise HostAbortError(
                EXIT_PEER_LOST,
                f"no valid command for {drive.cycles_without_command} cycles "
                f"({drive.cycles_without_command * drive.dt * 1000:g} ms simulated): controller lost"
                f"{' (controller vanished: its liveliness token is gone)' if controller_vanished else ''}; "
                f"drives in safe torque off since t={_first_trip(drive)}",
            )
        if options.progress is not None and now - last_progress > 0.1:
            options.progress(k + 1, n_steps)
            last_progress = now
    if options.progress is not None:
        options.progress(n_steps, n_steps)
    wall = monotonic() - wall_start
    return {
        "wall_s": wall,
        "real_time_factor": (n_steps * drive.dt / wall) if wall > 0 else math.inf,
        "lockstep_timeouts": timeouts,
        "deadline_misses": 0,
    }


def _first_trip(drive: Any) -> str:
    times = [t for u in drive.units for t in u.watchdog_trip_times_s]
    return f"{min(times):.6f} s" if times else "(not tripped)"


def _drive_realtime(
    drive: Any, transport: Transport, n_steps: int, abort_cycles: int, options: HostOptions, dt: float
) -> dict[str, Any]:
    """Wall-clock paced: cycle k starts at t0 + k·dt (absolute schedule: no drift accumulates)."""
    monotonic = time.monotonic
    lateness_us: list[float] = []
    work_us: list[float] = []
    misses = 0
    t0 = monotonic() + 0.01
    last_progress = 0.0
    for k in range(n_steps):
        if _stopped(options):
            raise HostAbortError(EXIT_INTERRUPTED, f"interrupted at cycle {k}")
        release = t0 + k * dt
        # Wait for the release time, handling frames that arrive meanwhile.
        while True:
            remaining = release - monotonic()
            if remaining <= 0:
                break
            frame = transport.recv(remaining)
            if frame is not None:
                for reply in drive.on_frame(frame, frame.timestamp or monotonic(), False):
                    transport.send(reply)
        start = monotonic()
        if k > 0:
            drive.finish_cycle(start, False)  # apply the latest valid command over [t_{k-1}, t_k]
            if drive.cycles_without_command >= abort_cycles:
                raise HostAbortError(
                    EXIT_PEER_LOST,
                    f"no valid command for {drive.cycles_without_command} cycles: controller lost; "
                    f"drives in safe torque off since t={_first_trip(drive)}",
                )
        for frame in drive.cycle_frames(start):
            transport.send(frame)
        done = monotonic()
        late = start - release
        lateness_us.append(late * 1e6)
        work_us.append((done - start) * 1e6)
        if late + (done - start) > dt:
            misses += 1
        if options.progress is not None and start - last_progress > 0.1:
            options.progress(k + 1, n_steps)
            last_progress = start
    # The last cycle's commands: collect until its period ends, then step it.
    end = t0 + n_steps * dt
    while (remaining := end - monotonic()) > 0:
        frame = transport.recv(remaining)
        if frame is not None:
            drive.on_frame(frame, frame.timestamp or monotonic(), False)
    drive.finish_cycle(monotonic(), False)
    if options.progress is not None:
        options.progress(n_steps, n_steps)
    return {
        "wall_s": monotonic() - t0,
        "real_time_factor": 1.0,
        "deadline_misses": misses,
        "release_lateness_us": percentiles(lateness_us),
        "cycle_work_us": percentiles(work_us),
    }


def run_controller_host(scenario: Scenario, transport: Transport, options: HostOptions) -> int:
    """The controller process: configure the drives, then answer every Sync with torque commands."""
    out_dir = options.out_dir
    timing = scenario.timing
    result: dict[str, Any] = {"role": "controller", "pid": os.getpid(), "mode": timing.mode}
    side = None
    code = EXIT_OK
    reason = "completed"
    try:
        setup = plant_setup(scenario)  # gear ratios for the wire's link-referred motor values
        side = make_controller_side(scenario, setup.gear_ratio)
        n_steps = n_steps_of(scenario)
        idle_s = max(5.0, 20 * timing.lockstep_timeout_ms / 1000.0)
        monotonic = time.monotonic
        started = monotonic()
        last_config = -math.inf
        last_frame = monotonic()
        with _realtime_section(timing.mode == "realtime", options.fifo_priority):
            while side.last_cycle is None or side.last_cycle < n_steps - 1:
                if _stopped(options):
                    raise HostAbortError(EXIT_INTERRUPTED, "interrupted")
                now = monotonic()
                if not side.configured and now - last_config > 0.5:
                    if now - started > timing.startup_timeout_s:
                        raise HostAbortError(
                            EXIT_PEER_LOST,
                            f"no drive acknowledged the torque-limit configuration within "
                            f"{timing.startup_timeout_s:g} s (are the drives on this transport/channel?)",
                        )
                    for frame in side.startup_frames():
                        transport.send(frame)
                    last_config = now
                frame = transport.recv(0.1)
                if frame is None:
                    if side.configured and transport.peer_alive("drive") is False:
                        raise HostAbortError(
                            EXIT_PEER_LOST,
                            "drive vanished: its liveliness token is gone (process ended or link lost)",
                        )
                    if side.configured and monotonic() - last_frame > idle_s:
                        raise HostAbortError(EXIT_PEER_LOST, f"no frame from the drives for {idle_s:g} s")
                    continue
                last_frame = frame.timestamp or monotonic()
                for reply in side.on_frame(frame, last_frame):
                    transport.send(reply)
    except HostAbortError as exc:
        code, reason = exc.code, str(exc)
    except (PlantError, FrameError) as exc:
        code, reason = EXIT_CONFIG, str(exc)
    except (FloatingPointError, ValueError) as exc:
        code, reason = EXIT_CONTROLLER, str(exc)
    except KeyboardInterrupt:
        code, reason = EXIT_INTERRUPTED, "interrupted"
    finally:
        if side is not None:
            side.record.write_csv(out_dir / "controller.csv")
            result.update(side.summary())
            result["streams"] = {name: s.as_dict() for name, s in side.stats.streams.items()}
            result["feedback_age_us"] = percentiles(side.feedback_age_us)
        _finish_report(out_dir / "controller.json", result, transport, code, reason)
    return code
