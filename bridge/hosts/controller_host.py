"""The controller's host loop: configure the drives, then answer every Sync with torque commands.

It needs only the scenario — not the plant FMU, not a C compiler — so it can be pointed at real
drives on a machine of their own. Exit codes and the report: bridge.hosts.report.
"""

from __future__ import annotations

import math
import os
import threading
import time
from typing import Any

from bridge.cycle.assembly import make_controller_side
from bridge.cycle.controller_side import ControllerSide
from bridge.cycle.stats import TRANSPORT, WAIT
from bridge.hosts.options import HostOptions, close_recording, open_handled_frames, open_recording
from bridge.hosts.pacing import (
    Pacer,
    raise_what_the_handler_raised,
    realtime_section,
    resolved_policy,
    spin_margin_s,
)
from bridge.hosts.report import (
    EXIT_CONFIG,
    EXIT_CONTROLLER,
    EXIT_PEER_LOST,
    Ending,
    HostAbortError,
    finish_report,
    recorded_ending,
)
from bridge.protocol import layout
from bridge.results.metrics import percentiles
from bridge.results.spool import CONTROLLER_BUS_LOG, HandledFrames, Spool
from bridge.scenario import Scenario, ScenarioError
from bridge.transport import Frame, Transport
from controller import ControllerError, ControllerInputError

#: How often the torque-limit configuration is re-sent until every drive has acknowledged it.
CONFIG_RESEND_S = 0.5
#: Receive poll while waiting: bounds how late a stop request or a vanished peer is noticed.
POLL_S = 0.1
SYNC_ID = layout.SYNC.arbitration_id(0)


def run_controller_host(scenario: Scenario, transport: Transport, options: HostOptions) -> int:
    """The controller process: configure the drives, then answer every Sync with torque commands."""
    out_dir = options.out_dir
    timing = scenario.timing
    result: dict[str, Any] = {"role": "controller", "pid": os.getpid(), "mode": timing.mode}
    side: ControllerSide | None = None
    spool: Spool | None = None
    handled: HandledFrames | None = None
    recording: int | None = None
    ending = Ending()
    try:
        with recorded_ending(ending, lambda: side.last_cycle if side is not None else None):
            try:
                side = make_controller_side(scenario)
            except (ScenarioError, ControllerError) as exc:
                raise HostAbortError(EXIT_CONFIG, str(exc)) from None
            # On disk as it runs, written by a process of its own (bridge.results.spool).
            spool = Spool(idle=timing.mode == "realtime")
            side.record.stream_to(out_dir / "controller.csv", spool)
            if options.bus_log:
                # Every frame this host handled, in that order: what fjr replay feeds back.
                handled = open_handled_frames(out_dir, spool, CONTROLLER_BUS_LOG)
                result["bus_log_clock_offset_s"] = handled.bus_log.offset
            if options.mcap:
                recording = open_recording(
                    spool, out_dir / "controller.mcap", scenario, {"controller": side.record}, None,
                    options.live_socket,
                )  # fmt: skip
            try:
                try:
                    policy = resolved_policy(timing, transport.kind)
                except ValueError as exc:
                    raise HostAbortError(EXIT_CONFIG, str(exc)) from None
                result["timing"] = {"wait": policy}
                realtime = timing.mode == "realtime"
                section = realtime_section(
                    realtime, timing, "controller", options.fifo_priority, policy, transport.kind != "virtual"
                )
                with section as rt_info:
                    result["timing"].update(rt_info)
                    # The margin is measured as the loop will wake: FIFO, timer slack and all.
                    margin, source = spin_margin_s(timing) if policy == "hybrid" else (0.0, "")
                    if policy == "hybrid":
                        result["timing"].update(spin_margin_us=margin * 1e6, spin_margin_source=source)
                    pacer = Pacer(transport, policy, margin)
                    try:
                        _serve(side, pacer, scenario, options, handled)
                    finally:
                        result["timing"]["spins"] = pacer.spins
            except (FloatingPointError, ControllerInputError) as exc:
                raise HostAbortError(EXIT_CONTROLLER, str(exc)) from None
            ending.complete()
    finally:
        if side is not None:
            with ending.closing("controller.csv"):
                side.record.close()
            result.update(side.summary())
            result["streams"] = side.stats.streams_dict()
            result["feedback_age_us"] = percentiles(side.feedback_age_us)
            result["cycle_budget"] = side.budget.as_dict()
        if handled is not None:
            with ending.closing(CONTROLLER_BUS_LOG):
                handled.stop()
        if spool is not None:
            with ending.closing("the records"):
                close_recording(spool, recording)
                spool.close()
        finish_report(out_dir / "controller.json", result, transport, ending)
    return ending.code


