"""Assembly of a run from a scenario, and the in-process closed loop (no transport).

``make_plant``, ``make_drive_side`` and ``make_controller_side`` build the pieces that every run
uses, whether the frames go through a transport (bridge.hosts) or not. :func:`run_closed_loop` is
the reference baseline: the FMU and the controller stepped together at the control period.

* ``quantize=False``: the controller sees the FMU's outputs exactly, and its torque goes to the drive
  rules unrounded — the ideal sampled-data loop.
* ``quantize=True``: the same loop with every value passing through the drive protocol's encoder and
  decoder (fixed-point rounding, the wire's torque range) exactly as on a bus. A lockstep run over
  any transport must equal this to 1e-12 (it is in fact bit-identical).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bridge.metrics import tracking_metrics
from bridge.plant import FmuPlant, PlantError, read_description
from bridge.records import ColumnRecorder
from bridge.scenario import Scenario, plant_parameters
from bridge.sides import ControllerSide, DriveSide, make_codec
from controller import get_disturbance, get_reference, make_controller


def fmu_path_of(scenario: Scenario) -> Path:
    """The scenario's FMU: the built-in one (built on first use) or the given file."""
    if scenario.plant.fmu == "builtin":
        from fmu_plant import default_fmu_path

        return default_fmu_path()
    path = Path(scenario.plant.fmu).expanduser()
    if not path.is_absolute() and scenario.source:
        candidate = Path(scenario.source).parent / path
        if candidate.exists():
            path = candidate
    if not path.is_file():
        raise PlantError(f"plant.fmu: FMU file {str(path)!r} not found")
    return path


def _start_values(fmu_path: Path) -> dict[str, Any]:
    description = read_description(fmu_path)
    values: dict[str, Any] = {}
    for var in description.modelVariables:
        if var.start is None:
            continue
        try:
            values[var.name] = float(var.start) if var.type == "Real" else var.start
        except (TypeError, ValueError):
            values[var.name] = var.start
    return values


@dataclass(frozen=True)
class PlantSetup:
    fmu_path: Path
    parameters: dict[str, Any]
    gear_ratio: list[float]
    link_inertia: np.ndarray
    motor_inertia: np.ndarray


def plant_setup(scenario: Scenario) -> PlantSetup:
    """FMU path, the parameters to set, and the per-joint constants the drives need."""
    fmu_path = fmu_path_of(scenario)
    n = scenario.n_joint
    start = _start_values(fmu_path)
    params = dict(plant_parameters(scenario))
    merged = {**start, **params}

    def per_joint(name: str, default: float) -> list[float]:
        return [float(merged.get(f"{name}[{i}]", default)) for i in range(1, n + 1)]

    gear = list(scenario.drive.gear_ratio) if scenario.drive.gear_ratio else per_joint("r", 1.0)
    if len(gear) != n:
        raise PlantError(f"drive.gear_ratio: expected {n} values, found {len(gear)}")

    if scenario.plant.initial_on_reference and all(f"q0[{i}]" in start for i in range(1, n + 1)):
        reference = get_reference(scenario.controller.reference, n)
        q0 = reference.value(0.0)
        qd0 = reference.first(0.0)
        for i in range(n):
            params.setdefault(f"q0[{i + 1}]", float(q0[i]))
            params.setdefault(f"qd0[{i + 1}]", float(qd0[i]))
            if f"qmd0[{i + 1}]" in start:
                params.setdefault(f"qmd0[{i + 1}]", float(qd0[i]) / gear[i])
        if "start_at_equilibrium" in start:
            params.setdefault("start_at_equilibrium", True)
        merged = {**start, **params}

    spec = scenario.disturbance
    if spec.link_inertia is not None:
        link_inertia = np.asarray(spec.link_inertia, dtype=float)
    else:
        inertia = (
            np.array(per_joint("I", 0.0))
            + np.array(per_joint("m", 0.0)) * np.array(per_joint("lc", 0.0)) ** 2
        )
        if int(merged.get("coupling", 0)) == 1 and n == 2:
            # Diagonal of D(q0) of the planar arm; exact only near that configuration (docs/results.md).
            m2, l1, lc2 = float(merged["m[2]"]), float(merged["l[1]"]), float(merged["lc[2]"])
            q0_2 = float(merged.get("q0[2]", 0.0))
            inertia[0] = inertia[0] + inertia[1] + m2 * (l1**2 + 2 * l1 * lc2 * np.cos(q0_2))
        link_inertia = np.where(inertia > 0, inertia, 1.0)
    if spec.motor_inertia is not None:
        motor_inertia = np.asarray(spec.motor_inertia, dtype=float)
    else:
        motor_inertia = np.array(per_joint("J", 1.0))
    return PlantSetup(fmu_path, params, gear, link_inertia, motor_inertia)


