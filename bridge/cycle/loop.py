"""The in-process closed loop: plant FMU and controller stepped together, no transport, no clock.

This is the reference every transported run is checked against, and the fastest way to run a
scenario.

* ``quantize=False``: the controller sees the FMU's outputs exactly, and its torque goes to the drive
  rules unrounded — the ideal sampled-data loop.
* ``quantize=True``: the same loop with every value passing through the drive protocol's encoder and
  decoder (fixed-point rounding, the wire's torque range) exactly as on a bus. A lockstep run over
  any transport must equal this to 1e-12 (it is in fact bit-identical).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bridge.cycle.assembly import make_controller_side, make_drive_side, make_plant, plant_setup
from bridge.results.metrics import merged_tracking
from bridge.results.records import ColumnRecorder
from bridge.scenario import Scenario


@dataclass
class LoopResult:
    """What a run leaves behind, whichever way it ran."""

    drive_record: ColumnRecorder
    controller_record: ColumnRecorder
    drive_summary: dict[str, Any]
    controller_summary: dict[str, Any]
    theta1: list[np.ndarray] = field(default_factory=list)
    theta2: list[np.ndarray] = field(default_factory=list)
    step_us: list[float] = field(default_factory=list)

    def tracking(self) -> dict[str, Any]:
        return merged_tracking(self.drive_record, self.controller_record)


def exchange_startup(ctrl: Any, drive: Any) -> None:
    """Start-up in one process: the controller side's frames to the drives and their answers back,
    until neither has more to say (a CANopen master sends each drive's next SDO download on the
    answer to the last, then NMT start)."""
    to_drive = list(ctrl.startup_frames())
    while to_drive:
        answers = [reply for frame in to_drive for reply in drive.on_frame(frame)]
        to_drive = [back for frame in answers for back in ctrl.on_frame(frame)]


def run_closed_loop(
    scenario: Scenario,
    quantize: bool = True,
    record_theta: bool = False,
    time_steps: bool = False,
    on_cycle: Callable[[int, int], None] | None = None,
) -> LoopResult:
    """Plant FMU and controller in one process, stepped together at ``timing.step_s``."""
    setup = plant_setup(scenario)
    plant = make_plant(scenario, setup)
    try:
        drive = make_drive_side(scenario, plant, setup)
        ctrl = make_controller_side(scenario, setup.gear_ratio, record_theta=record_theta)
        n_steps = scenario.timing.n_steps
        step_us: list[float] = []
        if quantize:
            exchange_startup(ctrl, drive)
        for k in range(n_steps):
            if quantize:
                commands = []
                for frame in drive.cycle_frames():
                    commands += ctrl.on_frame(frame)
                for frame in commands:
                    drive.on_frame(frame)
            elif time_steps:
                start = time.perf_counter()
                torques = ctrl.compute(k, drive.measurement())
                step_us.append((time.perf_counter() - start) * 1e6)
                drive.accept_torques(torques)
            else:
                drive.accept_torques(ctrl.compute(k, drive.measurement()))
            drive.finish_cycle()
            if on_cycle is not None:
                on_cycle(k, n_steps)
        return LoopResult(
            drive.record,
            ctrl.record,
            drive.summary(),
            ctrl.summary(),
            theta1=ctrl.theta1,
            theta2=ctrl.theta2,
            step_us=step_us,
        )
    finally:
        plant.close()
