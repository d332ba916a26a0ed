"""The assembly of a run from a scenario: the plant, the drive side, the controller side.

Every run builds its pieces here, whether its frames go through a transport (bridge.hosts) or not
(bridge.cycle.loop). The drive side needs the plant FMU; the controller side needs only the
scenario (:func:`wire_gear_ratios`), so the controller can be pointed at real drives on a machine
that has neither the FMU nor a C compiler.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bridge.cycle.controller_side import ControllerSide
from bridge.cycle.drive_side import DisturbanceTorques, DriveConfig, DriveSide, make_codec
from bridge.cycle.plant import FmuPlant, PlantError, read_description
from bridge.scenario import Scenario, ScenarioError, plant_parameters
from controller import get_disturbance, get_reference, make_controller
from fmu_plant.nominal import default_parameters, inertia_matrix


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
        where = f"{scenario.source}: " if scenario.source else ""
        raise PlantError(f"{where}plant.fmu: FMU file {str(path)!r} not found")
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


def _joint_names(name: str, n_joint: int) -> list[str]:
    return [f"{name}[{i}]" for i in range(1, n_joint + 1)]


def wire_gear_ratios(scenario: Scenario) -> list[float]:
    """r per joint for the wire's link-referred motor values, from the scenario alone (no FMU read).

    In order: ``drive.gear_ratio``; the plant parameters ``r[i]`` (preset and overrides); for the
    built-in plant its declared defaults. A third-party plant that sets none of these is an error
    here: only the drive side reads its FMU, and the controller must not guess.
    """
    n = scenario.n_joint
    if scenario.drive.gear_ratio is not None:
        if len(scenario.drive.gear_ratio) != n:
            raise ScenarioError(
                f"drive.gear_ratio: expected {n} values, found {len(scenario.drive.gear_ratio)}"
            )
        return [float(r) for r in scenario.drive.gear_ratio]
    known: dict[str, Any] = dict(default_parameters()) if scenario.plant.fmu == "builtin" else {}
    known.update(plant_parameters(scenario))
    names = _joint_names("r", n)
    missing = [name for name in names if name not in known]
    if missing:
        raise ScenarioError(
            f"drive.gear_ratio: the controller needs each joint's gear ratio without reading the plant "
            f"FMU {scenario.plant.fmu!r}; set drive.gear_ratio (or the parameters {missing})"
        )
    return [float(known[name]) for name in names]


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
        return [float(merged.get(key, default)) for key in _joint_names(name, n)]

    gear = list(scenario.drive.gear_ratio) if scenario.drive.gear_ratio else per_joint("r", 1.0)
    if len(gear) != n:
        raise PlantError(f"drive.gear_ratio: expected {n} values, found {len(gear)}")

    if scenario.plant.initial_on_reference and all(key in start for key in _joint_names("q0", n)):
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
        if int(merged.get("coupling", 0)) == 1 and n == 2:
            # Diagonal of D(q0) of the planar arm; exact only near that configuration (docs/results.md).
            inertia = np.diag(inertia_matrix(merged, float(merged.get("q0[2]", 0.0)))).copy()
        else:
            inertia = (
                np.array(per_joint("I", 0.0))
                + np.array(per_joint("m", 0.0)) * np.array(per_joint("lc", 0.0)) ** 2
            )
        link_inertia = np.where(inertia > 0, inertia, 1.0)
    if spec.motor_inertia is not None:
        motor_inertia = np.asarray(spec.motor_inertia, dtype=float)
    else:
        motor_inertia = np.array(per_joint("J", 1.0))
    return PlantSetup(fmu_path, params, gear, link_inertia, motor_inertia)


def make_plant(scenario: Scenario, setup: PlantSetup) -> FmuPlant:
    return FmuPlant(
        setup.fmu_path,
        scenario.n_joint,
        parameters=setup.parameters,
        variables=scenario.plant.variables,
    )


def make_drive_side(scenario: Scenario, plant: FmuPlant, setup: PlantSetup) -> DriveSide:
    drive = scenario.drive
    config = DriveConfig(
        node_ids=tuple(drive.node_ids),
        step_s=scenario.timing.step_s,
        torque_limit_nm=drive.torque_limit_nm,
        watchdog_ms=drive.watchdog_ms,
        status_divider=drive.status_divider,
        fd=drive.fd,
        command_max_age_cycles=drive.command_max_age_cycles,
    )
    disturbance = None
    if scenario.disturbance.signal != "zero":
        disturbance = DisturbanceTorques(
            get_disturbance(scenario.disturbance.signal, scenario.n_joint),
            setup.link_inertia,
            setup.motor_inertia,
            scenario.disturbance.scale,
        )
    codec = make_codec(drive.node_ids, setup.gear_ratio, drive.feedback_layout)
    return DriveSide(plant, codec, config, disturbance)


def make_controller_side(
    scenario: Scenario, gear_ratio: list[float] | None = None, record_theta: bool = False
) -> ControllerSide:
    """The controller side; its gear ratios come from the scenario unless given (no FMU is read)."""
    drive = scenario.drive
    gear_ratio = wire_gear_ratios(scenario) if gear_ratio is None else gear_ratio
    return ControllerSide(
        make_controller(scenario.controller),
        make_codec(drive.node_ids, gear_ratio, drive.feedback_layout),
        drive.node_ids,
        scenario.timing.step_s,
        drive.torque_limit_nm,
        record_theta=record_theta,
    )
