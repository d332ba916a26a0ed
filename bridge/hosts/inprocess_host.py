"""``--transport inprocess``: drives and controller in one loop of one process, frames handed over
directly (the wire's encoder and decoder still run, so the result is the lockstep result of any
transport, bit for bit), writing the same run folder — the fastest way to run a scenario.

No bus, so no bus.log; lockstep only (there is no second process to pace against a clock).
"""

from __future__ import annotations

import gc
import os
import time
from typing import Any

from bridge.cycle.assembly import make_controller_side, make_drive_side, make_plant, plant_setup
from bridge.cycle.controller_side import ControllerSide
from bridge.cycle.drive_side import DriveSide, DriveTripError
from bridge.cycle.faults import FaultConfigError, FaultInjector, check_corruption_detectable
from bridge.cycle.loop import exchange_startup
from bridge.cycle.plant import PlantError, PlantStepError
from bridge.hosts.options import HostOptions, close_recording, open_recording
from bridge.hosts.report import (
    EXIT_CONFIG,
    EXIT_CONTROLLER,
    EXIT_DRIVE_FAULT,
    EXIT_INTERRUPTED,
    EXIT_PLANT,
    Ending,
    HostAbortError,
    finish_report,
    recorded_ending,
)
from bridge.protocol import FrameError, WireValues
from bridge.results.metrics import percentiles
from bridge.results.spool import Spool
from bridge.scenario import Scenario, ScenarioError
from controller import ControllerError, ControllerInputError


def run_inprocess(scenario: Scenario, options: HostOptions, frames: bool = False) -> dict[str, Any]:
    """Run ``scenario`` in this process into ``options.out_dir``; returns the hosts' exit codes.

    Writes drive.json and controller.json as the two hosts would (same fields, same exit codes),
    plant.csv and controller.csv through a record-writer process. The per-cycle values are handed
    over quantized exactly as the codec would (WireValues), without building frames; ``frames``
    runs every value through the codec as frames instead (the reference: same results, slower).
    """
    out_dir = options.out_dir
    timing = scenario.timing
    drive_result: dict[str, Any] = {"role": "drive", "pid": os.getpid(), "mode": timing.mode}
    ctrl_result: dict[str, Any] = {"role": "controller", "pid": os.getpid(), "mode": timing.mode}
    drive_ending, ctrl_ending = Ending(), Ending()
    drive: DriveSide | None = None
    ctrl: ControllerSide | None = None
    plant = None
    spool: Spool | None = None
    recordings: list[int] = []
    loop_timing: dict[str, Any] = {}
    faults_report: dict[str, Any] = {}
    try:
        with recorded_ending(drive_ending, lambda: drive.cycle if drive is not None else None):
            try:
                setup = plant_setup(scenario)
                plant = make_plant(scenario, setup)
                drive = make_drive_side(scenario, plant, setup)
                ctrl = make_controller_side(scenario, setup.gear_ratio)
            except (PlantError, ScenarioError, ControllerError) as exc:
                raise HostAbortError(EXIT_CONFIG, str(exc)) from None
            spool = Spool()
            drive.record.stream_to(out_dir / "plant.csv", spool)
            ctrl.record.stream_to(out_dir / "controller.csv", spool)
            if options.mcap:  # the two hosts' parts of run.mcap, as two processes would write them
                recordings = [
                    open_recording(spool, out_dir / "drive.mcap", scenario, {"plant": drive.record}, None,
                                   options.live_socket),
                    open_recording(spool, out_dir / "controller.mcap", scenario, {"controller": ctrl.record},
                                   None, options.live_socket),
                ]  # fmt: skip
            try:
                check_corruption_detectable(scenario.faults.rule, scenario.drive.feedback_layout)
            except FaultConfigError as exc:
                raise HostAbortError(EXIT_CONFIG, str(exc)) from None
            try:
                _loop(
                    drive, ctrl, options, timing.n_steps, loop_timing, frames, scenario.faults, faults_report
                )
            except DriveTripError as exc:  # a measured value beyond its frame: the drive tripped
                for frame in exc.frames:  # its report reaches the controller, as on a wire
                    ctrl.on_frame(frame)
                raise HostAbortError(EXIT_DRIVE_FAULT, str(exc)) from None
            except (PlantStepError, FrameError) as exc:  # the FMU failed (a step, a non-finite state)
                raise HostAbortError(EXIT_PLANT, str(exc)) from None
            except (FloatingPointError, ControllerInputError) as exc:
                # The controller failed: its account is the cause; the drives were stopped by it.
                ctrl_ending.code, ctrl_ending.reason = EXIT_CONTROLLER, str(exc)
                raise HostAbortError(
                    EXIT_INTERRUPTED, f"stopped at cycle {drive.cycle}: the controller failed"
                ) from None
            problems = drive.health.problems()
            if problems:
                raise HostAbortError(
                    EXIT_DRIVE_FAULT, f"ran all {drive.cycle} cycles, but {'; '.join(problems)}"
                )
            drive_ending.complete()
            ctrl_ending.complete()
    finally:
        if drive_ending.code != 0 and ctrl_ending.code not in (0, EXIT_CONTROLLER):
            # One loop: whatever ended the drives ended the controller too.
            ctrl_ending.code = EXIT_INTERRUPTED
            ctrl_ending.reason = f"stopped with the drives: {drive_ending.reason}"
        if drive is not None:
            with drive_ending.closing("plant.csv"):
                drive.record.close()
            drive_result.update(drive.summary())
            drive_result["streams"] = drive.stats.streams_dict()
            drive_result["latency_us"] = percentiles([])
            drive_result["release_to_command_us"] = percentiles([])
            drive_result["cycle_budget"] = drive.budget.as_dict()
        if ctrl is not None:
            with ctrl_ending.closing("controller.csv"):
                ctrl.record.close()
            ctrl_result.update(ctrl.summary())
            ctrl_result["streams"] = ctrl.stats.streams_dict()
            ctrl_result["feedback_age_us"] = percentiles([])
        if plant is not None:
            drive_result["fmu_messages"] = plant.messages[-20:]
            plant.close()
        if spool is not None:
            with drive_ending.closing("the records"):
                for key in recordings:
                    close_recording(spool, key)
                spool.close()
        if faults_report:
            drive_result["faults"] = faults_report
        drive_result["timing"] = loop_timing
        ctrl_result["timing"] = {"wait": "none (in process)"}
        finish_report(out_dir / "drive.json", drive_result, None, drive_ending)
        finish_report(out_dir / "controller.json", ctrl_result, None, ctrl_ending)
    return {
        "drive_emulator": {"pid": os.getpid(), "exit_code": drive_ending.code, "inprocess": True},
        "controller": {"pid": os.getpid(), "exit_code": ctrl_ending.code, "inprocess": True},
    }