def _serve(
    side: ControllerSide,
    pacer: Pacer,
    scenario: Scenario,
    options: HostOptions,
    handled: HandledFrames | None = None,
) -> None:
    """Configure the drives, then answer every Sync: frames taken by this loop, or (the ``callback``
    policy, Zenoh) handled in the transport's receiving thread once the drives are configured.
    ``handled`` records every frame taken and sent, in that order."""
    transport = pacer.transport
    pacer.budget = side.budget
    timing = scenario.timing
    served = _Served(side, timing.n_steps, timing.step_s, handled)
    if timing.mode == "realtime" and hasattr(side, "sync_period_s"):
        side.sync_period_s = timing.step_s  # a CANopen master: its SYNC is the drives' clock
    idle_s = max(5.0, 20 * timing.lockstep_timeout_ms / 1000.0)
    monotonic = time.monotonic
    started = monotonic()
    last_config = -math.inf
    in_receive_thread = pacer.policy == "callback" and transport.has_receive_thread
    while not served.all_done:
        if options.stopped:
            raise HostAbortError(options.interrupt_code, options.interrupt_reason())
        now = monotonic()
        # Start-up only: a drive that reboots later says so in its status and is configured again
        # by the controller side itself (one frame, in the cycle's order: lockstep stays exact).
        if not side.ever_configured and now - last_config > CONFIG_RESEND_S:
            if now - started > timing.startup_timeout_s:
                # Say which it is: nobody there at all, or drives there that did not answer.
                reached = transport.peer_alive("drive")
                what = (
                    "no drive reachable"
                    if reached is False
                    else "no drive acknowledged the torque-limit configuration"
                )
                raise HostAbortError(
                    EXIT_PEER_LOST,
                    f"start-up: {what} within {timing.startup_timeout_s:g} s ({transport.route}; "
                    f"acknowledged: {sorted(side.acknowledged) or 'none'} of {side.node_ids})"
                    + "".join(f"; {abort}" for abort in getattr(side, "sdo_aborts", [])),
                )
            served.send(side.startup_frames(), transport)
            last_config = now
        if in_receive_thread and side.ever_configured:
            _serve_in_receive_thread(served, transport, options, idle_s)
            return
        frame = pacer.recv_around(served.expected_sync, POLL_S)
        if frame is None:
            _check_idle(served, transport, options, idle_s)
            continue
        served.on_frames([frame], transport)


class _Served:
    """Frames in, commands out: what the controller host does with each frame it receives."""

    def __init__(self, side: ControllerSide, n_steps: int, dt: float, handled: HandledFrames | None) -> None:
        self.side = side
        self.n_steps = n_steps
        self.dt = dt
        self.handled = handled
        self.budget = side.budget
        self.last_frame = time.monotonic()
        self.expected_sync: float | None = None  # when the next Sync should arrive (hybrid spins then)

    @property
    def all_done(self) -> bool:
        last = self.side.last_cycle
        return last is not None and last >= self.n_steps - 1

    def send(self, frames: list[Frame], transport: Transport) -> None:
        """Frames this host sends of its own accord (the configuration, a master's SYNC)."""
        transport.send_many(frames)
        if self.handled is not None:
            self.handled.sent(frames, time.monotonic())

    def on_frames(self, frames: list[Frame], transport: Transport) -> None:
        side, budget, handled = self.side, self.budget, self.handled
        for frame in frames:
            self.last_frame = arrival = frame.timestamp or time.monotonic()
            if handled is not None:
                handled.received(frame, arrival)
            replies = side.on_frame(frame, arrival)
            if frame.arbitration_id == SYNC_ID:
                self.expected_sync = arrival + self.dt
            if replies:
                transport.send_many(replies)  # one cycle's commands: one bundle on Zenoh
                if handled is not None:
                    handled.sent(replies, time.monotonic())
                budget.lap(TRANSPORT)
                due = side.take_due_sync() if hasattr(side, "take_due_sync") else None
                if due is not None:  # a CANopen master's clock: SYNC at its time, not before
                    _sleep_until(due[0])
                    self.send([due[1]], transport)
                    budget.lap(WAIT)
                if side.ever_configured:
                    budget.end_cycle()  # a controller cycle ends with its commands sent


def _sleep_until(deadline: float) -> None:
    """Block until ``deadline`` on time.monotonic (a late deadline returns at once)."""
    remaining = deadline - time.monotonic()
    if remaining > 0:
        time.sleep(remaining)


def _check_idle(served: _Served, transport: Transport, options: HostOptions, idle_s: float) -> None:
    """Nothing arrived for a while: stop if told to, or if the drives are gone or silent."""
    if options.stopped:  # told to stop: that, not what follows from the others stopping too
        raise HostAbortError(options.interrupt_code, options.interrupt_reason())
    if not served.side.ever_configured:
        return
    if transport.peer_alive("drive") is False:
        raise HostAbortError(
            EXIT_PEER_LOST, "drive vanished: its liveliness token is gone (process ended or link lost)"
        )
    if time.monotonic() - served.last_frame > idle_s:
        raise HostAbortError(EXIT_PEER_LOST, f"no frame from the drives for {idle_s:g} s")


def _serve_in_receive_thread(
    served: _Served, transport: Transport, options: HostOptions, idle_s: float
) -> None:
    """Answer each Sync in the thread its frames arrive on (no wake-up of this one per cycle); this
    thread watches for the end, the stop request and silent drives, and raises what the handler
    raised."""
    lock = threading.RLock()  # reentrant: queued frames are handed over while this thread holds it
    done = threading.Event()
    raised: list[BaseException] = []
    budget = served.budget

    def on_frames(frames: list[Frame]) -> None:
        with lock:
            if raised or served.all_done:
                return
            budget.lap(WAIT)
            try:
                served.on_frames(frames, transport)
            except BaseException as exc:  # (raised again in the host's thread)
                raised.append(exc)
            if raised or served.all_done:
                done.set()

    with lock:
        transport.deliver_in_receive_thread(on_frames)
    try:
        while not done.wait(POLL_S):
            with lock:
                if raised or served.all_done:
                    break
                if time.monotonic() - served.last_frame > POLL_S:
                    _check_idle(served, transport, options, idle_s)
                elif options.stopped:
                    raise HostAbortError(options.interrupt_code, options.interrupt_reason())
    finally:
        transport.deliver_in_receive_thread(None)
    raise_what_the_handler_raised(transport, raised)
