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
from bridge.cycle.plant import FmuPlant, PlantError
from bridge.cycle.plant_check import PlantCheck, check_plant
from bridge.protocol.profiles import get_profile
from bridge.scenario import Scenario, ScenarioError, plant_parameters
from controller import get_disturbance, get_reference, make_controller
from fmu_plant.nominal import default_parameters, inertia_matrix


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
    check: PlantCheck | None = None


def _number(value: Any) -> float:
    return float(value) if not isinstance(value, str) else float(value.strip())


def plant_setup(scenario: Scenario) -> PlantSetup:
    """FMU path, the parameters to set, and the per-joint constants the drives need.

    Runs the plant check first (bridge.cycle.plant_check): a mismatch or an option the FMU cannot
    honour raises :class:`PlantError` with every mismatch, one line each.
    """
    check = check_plant(scenario)
    check.raise_for_errors()
    binding = check.binding
    n = scenario.n_joint
    params = dict(plant_parameters(scenario))
    merged = {**check.start_values, **params}

    def per_joint(name: str, default: float) -> list[float]:
        return [_number(merged.get(key, default)) for key in _joint_names(name, n)]

    if scenario.drive.gear_ratio:
        gear = [float(r) for r in scenario.drive.gear_ratio]
    else:
        # The check made sure the FMU has a gear ratio per joint (else drive.gear_ratio is needed).
        variables = binding.variables["gear_ratio"] or []
        unknown = [v.name for v in variables if v.name not in merged]
        if unknown:
            raise PlantError(
                f"drive.gear_ratio: {check.fmu_path.name} declares no start value for {unknown[0]!r}; "
                "state drive.gear_ratio or set it in plant.parameters"
            )
        gear = [_number(merged[v.name]) for v in variables]
        if len(gear) != n or not all(r > 0 for r in gear):
            raise PlantError(
                f"drive.gear_ratio: the FMU's gear ratios {gear} are not {n} positive numbers; "
                "state drive.gear_ratio"
            )

    if scenario.plant.initial_on_reference:
        reference = get_reference(scenario.controller.reference, n)
        q0 = reference.value(0.0)
        qd0 = reference.first(0.0)
        # Start values in the FMU's own units (the check resolved them); scenario parameters win.
        for i, variable in enumerate(binding.variables["q0"] or ()):
            params.setdefault(variable.name, variable.from_si(float(q0[i])))
        for i, variable in enumerate(binding.variables["qd0"] or ()):
            params.setdefault(variable.name, variable.from_si(float(qd0[i])))
        for i, variable in enumerate(binding.variables.get("qmd0") or ()):
            params.setdefault(variable.name, variable.from_si(float(qd0[i]) / gear[i]))
        for variable in binding.variables["start_at_equilibrium"] or ():
            params.setdefault(variable.name, True)
        merged = {**check.start_values, **params}

    spec = scenario.disturbance
    if spec.link_inertia is not None:
        link_inertia = np.asarray(spec.link_inertia, dtype=float)
    elif scenario.plant.fmu == "builtin" and int(merged.get("coupling", 0)) == 1 and n == 2:
        # Diagonal of D(q0) of the planar arm; exact only near that configuration (docs/results.md).
        link_inertia = np.diag(inertia_matrix(merged, _number(merged.get("q0[2]", 0.0)))).copy()
    else:
        # The built-in plant's I + m·lc² per joint (the check required these names when needed).
        inertia = (
            np.array(per_joint("I", 0.0))
            + np.array(per_joint("m", 0.0)) * np.array(per_joint("lc", 0.0)) ** 2
        )
        link_inertia = np.where(inertia > 0, inertia, 1.0)
    if spec.motor_inertia is not None:
        motor_inertia = np.asarray(spec.motor_inertia, dtype=float)
    else:
        motor_inertia = np.array(per_joint("J", 1.0))
    return PlantSetup(check.fmu_path, params, gear, link_inertia, motor_inertia, check)


def make_plant(scenario: Scenario, setup: PlantSetup) -> FmuPlant:
    return FmuPlant(
        setup.fmu_path,
        scenario.n_joint,
        parameters=setup.parameters,
        variables=scenario.plant.variables,
        binding=setup.check.binding if setup.check is not None else None,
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
    profile = get_profile(drive.profile)
    side: DriveSide = profile.drive_side(scenario, plant, setup, config, codec, disturbance)
    return side


def make_controller_side(
    scenario: Scenario,
    gear_ratio: list[float] | None = None,
    record_theta: bool = False,
    native: bool | None = None,
) -> ControllerSide:
    """The controller side; its gear ratios come from the scenario unless given (no FMU is read).
    ``native``: the controller's compiled step (None: where it applies; see make_controller)."""
    drive = scenario.drive
    gear_ratio = wire_gear_ratios(scenario) if gear_ratio is None else gear_ratio
    codec = make_codec(drive.node_ids, gear_ratio, drive.feedback_layout)
    side: ControllerSide = get_profile(drive.profile).controller_side(
        scenario, make_controller(scenario.controller, native=native), codec, list(gear_ratio), record_theta
    )
    return side
