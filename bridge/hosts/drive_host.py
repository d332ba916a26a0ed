"""The drive emulator's host loop: FMU + drives on a transport, owning the cycle and simulation time.

Lockstep: cycle k sends feedback + Sync k, waits (bounded by ``lockstep_timeout_ms``) for command k,
steps. Realtime: cycle k is released at ``t0 + k·dt`` on the monotonic clock (no drift); the latest
valid command is applied (zero-order hold); late commands and deadline misses are counted. Exit codes
and the report: bridge.hosts.report.
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time
from typing import Any

from bridge.cycle.assembly import make_drive_side, make_plant, plant_setup
from bridge.cycle.drive_side import DriveSide, DriveTripError
from bridge.cycle.faults import (
    FaultConfigError,
    FaultInjector,
    check_corruption_detectable,
)
from bridge.cycle.plant import PlantError, PlantStepError
from bridge.cycle.stats import TRANSPORT, WAIT
from bridge.hosts.options import HostOptions, close_recording, open_bus_log, open_recording
from bridge.hosts.pacing import (
    Pacer,
    raise_what_the_handler_raised,
    realtime_section,
    resolved_policy,
    spin_margin_s,
)
from bridge.hosts.report import (
    EXIT_CONFIG,
    EXIT_DRIVE_FAULT,
    EXIT_PEER_LOST,
    EXIT_PLANT,
    Ending,
    HostAbortError,
    finish_report,
    recorded_ending,
)
from bridge.protocol import FrameError
from bridge.results.metrics import FOLD_SAMPLES, SampleHistogram, percentiles
from bridge.results.spool import Spool
from bridge.scenario import Scenario, ScenarioError
from bridge.transport import Frame, Transport, TransportError


class LoopTiming:
    """What the cycle loop measures of the wall clock, kept up to date so an aborted run keeps it."""

    def __init__(self, mode: str, step_s: float) -> None:
        self.mode = mode
        self.step_s = step_s
        self.started: float | None = None
        self.ended: float | None = None
        self.cycles = 0
        self.lockstep_timeouts = 0
        self.deadline_misses = 0
        # Realtime only: percentiles of every cycle, in bounded memory (bridge.results.metrics).
        self.release_lateness_us = SampleHistogram()
        self.cycle_work_us = SampleHistogram(first_fold_at=FOLD_SAMPLES // 2)  # (not in one cycle)
        self.extra: dict[str, Any] = {}

    def as_dict(self) -> dict[str, Any]:
        if self.started is None:
            return {}
        wall = (self.ended if self.ended is not None else time.monotonic()) - self.started
        result: dict[str, Any] = {
            "wall_s": wall,
            "real_time_factor": 1.0
            if self.mode == "realtime"
            else (self.cycles * self.step_s / wall if wall > 0 else math.inf),
            "lockstep_timeouts": self.lockstep_timeouts,
            "deadline_misses": self.deadline_misses,
        }
        if self.mode == "realtime":
            result["release_lateness_us"] = percentiles(self.release_lateness_us)
            result["cycle_work_us"] = percentiles(self.cycle_work_us)
        result.update(self.extra)
        return result


def run_drive_host(scenario: Scenario, transport: Transport, options: HostOptions) -> int:
    """The drive emulator: FMU + drives on ``transport`` until the scenario's duration is done."""
    out_dir = options.out_dir
    timing = scenario.timing
    result: dict[str, Any] = {"role": "drive", "pid": os.getpid(), "mode": timing.mode}
    recorder = None
    spool: Spool | None = None
    recording: int | None = None
    drive: DriveSide | None = None
    plant = None
    ending = Ending()
    faults: FaultInjector | None = None
    loop_timing = LoopTiming(timing.mode, timing.step_s)
    try:
        with recorded_ending(ending, lambda: drive.cycle if drive is not None else None):
            try:
                setup = plant_setup(scenario)
                plant = make_plant(scenario, setup)
                drive = make_drive_side(scenario, plant, setup)
                drive.alone = options.standalone
            except (PlantError, ScenarioError) as exc:
                raise HostAbortError(EXIT_CONFIG, str(exc)) from None
            # On disk as it runs, written by a process of its own (bridge.results.spool).
            spool = Spool(idle=timing.mode == "realtime")
            drive.record.stream_to(out_dir / "plant.csv", spool)
            if options.bus_log:
                recorder = open_bus_log(transport, out_dir, spool)
                # bus.log's stamps are epoch seconds: this maps them back to plant.csv's wall_s.
                result["bus_log_clock_offset_s"] = recorder.offset
            if options.mcap:
                recording = open_recording(
                    spool, out_dir / "drive.mcap", scenario, {"plant": drive.record}, recorder,
                    options.live_socket,
                )  # fmt: skip
            if not options.standalone:
                # Alone, each node is on its own: the drives cycle from power-on, enabled or not,
                # and a master may start one node and leave the others.
                _wait_for_configuration(drive, transport, timing.startup_timeout_s, options)
            abort_cycles = max(1, round(timing.abort_after_lost_ms / 1000.0 / timing.step_s))
            try:
                policy = resolved_policy(timing, transport.kind)
            except ValueError as exc:
                raise HostAbortError(EXIT_CONFIG, str(exc)) from None
            if policy == "callback" and timing.mode == "realtime":
                # The paced loop wakes at its release times whatever the frames do: it blocks.
                policy = "block"
            faults = FaultInjector(scenario.faults, drive.stream_and_node) if scenario.faults.active else None
            if faults is not None:
                try:
                    check_corruption_detectable(scenario.faults.rule, scenario.drive.feedback_layout)
                except FaultConfigError as exc:
                    raise HostAbortError(EXIT_CONFIG, str(exc)) from None
            pacer: Pacer | None = None
            try:
                if timing.mode == "lockstep":
                    own = transport.kind != "virtual"  # "virtual": both hosts are threads of one process
                    section = realtime_section(False, timing, "drive", options.fifo_priority, policy, own)
                    with section as lockstep_info:
                        loop_timing.extra.update(lockstep_info)
                        pacer = _pacer(transport, timing, loop_timing, policy)
                        _drive_lockstep(drive, pacer, abort_cycles, options, timing, loop_timing, faults)
                elif drive.follows_master_sync:
                    # CANopen: in realtime the master's SYNC is the clock. Each SYNC ends a cycle (the
                    # latched RPDOs act, the FMU steps, the TPDOs go), whatever RPDOs came before it.
                    section = realtime_section(True, timing, "drive", options.fifo_priority, "block")
                    with section as rt_info:
                        loop_timing.extra.update(rt_info, clock="the master's SYNC")
                        pacer = _pacer(transport, timing, loop_timing, "block")
                        drive.follow_master_sync()
                        _drive_lockstep(drive, pacer, abort_cycles, options, timing, loop_timing, faults)
                else:
                    section = realtime_section(True, timing, "drive", options.fifo_priority, policy)
                    with section as rt_info:
                        loop_timing.extra.update(rt_info)
                        # The margin is measured as the loop will wake: FIFO, timer slack and all.
                        pacer = _pacer(transport, timing, loop_timing, policy)
                        _drive_realtime(
                            drive, pacer, abort_cycles, options, loop_timing, timing.n_steps, faults
                        )
            except DriveTripError as exc:  # a measured value beyond its frame: the drive tripped
                _send_fault_reports(transport, exc.frames)
                raise HostAbortError(EXIT_DRIVE_FAULT, str(exc)) from None
            except (PlantStepError, FrameError) as exc:  # the FMU failed (a step, a non-finite state)
                raise HostAbortError(EXIT_PLANT, str(exc)) from None
            finally:
                if pacer is not None:
                    loop_timing.extra["spins"] = pacer.spins
            problems = drive.health.problems()
            if problems:
                raise HostAbortError(
                    EXIT_DRIVE_FAULT, f"ran all {drive.cycle} cycles, but {'; '.join(problems)}"
                )
            ending.complete()
    finally:
        if recorder is not None:
            with ending.closing("the bus log"):
                recorder.stop()
        if drive is not None:
            with ending.closing("plant.csv"):
                drive.record.close()
            result.update(drive.summary())
            result["streams"] = drive.stats.streams_dict()
            result["latency_us"] = percentiles(drive.stats.latency_us)
            result["release_to_command_us"] = percentiles(drive.stats.release_to_command_us)
            result["cycle_budget"] = drive.budget.as_dict()
            if faults is not None:
                result["faults"] = faults.report()
        if plant is not None:
            result["fmu_messages"] = plant.messages[-20:]
            plant.close()
        if spool is not None:
            with ending.closing("the records"):
                close_recording(spool, recording)
                spool.close()  # every record written before the report says the run ended
        result["timing"] = loop_timing.as_dict()
        finish_report(out_dir / "drive.json", result, transport, ending)
    return ending.code


