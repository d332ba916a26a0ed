"""The controller's host loop: configure the drives, then answer every Sync with torque commands.

It needs only the scenario — not the plant FMU, not a C compiler — so it can be pointed at real
drives on a machine of their own. Exit codes and the report: bridge.hosts.report.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

from bridge.cycle.assembly import make_controller_side
from bridge.cycle.controller_side import ControllerSide
from bridge.cycle.stats import TRANSPORT
from bridge.hosts.options import HostOptions
from bridge.hosts.pacing import Pacer, realtime_section, resolved_policy, spin_margin_s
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
from bridge.results.spool import Spool
from bridge.scenario import Scenario, ScenarioError
from bridge.transport import Transport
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
            try:
                policy = resolved_policy(timing, transport.kind)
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
                        _serve(side, pacer, scenario, options)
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
        if spool is not None:
            with ending.closing("the records"):
                spool.close()
        finish_report(out_dir / "controller.json", result, transport, ending)
    return ending.code


def _serve(side: ControllerSide, pacer: Pacer, scenario: Scenario, options: HostOptions) -> None:
    transport = pacer.transport
    budget = pacer.budget = side.budget
    timing = scenario.timing
    dt = timing.step_s
    expected_sync: float | None = None  # when the next Sync should arrive (hybrid waits spin then)
    n_steps = timing.n_steps
    idle_s = max(5.0, 20 * timing.lockstep_timeout_ms / 1000.0)
    monotonic = time.monotonic
    started = monotonic()
    last_config = -math.inf
    last_frame = monotonic()
    while side.last_cycle is None or side.last_cycle < n_steps - 1:
        if options.stopped:
            raise HostAbortError(options.interrupt_code, options.interrupt_reason())
        now = monotonic()
        if not side.configured and now - last_config > CONFIG_RESEND_S:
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
                    f"acknowledged: {sorted(side.acknowledged) or 'none'} of {side.node_ids})",
                )
            transport.send_many(side.startup_frames())
            last_config = now
        frame = pacer.recv_around(expected_sync, POLL_S)
        if frame is None:
            if options.stopped:  # told to stop: that, not what follows from the others stopping too
                raise HostAbortError(options.interrupt_code, options.interrupt_reason())
            if side.configured and transport.peer_alive("drive") is False:
                raise HostAbortError(
                    EXIT_PEER_LOST,
                    "drive vanished: its liveliness token is gone (process ended or link lost)",
                )
            if side.configured and monotonic() - last_frame > idle_s:
                raise HostAbortError(EXIT_PEER_LOST, f"no frame from the drives for {idle_s:g} s")
            continue
        last_frame = frame.timestamp or monotonic()
        replies = side.on_frame(frame, last_frame)
        if frame.arbitration_id == SYNC_ID:
            expected_sync = last_frame + dt
        if replies:
            transport.send_many(replies)  # one cycle's commands: one bundle on Zenoh
            budget.lap(TRANSPORT)
            if side.configured:
                budget.end_cycle()  # a controller cycle ends with its commands sent
