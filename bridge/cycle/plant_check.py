"""The plant check, before any process starts: the scenario's FMU against the contract.

Every role of bridge.plant_contract is resolved for the scenario's joints, and every scenario option
the FMU would have to honour is checked: an option it cannot honour is an error that names the
option and the missing variable, never a silent fallback. ``fjr fmu check`` prints the same table;
``fjr run`` runs it first (bridge.run.resolve) and keeps it in summary.json (``plant_check``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bridge.cycle.plant import PlantError, RoleBinding, bind_roles, read_description
from bridge.plant_contract import ALWAYS, ROLES
from bridge.scenario import Scenario, plant_parameters
from controller import ControllerError, get_disturbance, get_reference

#: The built-in plant's parameters behind the default disturbance inertias (τ = inertia · d).
_INERTIA_PARAMETERS = {"link": ("I", "m", "lc"), "motor": ("J",)}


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


@dataclass
class PlantCheck:
    """The check's verdict: the binding of every role, and every error and warning as one line."""

    fmu_path: Path
    binding: RoleBinding
    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    start_values: dict[str, Any] = field(default_factory=dict)  # the FMU's declared start values

    @property
    def ok(self) -> bool:
        return not self.errors

    def raise_for_errors(self) -> None:
        """PlantError with every mismatch, one line each (the first line says how many)."""
        if self.errors:
            more = f" (and {len(self.errors) - 1} more below)" if len(self.errors) > 1 else ""
            raise PlantError("\n".join([self.errors[0] + more, *self.errors[1:]]))

    def table(self) -> str:
        """The check table as text: role, joint, FMU variable, declared unit, causality, status."""
        header = ("role", "joint", "FMU variable", "unit", "causality", "status")
        rows = [
            (
                r.role,
                "" if r.joint is None else str(r.joint),
                r.variable,
                r.unit or "-",
                r.causality or "-",
                r.status,
            )
            for r in self.binding.rows
        ]
        widths = [max(len(row[i]) for row in [header, *rows]) for i in range(5)]
        lines = [f"{self.fmu_path.name}: {self.binding.n_joint} joint(s)"]
        for row in [header, *rows]:
            lines.append(
                "  ".join(cell.ljust(width) for cell, width in zip(row[:5], widths, strict=True))
                + "  "
                + row[5]
            )
        for warning in self.warnings:
            lines.append(f"warning: {warning}")
        for error in self.errors:
            lines.append(f"error: {error}")
        return "\n".join(lines)

    def as_dict(self) -> dict[str, Any]:
        """For summary.json: the table's rows, the conversions, warnings and errors."""
        return {
            "fmu": str(self.fmu_path),
            "n_joint": self.binding.n_joint,
            "ok": self.ok,
            "roles": [
                {
                    "role": r.role,
                    "joint": r.joint,
                    "variable": r.variable,
                    "unit": r.unit,
                    "causality": r.causality,
                    "level": r.level,
                    "status": r.status,
                }
                for r in self.binding.rows
            ],
            "conversions": self.binding.conversions(),
            "warnings": list(self.warnings),
            "errors": list(self.errors),
        }


def _is_zero(signal: Any) -> bool:
    return all(not terms for terms in signal.terms)


def needed_roles(scenario: Scenario) -> dict[str, str]:
    """Role → why this scenario needs it (the roles missing here are optional for it)."""
    needed = {role.name: "by every run" for role in ROLES if role.needed_by == ALWAYS}
    if scenario.plant.initial_on_reference:
        why = "by plant.initial_on_reference = true (set it false to start where the FMU starts)"
        needed.update(q0=why, qd0=why, start_at_equilibrium=why)
    if scenario.drive.gear_ratio is None:
        needed["gear_ratio"] = "for the wire's link-referred motor values (or state drive.gear_ratio)"
    try:
        disturbance = get_disturbance(scenario.disturbance.signal, scenario.n_joint)
    except ControllerError:
        return needed  # reported by check_plant
    name = scenario.disturbance.signal
    if not _is_zero(disturbance.link) and scenario.disturbance.scale != 0:
        needed["d_link"] = f"by disturbance.signal = {name!r} (its link part; or signal = 'zero')"
    if not _is_zero(disturbance.motor) and scenario.disturbance.scale != 0:
        needed["d_motor"] = f"by disturbance.signal = {name!r} (its motor part; or signal = 'zero')"
    return needed