def _send_fault_reports(transport: Transport, frames: list[Frame]) -> None:
    """The tripped drives' reports (their status, EMCY or Heartbeat), sent before the host ends; a
    transport that fails now does not change the verdict (the drive fault is what ended the run)."""
    with contextlib.suppress(TransportError):
        transport.send_many(frames)


def _pacer(transport: Transport, timing: Any, loop_timing: LoopTiming, policy: str) -> Pacer:
    margin, source = spin_margin_s(timing) if policy == "hybrid" else (0.0, "")
    loop_timing.extra["wait"] = policy
    if policy == "hybrid":
        loop_timing.extra["spin_margin_us"] = margin * 1e6
        loop_timing.extra["spin_margin_source"] = source
    return Pacer(transport, policy, margin)


def _wait_for_configuration(
    drive: DriveSide, transport: Transport, timeout_s: float, options: HostOptions
) -> None:
    deadline = time.monotonic() + timeout_s
    wanted = set(drive.node_ids)
    while not wanted <= drive.configured:
        if options.stopped:
            raise HostAbortError(
                options.interrupt_code, options.interrupt_reason("while waiting for the controller")
            )
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            missing = sorted(wanted - drive.configured)
            reached = transport.peer_alive("controller")
            what = (
                "no controller reachable"
                if reached is False
                else f"no controller configured drive(s) {missing}"
            )
            raise HostAbortError(
                EXIT_PEER_LOST, f"start-up: {what} within {timeout_s:g} s ({transport.route})"
            )
        startup = drive.startup_frames(time.monotonic())  # an ODrive's Heartbeat, from power-on
        if startup:
            transport.send_many(startup)
        frame = transport.recv(min(remaining, 0.05))
        if frame is None:
            continue
        replies = drive.on_frame(frame, frame.timestamp or time.monotonic())
        if replies:
            transport.send_many(replies)