def _hand_over(drive: DriveSide, ctrl: ControllerSide) -> WireValues | None:
    """The hand-over of values without frames, or None when the two ends' gear ratios differ (or
    the profile is not the fjr protocol, whose rounding WireValues reproduces)."""
    if not drive.values_hand_over:
        return None
    ratios = [drive.codec.gear_ratio(node) for node in drive.node_ids]
    if ratios != [ctrl.codec.gear_ratio(node) for node in ctrl.node_ids] or drive.node_ids != ctrl.node_ids:
        return None
    if ctrl.reset_faults:
        return None  # the enable bit may be 0 (a fault's acknowledge): the values carry no enable
    return WireValues(drive.codec.feedback_layout, ratios)


def _loop(
    drive: DriveSide,
    ctrl: ControllerSide,
    options: HostOptions,
    n_steps: int,
    timing: dict[str, Any],
    frames: bool = False,
    scenario_faults: Any = None,
    fault_report: dict[str, Any] | None = None,
) -> None:
    """The in-process loop of bridge.cycle.loop (quantize=True), with the hosts' stop and progress.

    Per cycle, without frames: the drive hands over its feedback as decoded, the controller answers
    with torques, the drive takes them as decoded; the occasional status and counter frames still
    go through the codec. With ``frames`` (or differing gear ratios) every value is a frame.
    """
    monotonic = time.monotonic
    exchange_startup(ctrl, drive)
    started = monotonic()
    timing.update(wall_s=0.0, real_time_factor=None, lockstep_timeouts=0, deadline_misses=0, wait="none")
    last_progress = 0.0
    drive_on_frame, ctrl_on_frame = drive.on_frame, ctrl.on_frame
    budget = ctrl.budget = drive.budget  # one loop, one budget
    faults = FaultInjector(scenario_faults, drive.stream_and_node) if scenario_faults is not None else None
    if faults is not None and not faults.active:
        faults = None
    # Faults act on frames: with any, every value goes through the codec as a frame.
    wire = None if frames or faults is not None else _hand_over(drive, ctrl)
    timing["hand_over"] = "frames" if wire is None else "values (quantized as the codec does)"
    deliver = faults.apply if faults is not None else None
    # Start-up's objects (numpy, fmpy, the DBC, pydantic models) never die: out of the collector's
    # sight, its full collections during the loop cost microseconds, not milliseconds.
    gc.collect()
    gc.freeze()
    budget.end_cycle()
    try:
        for k in range(n_steps):
            if options.stopped:
                raise HostAbortError(options.interrupt_code, options.interrupt_reason(f"at cycle {k}"))
            if wire is not None:
                feedback = drive.hand_over_feedback(wire)
                for frame in drive.occasional_frames():
                    ctrl_on_frame(frame)
                drive.take_commands(wire.torques(ctrl.answer_hand_over(k, feedback)))
            elif deliver is None:
                commands = []
                for frame in drive.cycle_frames():
                    commands += ctrl_on_frame(frame)
                for frame in commands:
                    drive_on_frame(frame)
            else:  # the frames as the faults let them arrive, each direction its own injection
                commands = []
                time_s = drive.time
                for node in faults.reboots_due(time_s, drive.node_ids):
                    drive.reboot(node)
                for frame in deliver(drive.cycle_frames(), time_s, "controller"):
                    commands += ctrl_on_frame(frame)
                for frame in deliver(commands, time_s, "drive"):
                    # A rebooted drive's TorqueLimitAck goes back at once, as a host sends it.
                    replies = drive_on_frame(frame)
                    if replies:
                        for reply in deliver(replies, time_s, "controller"):
                            ctrl_on_frame(reply)
            drive.finish_cycle()
            budget.end_cycle()
            if options.progress is not None and (k & 0x3FF) == 0:
                now = monotonic()
                if now - last_progress > 0.1:
                    options.progress(k + 1, n_steps)
                    last_progress = now
    finally:
        gc.unfreeze()
        if faults is not None and fault_report is not None:
            fault_report.update(faults.report())
        wall = monotonic() - started
        timing["wall_s"] = wall
        timing["real_time_factor"] = drive.cycle * drive.dt / wall if wall > 0 else None
    if options.progress is not None:
        options.progress(n_steps, n_steps)