def check_plant(scenario: Scenario, fmu_path: Path | None = None) -> PlantCheck:
    """Check the scenario's plant FMU (or ``fmu_path``) against the contract and the scenario.

    :raises PlantError: only for an FMU that cannot be read at all (not FMI 2.0 co-simulation, not a
        zip); every other mismatch is collected in :attr:`PlantCheck.errors`.
    """
    fmu_path = fmu_path if fmu_path is not None else fmu_path_of(scenario)
    description = read_description(fmu_path)
    n = scenario.n_joint
    names = scenario.plant.variables.model_dump()
    needed = needed_roles(scenario)
    binding = bind_roles(description, fmu_path.name, n, names, needed)
    check = PlantCheck(fmu_path, binding, list(binding.errors), list(binding.warnings))
    by_name = {v.name: v for v in description.modelVariables}
    check.start_values = {v.name: v.start for v in description.modelVariables if v.start is not None}

    beyond = names["torque"].format(i=n + 1)
    if beyond in by_name:
        check.errors.append(
            f"{fmu_path.name}: has a torque input {beyond!r} for joint {n + 1}, but drive.node_ids "
            f"gives {n} joint(s): that joint would stay unpowered (give one node id per joint)"
        )
    try:
        get_reference(scenario.controller.reference, n)
    except ControllerError as exc:
        check.errors.append(f"controller.reference: {exc}")
    try:
        disturbance = get_disturbance(scenario.disturbance.signal, n)
    except ControllerError as exc:
        check.errors.append(f"disturbance.signal: {exc}")
        disturbance = None
    parameters = plant_parameters(scenario)
    unknown = [name for name in parameters if name not in by_name]
    if unknown:
        check.errors.append(f"{fmu_path.name}: plant.parameters names no variable of the FMU: {unknown}")
    if disturbance is not None and scenario.disturbance.scale != 0:
        known = {**check.start_values, **parameters}
        for side, signal in (("link", disturbance.link), ("motor", disturbance.motor)):
            given = getattr(scenario.disturbance, f"{side}_inertia")
            if _is_zero(signal) or given is not None:
                continue
            wanted = [f"{p}[{i}]" for p in _INERTIA_PARAMETERS[side] for i in range(1, n + 1)]
            missing = [name for name in wanted if name not in known]
            if missing:
                check.errors.append(
                    f"disturbance.{side}_inertia: needed to turn the {side} disturbance into torques, "
                    f"and {fmu_path.name} has no {missing[0]!r} to derive it from; state "
                    f"disturbance.{side}_inertia (one value per joint)"
                )
    for side in ("link", "motor"):
        given = getattr(scenario.disturbance, f"{side}_inertia")
        if given is not None and len(given) != n:
            check.errors.append(f"disturbance.{side}_inertia: expected {n} values, found {len(given)}")
    if scenario.drive.gear_ratio is not None and len(scenario.drive.gear_ratio) != n:
        check.errors.append(
            f"drive.gear_ratio: expected {n} values (one per drive node), "
            f"found {len(scenario.drive.gear_ratio)}"
        )
    return check


def check_fmu(fmu_path: Path) -> PlantCheck:
    """The contract alone, for an FMU without a scenario: its joints counted by the contract's torque
    names (``tau[1]``, ``tau[2]`` ...), only the roles every run needs required."""
    description = read_description(fmu_path)
    names = {v.name for v in description.modelVariables}
    torque = next(role for role in ROLES if role.name == "torque")
    n = 0
    while torque.variable(torque.builtin, n + 1) in names:
        n += 1
    needed = {role.name: "by every run" for role in ROLES if role.needed_by == ALWAYS}
    binding = bind_roles(description, fmu_path.name, max(n, 1), {}, needed)
    check = PlantCheck(fmu_path, binding, list(binding.errors), list(binding.warnings))
    if n == 0:
        check.errors.insert(
            0,
            f"{fmu_path.name}: has no torque input {torque.variable(torque.builtin, 1)!r} (the contract's "
            "names); give --scenario with a [plant.variables] map of its names",
        )
    return check