def _controller_lost(drive: DriveSide, abort_cycles: int, options: HostOptions) -> bool:
    """No valid command for ``abort_cycles``: under ``fjr run`` the controller is lost (exit 3);
    ``fjr drive`` alone keeps its drives powered unless ``--exit-on-controller-lost``, and then only
    once the master had commanded them."""
    if drive.cycles_without_command < abort_cycles or options.stopped:
        return False
    if not options.standalone:
        return True
    return options.exit_on_controller_lost and drive.commands.last_valid_cycle >= 0


def _first_trip(drive: DriveSide) -> str:
    times = [t for u in drive.units for t in u.watchdog_trip_times_s]
    return f"{min(times):.6f} s" if times else "(not tripped)"


def _drive_lockstep(
    drive: DriveSide,
    pacer: Pacer,
    abort_cycles: int,
    options: HostOptions,
    timing: Any,
    loop_timing: LoopTiming,
    faults: FaultInjector | None = None,
) -> None:
    """Lockstep cycles, frames taken by the loop (:meth:`Pacer.recv_until`) or, with the
    ``callback`` policy on a transport that has a receiving thread of its own (Zenoh), handed to
    the cycles in that thread; either way the same :class:`_LockstepCycles` runs, so the results are
    the same bit for bit."""
    cycles = _LockstepCycles(drive, pacer, abort_cycles, options, timing, loop_timing, faults)
    if pacer.policy == "callback" and _run_in_receive_thread(cycles, pacer.transport, options):
        return
    cycles.start()
    while not cycles.finished:
        if cycles.waiting:
            frame = pacer.recv_until(cycles.deadline)
            if frame is not None:
                cycles.deliver(frame)
                continue
            cycles.finish(timed_out=True)
        else:
            cycles.finish(timed_out=False)