def make_plant(scenario: Scenario, setup: PlantSetup | None = None) -> FmuPlant:
    setup = setup or plant_setup(scenario)
    return FmuPlant(
        setup.fmu_path,
        scenario.n_joint,
        parameters=setup.parameters,
        variables=scenario.plant.variables,
    )


def make_drive_side(scenario: Scenario, plant: FmuPlant, setup: PlantSetup) -> DriveSide:
    drive = scenario.drive
    disturbance = None
    if scenario.disturbance.signal != "zero":
        disturbance = get_disturbance(scenario.disturbance.signal, scenario.n_joint)
    return DriveSide(
        plant,
        make_codec(drive.node_ids, setup.gear_ratio, drive.feedback_layout),
        drive.node_ids,
        scenario.timing.step_s,
        drive.torque_limit_nm,
        drive.watchdog_ms,
        drive.status_divider,
        disturbance=disturbance,
        disturbance_inertia=(setup.link_inertia, setup.motor_inertia),
        disturbance_scale=scenario.disturbance.scale,
        fd=drive.fd,
    )


def make_controller_side(
    scenario: Scenario, gear_ratio: list[float], record_theta: bool = False
) -> ControllerSide:
    drive = scenario.drive
    return ControllerSide(
        make_controller(scenario.controller),
        make_codec(drive.node_ids, gear_ratio, drive.feedback_layout),
        drive.node_ids,
        scenario.timing.step_s,
        drive.torque_limit_nm,
        record_theta=record_theta,
    )


def n_steps_of(scenario: Scenario) -> int:
    return round(scenario.timing.duration_s / scenario.timing.step_s)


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


def merged_tracking(drive_record: ColumnRecorder, controller_record: ColumnRecorder) -> dict[str, Any]:
    """Tracking figures from the drive's plant record and the controller's reference, joined on k."""
    k_drive = drive_record.column("k").astype(int)
    k_ctrl = controller_record.column("k").astype(int)
    _common, i_drive, i_ctrl = np.intersect1d(k_drive, k_ctrl, return_indices=True)
    q = drive_record.columns_matching("q")[i_drive]
    q_d = controller_record.columns_matching("q_d")[i_ctrl]
    tau = drive_record.columns_matching("tau_cmd")[i_drive]
    tau = np.where(np.isnan(tau), 0.0, tau)
    saturated = drive_record.columns_matching("saturated")[i_drive] > 0.5
    t = drive_record.column("t")[i_drive]
    return tracking_metrics(t, q, q_d, tau, saturated)


def run_closed_loop(
    scenario: Scenario,
    quantize: bool = True,
    record_theta: bool = False,
    time_steps: bool = False,
    on_cycle: Callable[[int, int], None] | None = None,
) -> LoopResult:
    """Plant FMU and controller in one process, stepped together at ``timing.step_s``."""
    import time as _time

    setup = plant_setup(scenario)
    plant = make_plant(scenario, setup)
    try:
        drive = make_drive_side(scenario, plant, setup)
        ctrl = make_controller_side(scenario, setup.gear_ratio, record_theta=record_theta)
        n_steps = n_steps_of(scenario)
        step_us: list[float] = []
        if quantize:
            for frame in ctrl.startup_frames():
                for reply in drive.on_frame(frame):
                    ctrl.on_frame(reply)
        for k in range(n_steps):
            if quantize:
                commands = []
                for frame in drive.cycle_frames():
                    commands += ctrl.on_frame(frame)
                for frame in commands:
                    drive.on_frame(frame)
            else:
                if time_steps:
                    start = _time.perf_counter()
                    torques = ctrl.compute(k, drive.measurement())
                    step_us.append((_time.perf_counter() - start) * 1e6)
                else:
                    torques = ctrl.compute(k, drive.measurement())
                drive.accept_torques(torques)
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
