"""The plant as the drives see it: an FMI 2.0 co-simulation FMU loaded with fmpy.

Works with the built-in FJR plant FMU or any third-party FMU whose variables are mapped in the
scenario's ``[plant.variables]``. Everything an FMU can get wrong at load time (wrong FMI version,
no co-simulation interface, missing or wrongly typed variables, unknown parameters) is reported as
one :class:`PlantError` line naming the FMU and the variable; an FMU that fails during a step raises
:class:`PlantStepError` so the host can stop cleanly with its files flushed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from bridge.plant_contract import ALWAYS, BASE_UNITS, ROLES, UnitDefinition, UnitResolution, resolve_unit
from fmu_plant.errors import FmuPlantError
from fmu_plant.fastio import FastStepper, open_plant


class PlantError(ValueError):
    """The FMU cannot be used as configured (load-time problem)."""


class PlantStepError(RuntimeError):
    """The FMU reported an error while stepping (run-time problem)."""


class SignalNames(Protocol):
    """FMU variable name patterns per role (the scenario's ``[plant.variables]``; bridge.plant_contract)."""

    torque: str
    q: str
    qd: str
    qm: str
    qmd: str


@dataclass(frozen=True)
class BoundVariable:
    """One FMU variable bound to a role of the contract for one joint (``joint`` None: not per joint)."""

    role: str
    joint: int | None
    name: str
    value_reference: int
    type: str
    unit: str  # as declared ("" when none)
    causality: str
    variability: str
    start: Any
    unit_resolution: UnitResolution

    def to_si(self, value: float) -> float:
        resolution = self.unit_resolution
        return resolution.factor * value + resolution.offset

    def from_si(self, value: float) -> float:
        resolution = self.unit_resolution
        return (value - resolution.offset) / resolution.factor


@dataclass(frozen=True)
class CheckRow:
    """One line of the check table: a role of one joint, the variable behind it, and its verdict."""

    role: str
    joint: int | None
    variable: str
    unit: str
    causality: str
    level: str  # ok | converted | warning | absent | error
    status: str


@dataclass
class RoleBinding:
    """Every role of the contract resolved against one FMU for ``n_joint`` joints."""

    fmu_name: str
    n_joint: int
    variables: dict[str, list[BoundVariable] | None] = field(default_factory=dict)  # None: absent
    rows: list[CheckRow] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def bound(self, role: str) -> list[BoundVariable] | None:
        return self.variables.get(role)

    def conversions(self) -> list[str]:
        return [
            f"{v.name} ({v.role}): {v.unit_resolution.note}"
            for variables in self.variables.values()
            for v in variables or ()
            if v.unit_resolution.converts
        ]


def _declared_unit(variable: Any) -> str:
    if variable.unit:
        return str(variable.unit)
    declared = getattr(variable, "declaredType", None)
    return str(declared.unit) if declared is not None and declared.unit else ""


def unit_definitions(description: Any) -> dict[str, UnitDefinition]:
    """The FMU's ``UnitDefinitions`` (fmpy's model description) as plain data."""
    definitions = {}
    for unit in description.unitDefinitions or ():
        base = unit.baseUnit
        if base is None:
            # FMI 2.0 makes <BaseUnit> optional: a bare <Unit name="N.m"/> says nothing about SI
            # (not "dimensionless"), so it resolves by its name (base None).
            definitions[unit.name] = UnitDefinition(None)
            continue
        definitions[unit.name] = UnitDefinition(
            tuple(int(getattr(base, name)) for name in BASE_UNITS), float(base.factor), float(base.offset)
        )
    return definitions


def bind_roles(
    description: Any,
    fmu_name: str,
    n_joint: int,
    names: Mapping[str, str | None],
    needed: Mapping[str, str],
) -> RoleBinding:
    """Resolve every role of the contract (bridge.plant_contract.ROLES) for joints 1..n_joint.

    ``names``: the name pattern per role (missing: the built-in name; None: not mapped). ``needed``:
    role → why it is needed ("always", "by plant.initial_on_reference = true" ...); a needed role
    that cannot be bound is an error line naming the FMU, the variable and the fix, an optional one
    is marked absent. Units are resolved against the FMU's UnitDefinitions (converted or rejected).
    """
    binding = RoleBinding(fmu_name, n_joint)
    by_name = {v.name: v for v in description.modelVariables}
    definitions = unit_definitions(description)
    for role in ROLES:
        pattern = names.get(role.name, role.builtin)
        reason = needed.get(role.name)
        joints: list[int | None] = list(range(1, n_joint + 1)) if role.per_joint else [None]
        if pattern is None:
            binding.variables[role.name] = None
            if reason is not None:
                binding.errors.append(
                    f"{fmu_name}: role {role.name!r} ({role.description}) is needed {reason}, but "
                    f"[plant.variables].{role.name} maps no variable"
                )
            binding.rows.append(CheckRow(role.name, None, "-", "", "", "absent", "not mapped"))
            continue
        found: list[BoundVariable] = []
        failed = False
        for joint in joints:
            name = role.variable(pattern, joint)
            var = by_name.get(name)
            if var is None:
                if reason is not None:
                    binding.errors.append(
                        f"{fmu_name}: expected a variable {name!r} (role {role.name}, needed {reason}), "
                        f"found none; map it in [plant.variables].{role.name}"
                    )
                    binding.rows.append(
                        CheckRow(role.name, joint, name, "", "", "error", f"missing (needed {reason})")
                    )
                else:
                    binding.rows.append(
                        CheckRow(role.name, joint, name, "", "", "absent", "absent (optional)")
                    )
                failed = True
                continue
            unit = _declared_unit(var)
            problem = None
            if var.type != role.type:
                problem = f"expected {name!r} of type {role.type}, found {var.type}"
            elif var.causality not in role.causalities:
                problem = (
                    f"expected {name!r} with causality {'/'.join(role.causalities)}, found {var.causality}"
                )
            elif var.variability not in role.variabilities:
                problem = (
                    f"expected {name!r} with variability {'/'.join(role.variabilities)}, "
                    f"found {var.variability}"
                )
            resolution = resolve_unit(role.quantity, unit, definitions)
            if problem is None and resolution.level == "error":
                problem = f"{name!r} (role {role.name}) {resolution.note}"
            if problem is not None:
                # A variable that is there but wrong is an error even for an optional role: it
                # would be bound by its name, so it must not silently be ignored either.
                binding.errors.append(f"{fmu_name}: {problem}")
                binding.rows.append(CheckRow(role.name, joint, name, unit, var.causality, "error", problem))
                failed = True
                continue
            if resolution.level == "warning":
                binding.warnings.append(f"{fmu_name}: {name!r} (role {role.name}) {resolution.note}")
            status = (
                f"warning: {resolution.note}" if resolution.level == "warning" else resolution.note or "ok"
            )
            binding.rows.append(
                CheckRow(role.name, joint, name, unit, var.causality, resolution.level, status)
            )
            found.append(
                BoundVariable(
                    role.name,
                    joint,
                    name,
                    var.valueReference,
                    var.type,
                    unit,
                    var.causality,
                    var.variability,
                    var.start,
                    resolution,
                )
            )
        binding.variables[role.name] = None if failed else found
    return binding


def _fmi_version(fmu_path: Path) -> str:
    """fmiVersion of the archive's modelDescription.xml, read before fmpy picks a parser by it."""
    import zipfile
    from xml.etree import ElementTree

    try:
        with zipfile.ZipFile(fmu_path) as archive, archive.open("modelDescription.xml") as xml:
            for _event, element in ElementTree.iterparse(xml, events=("start",)):
                return element.get("fmiVersion", "unknown")
    except (zipfile.BadZipFile, KeyError, ElementTree.ParseError, OSError) as exc:
        raise PlantError(f"{fmu_path}: not a readable FMU ({type(exc).__name__}: {exc})") from None
    return "unknown"


def read_description(fmu_path: Path) -> Any:
    """The FMU's model description, after the checks every plant FMU must pass (one-line errors)."""
    from fmpy import read_model_description

    if not fmu_path.is_file():
        raise PlantError(f"plant FMU {fmu_path} not found")
    version = _fmi_version(fmu_path)
    if version != "2.0":
        raise PlantError(f"{fmu_path}: expected an FMI 2.0 FMU, found FMI {version}")
    try:
        description = read_model_description(str(fmu_path), validate=False)
    except Exception as exc:  # fmpy raises plain Exceptions (BadZipFile, XML errors) for unreadable FMUs
        raise PlantError(f"{fmu_path}: not a readable FMU ({type(exc).__name__}: {exc})") from None
    if description.fmiVersion != "2.0":
        raise PlantError(f"{fmu_path}: expected an FMI 2.0 FMU, found FMI {description.fmiVersion}")
    if description.coSimulation is None:
        raise PlantError(f"{fmu_path}: expected a co-simulation FMU, found model exchange only")
    return description


class FmuPlant:
    """One FMU instance with its inputs and outputs resolved to value references once."""

    def __init__(
        self,
        fmu_path: str | Path,
        n_joint: int,
        parameters: dict[str, float | int | bool] | None = None,
        variables: SignalNames | None = None,
        start_time: float = 0.0,
        instance_name: str = "plant",
        binding: RoleBinding | None = None,
    ) -> None:
        self.fmu_path = Path(fmu_path)
        description = read_description(self.fmu_path)
        self.description = description
        self.n_joint = n_joint
        if binding is None:
            names = {
                role.name: getattr(variables, role.name) for role in ROLES if hasattr(variables, role.name)
            }
            binding = bind_roles(
                description,
                self.fmu_path.name,
                n_joint,
                names,
                {role.name: "by every run" for role in ROLES if role.needed_by == ALWAYS},
            )
            if binding.errors:
                raise PlantError(binding.errors[0])
        self.binding = binding
        inputs = [*binding.variables["torque"]]
        d_link, d_motor = binding.bound("d_link"), binding.bound("d_motor")
        self.has_d_link, self.has_d_motor = d_link is not None, d_motor is not None
        inputs += d_link or []
        inputs += d_motor or []
        outputs = [v for role in ("q", "qd", "qm", "qmd") for v in binding.variables[role]]
        tau_applied = binding.bound("tau_applied")
        self.has_tau_applied = tau_applied is not None
        outputs += tau_applied or []
        self._vr_inputs = [v.value_reference for v in inputs]
        self._vr_outputs = [v.value_reference for v in outputs]
        # Units other than SI are converted at this boundary only (identity: no arithmetic at all).
        self._input_units = (
            [(v.unit_resolution.offset, v.unit_resolution.factor) for v in inputs]
            if any(v.unit_resolution.converts for v in inputs)
            else None
        )
        self._output_units = (
            [(v.unit_resolution.factor, v.unit_resolution.offset) for v in outputs]
            if any(v.unit_resolution.converts for v in outputs)
            else None
        )

        try:
            self._plant = open_plant(
                self.fmu_path, parameters, start_time=start_time, instance_name=instance_name
            )
        except FmuPlantError as exc:
            raise PlantError(f"{self.fmu_path.name}: {exc}") from None
        except Exception as exc:  # fmpy raises plain Exceptions (missing binary, bad platform …)
            raise PlantError(f"{self.fmu_path.name}: cannot instantiate: {exc}") from None
        self._fmu = self._plant.fmu
        self._stepper = FastStepper(self._fmu, self._vr_inputs, self._vr_outputs, self._plant.messages)
        self._outputs: list[float] | None = None  # the outputs after the last step (None: read them)
        self._zeros = [0.0] * n_joint
        self.time = start_time

    def output_values(self) -> list[float]:
        """The outputs as one flat list: q, qd, qm, qmd (n_joint each), then tau_applied if mapped.

        A list, not numpy arrays: for a few joints a list slice is the cheaper per-cycle path. The
        list is the step's own (not a copy): read it, do not write to it.
        """
        if self._outputs is not None:
            return self._outputs  # a new list from every step, never written to afterwards
        return self._to_si(self._stepper.get_outputs()[:])

    def _to_si(self, values: list[float]) -> list[float]:
        units = self._output_units
        if units is None:
            return values
        return [factor * value + offset for value, (factor, offset) in zip(values, units, strict=True)]

    def step(
        self,
        dt: float,
        torque_nm: Sequence[float],
        d_link_nm: Sequence[float] | None = None,
        d_motor_nm: Sequence[float] | None = None,
    ) -> None:
        """Hold the inputs over [time, time + dt] and advance the FMU by one communication step."""
        # Any real numbers (floats, ints, numpy scalars): both stepping paths convert each to a double.
        values = list(torque_nm)
        if self.has_d_link:
            values += self._zeros if d_link_nm is None else d_link_nm
        if self.has_d_motor:
            values += self._zeros if d_motor_nm is None else d_motor_nm
        if self._input_units is not None:
            values = [
                (value - offset) / factor
                for value, (offset, factor) in zip(values, self._input_units, strict=True)
            ]
        try:
            self._outputs = self._to_si(self._stepper.step_values(self.time, dt, values))
        except FmuPlantError as exc:
            raise PlantStepError(f"{self.fmu_path.name}: step at t={self.time:.6f} s failed: {exc}") from None
        # Keep time as k * dt drift-free: the caller passes the same dt every cycle.
        self.time += dt

    @property
    def messages(self) -> list[str]:
        """What the FMU logged (its error messages say what was expected and what was found)."""
        return self._plant.messages

    def close(self) -> None:
        plant = getattr(self, "_plant", None)
        if plant is not None:
            self._plant = None
            plant.close()

    def __enter__(self) -> FmuPlant:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