class _LockstepCycles:
    """Lockstep cycle after cycle, as steps that frames drive: :meth:`start` sends cycle k's
    feedback and Sync; :meth:`deliver` takes what comes back; :meth:`finish` steps the plant once
    the cycle's commands are in (or its wait timed out) and starts the next.

    ``faults``: the scenario's injected faults, applied here, at the drive's side of the transport,
    to the frames it sends and to those it receives, in the order the in-process loop applies them,
    so that the run equals the in-process one bit for bit. With faults the drive waits for exactly
    the commands the controller will send this cycle (ControllerView).
    """

    def __init__(
        self,
        drive: DriveSide,
        pacer: Pacer,
        abort_cycles: int,
        options: HostOptions,
        timing: Any,
        loop_timing: LoopTiming,
        faults: FaultInjector | None,
    ) -> None:
        self.drive = drive
        self.transport = pacer.transport
        self.budget = pacer.budget = drive.budget
        self.abort_cycles = abort_cycles
        self.options = options
        self.timeout_s = timing.lockstep_timeout_ms / 1000.0
        self.n_steps = timing.n_steps
        self.loop_timing = loop_timing
        self.faults = faults
        self.view = drive.controller_view() if faults is not None else None
        self.k = 0
        self.finished = False
        self.deadline = 0.0
        self.awaited = 0
        self.controller_vanished = False
        self.cycle_start = 0.0
        self.last_progress = 0.0

    @property
    def waiting(self) -> bool:
        """Whether the current cycle still waits for commands."""
        if self.view is not None:
            return self.awaited > 0
        return not self.drive.commands_complete

    def start(self) -> None:
        """Cycle k: its feedback, status and Sync sent; its commands awaited until the deadline."""
        options, drive, budget = self.options, self.drive, self.budget
        if options.stopped:
            raise HostAbortError(options.interrupt_code, options.interrupt_reason(f"at cycle {self.k}"))
        now = self.cycle_start = time.monotonic()
        if self.k == 0:
            self.loop_timing.started = now
        budget.end_cycle()
        if self.faults is not None:
            for node in self.faults.reboots_due(drive.time, drive.node_ids):
                drive.reboot(node)  # a drive_reboot on the timeline: its power goes off now
        frames = drive.cycle_frames(now)
        if self.view is not None:
            frames = self.faults.apply(frames, drive.time, "controller")
            # Frames to wait for: one command per node for each cycle the controller will answer
            # now (none when the faults took what it needs; many when a stalled one catches up),
            # and a configuration for each rebooted drive's status.
            self.awaited = self.view.frames_answered(frames)
        self.transport.send_many(frames)  # one bundle on Zenoh
        drive.sync_sent(time.monotonic())
        budget.lap(TRANSPORT)
        # Zenoh liveliness: once the controller's token is gone, do not wait for its commands; the
        # watchdog and the abort rule then end the run in simulated time without wall-clock waits.
        self.controller_vanished = self.transport.peer_alive("controller") is False
        self.deadline = now + (0.0 if self.controller_vanished else self.timeout_s)

    def deliver(self, frame: Frame) -> None:
        """One frame received while the cycle waits."""
        drive = self.drive
        arrived = [frame]
        if self.view is not None:
            self.awaited -= 1
            arrived = self.faults.apply(arrived, drive.time, "drive")
        for delivered in arrived:
            replies = drive.on_frame(delivered, frame.timestamp or time.monotonic(), True)
            if replies and self.faults is not None:
                replies = self.faults.apply(replies, drive.time, "controller")  # a rebooted drive's ack
            if replies:
                self.transport.send_many(replies)
                self.budget.lap(TRANSPORT)

    def finish(self, timed_out: bool) -> None:
        """Step the plant over cycle k (its commands in, or ``timed_out``), then start cycle k + 1."""
        drive, options, loop_timing = self.drive, self.options, self.loop_timing
        if timed_out:
            loop_timing.lockstep_timeouts += 1
        if self.faults is not None:
            # Commands delayed from earlier cycles and due now, when no command of this cycle came
            # to bring them (the in-process loop hands them over in the same place).
            for delivered in self.faults.apply([], drive.time, "drive"):
                replies = drive.on_frame(delivered, time.monotonic(), True)
                if replies:
                    self.transport.send_many(self.faults.apply(replies, drive.time, "controller"))
        drive.finish_cycle(self.cycle_start, True)
        self.k += 1
        loop_timing.cycles = self.k
        if _controller_lost(drive, self.abort_cycles, options):
            vanished = ""
            if self.controller_vanished:
                vanished = " (controller vanished: its liveliness token is gone)"
            raise HostAbortError(
                EXIT_PEER_LOST,
                f"no valid command for {drive.cycles_without_command} cycles "
                f"({drive.cycles_without_command * drive.dt * 1000:g} ms simulated): controller lost"
                f"{vanished}; "
                f"drives in safe torque off since t={_first_trip(drive)}",
            )
        if options.progress is not None and self.cycle_start - self.last_progress > 0.1:
            options.progress(self.k, self.n_steps)
            self.last_progress = self.cycle_start
        if self.k < self.n_steps:
            self.start()
            return
        self.finished = True
        if options.progress is not None:
            options.progress(self.n_steps, self.n_steps)
        loop_timing.ended = time.monotonic()


def _run_in_receive_thread(cycles: _LockstepCycles, transport: Transport, options: HostOptions) -> bool:
    """Run the cycles in the transport's receiving thread: each command is handled where it arrives
    (no wake-up of this thread per frame). This thread only starts them, watches the deadline of
    the waiting cycle and the stop request, and raises what the cycles raised. False: the transport
    cannot (then the caller pulls)."""
    # The cycles run in one thread at a time: the receiving one or this one. Reentrant: the frames
    # already queued are handed over inside deliver_in_receive_thread, while this thread holds it.
    lock = threading.RLock()
    done = threading.Event()
    raised: list[BaseException] = []
    budget = cycles.budget

    def advance() -> None:
        while not cycles.finished and not cycles.waiting:
            cycles.finish(timed_out=False)

    def on_frames(frames: list[Frame]) -> None:
        with lock:
            if cycles.finished or raised:
                return  # after the last cycle, or after an error (the loop ends; nothing is applied)
            budget.lap(WAIT)
            try:
                for frame in frames:
                    if cycles.finished:
                        break
                    cycles.deliver(frame)
                    advance()
            except BaseException as exc:  # (raised again in the host's thread)
                raised.append(exc)
            if cycles.finished or raised:
                done.set()

    if not transport.has_receive_thread:
        return False
    with lock:
        cycles.start()
        advance()
        transport.deliver_in_receive_thread(on_frames)
    try:
        while not done.is_set():
            with lock:
                remaining = cycles.deadline - time.monotonic()
            done.wait(min(max(remaining, 0.0), 0.1))
            with lock:
                if cycles.finished or raised:
                    break
                if options.stopped:
                    raise HostAbortError(
                        options.interrupt_code, options.interrupt_reason(f"at cycle {cycles.k}")
                    )
                if cycles.waiting and time.monotonic() >= cycles.deadline:
                    budget.lap(WAIT)
                    try:
                        cycles.finish(timed_out=True)
                        advance()
                    except BaseException as exc:  # (raised below, as the handler's)
                        raised.append(exc)
    finally:
        transport.deliver_in_receive_thread(None)
    raise_what_the_handler_raised(transport, raised)
    return True


def _drive_realtime(
    drive: DriveSide,
    pacer: Pacer,
    abort_cycles: int,
    options: HostOptions,
    loop_timing: LoopTiming,
    n_steps: int,
    faults: FaultInjector | None = None,
) -> None:
    """Wall-clock paced: cycle k starts at t0 + k·dt (absolute schedule: no drift accumulates).

    ``faults``: applied at the drive's side both ways as in lockstep, their delays on the wall
    clock: the loop also wakes when a delayed frame is due, and hands it over (or sends it) then.
    """
    transport = pacer.transport
    budget = pacer.budget = drive.budget
    monotonic = time.monotonic
    dt = drive.dt
    lateness_us = loop_timing.release_lateness_us
    work_us = loop_timing.cycle_work_us
    t0 = monotonic() + 0.01
    loop_timing.started = t0
    last_progress = 0.0
    # When the cycle's commands come back, after its Sync (a running average of the round trip):
    # hybrid waiting spins around that moment too, so the command is not seen a wake-up late.
    round_trip_s: float | None = None
    start = t0

    def take(frame: Frame) -> None:
        replies = drive.on_frame(frame, frame.timestamp or monotonic(), False)
        if replies and faults is not None:
            replies = faults.apply(replies, drive.time, "controller", monotonic())
        if replies:
            transport.send_many(replies)
            budget.lap(TRANSPORT)

    def received(frame: Frame) -> list[Frame]:
        if faults is None:
            return [frame]
        return faults.apply([frame], drive.time, "drive", monotonic())

    def release_due() -> None:
        """The delayed frames due now: commands handed to the drive, the drive's frames sent."""
        now = monotonic()
        for frame in faults.apply([], drive.time, "drive", now):  # type: ignore[union-attr]
            take(frame)
        outgoing = faults.apply([], drive.time, "controller", now)  # type: ignore[union-attr]
        if outgoing:
            transport.send_many(outgoing)
            budget.lap(TRANSPORT)

    def wake_at(release: float) -> float:
        if faults is None:
            return release
        due = [t for t in (faults.next_due_s("drive"), faults.next_due_s("controller")) if t is not None]
        return min([release, *due])

    for k in range(n_steps):
        if options.stopped:
            raise HostAbortError(options.interrupt_code, options.interrupt_reason(f"at cycle {k}"))
        release = t0 + k * dt
        # Wait for the release time, handling frames that arrive meanwhile.
        while True:
            expected = None
            if round_trip_s is not None and k > 0 and not drive.commands_complete:
                expected = start + round_trip_s
            wake = wake_at(release)
            frame = pacer.recv_until(wake, expected)
            if frame is None:
                if wake < release:
                    release_due()
                    continue
                break
            was_complete = drive.commands_complete
            for delivered in received(frame):
                take(delivered)
            arrival = frame.timestamp or monotonic()
            if k > 0 and not was_complete and drive.commands_complete and arrival - start < dt:
                seen = arrival - start
                round_trip_s = seen if round_trip_s is None else 0.9 * round_trip_s + 0.1 * seen
        if faults is not None:
            release_due()  # what is due at the release itself
        start = monotonic()
        budget.end_cycle()
        if k > 0:
            drive.finish_cycle(start, False)  # apply the latest valid command over [t_{k-1}, t_k]
            if _controller_lost(drive, abort_cycles, options):
                raise HostAbortError(
                    EXIT_PEER_LOST,
                    f"no valid command for {drive.cycles_without_command} cycles: controller lost; "
                    f"drives in safe torque off since t={_first_trip(drive)}",
                )
        if faults is not None:
            for node in faults.reboots_due(drive.time, drive.node_ids):
                drive.reboot(node)
        frames = drive.cycle_frames(start)
        if faults is not None:
            frames = faults.apply(frames, drive.time, "controller", start)
        transport.send_many(frames)  # one bundle on Zenoh
        done = monotonic()
        drive.sync_sent(done)
        budget.lap(TRANSPORT)
        late = start - release
        lateness_us.append(late * 1e6)
        work_us.append((done - start) * 1e6)
        if late + (done - start) > dt:
            loop_timing.deadline_misses += 1
        loop_timing.cycles = k
        if options.progress is not None and start - last_progress > 0.1:
            options.progress(k + 1, n_steps)
            last_progress = start
    # The last cycle's commands: collect until its period ends, then step it.
    end = t0 + n_steps * dt
    while True:
        wake = wake_at(end)
        frame = pacer.recv_until(wake)
        if frame is None:
            if wake < end:
                release_due()
                continue
            break
        for delivered in received(frame):
            take(delivered)
    drive.finish_cycle(monotonic(), False)
    if options.progress is not None:
        options.progress(n_steps, n_steps)
    loop_timing.cycles = n_steps
    loop_timing.ended = monotonic()
