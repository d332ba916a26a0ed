"""The plant as the drives see it: an FMI 2.0 co-simulation FMU loaded with fmpy.

Works with the built-in FJR plant FMU or any third-party FMU whose variables are mapped in the
scenario's ``[plant.variables]``. Everything an FMU can get wrong at load time (wrong FMI version,
no co-simulation interface, missing or wrongly typed variables, unknown parameters) is reported as
one :class:`PlantError` line naming the FMU and the variable; an FMU that fails during a step raises
:class:`PlantStepError` so the host can stop cleanly with its files flushed.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Protocol

from fmu_plant.errors import FmuPlantError
from fmu_plant.fastio import FastStepper, open_plant
from fmu_plant.variables import BUILTIN_SIGNAL_NAMES


class PlantError(ValueError):
    """The FMU cannot be used as configured (load-time problem)."""


class PlantStepError(RuntimeError):
    """The FMU reported an error while stepping (run-time problem)."""


class SignalNames(Protocol):
    """FMU variable name patterns per drive signal (the scenario's ``[plant.variables]``)."""

    torque: str
    q: str
    qd: str
    qm: str
    qmd: str
    d_link: str | None
    d_motor: str | None
    tau_applied: str | None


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
    ) -> None:
        self.fmu_path = Path(fmu_path)
        variables = variables or SimpleNamespace(**BUILTIN_SIGNAL_NAMES)
        description = read_description(self.fmu_path)
        self.description = description
        self.n_joint = n_joint
        by_name = {v.name: v for v in description.modelVariables}

        def resolve(pattern: str | None, causality: tuple[str, ...], required: bool) -> list[int] | None:
            if pattern is None:
                return None
            refs = []
            for i in range(1, n_joint + 1):
                name = pattern.format(i=i)
                var = by_name.get(name)
                if var is None:
                    if not required:
                        return None
                    raise PlantError(
                        f"{self.fmu_path.name}: expected a variable {name!r} "
                        f"(map it in [plant.variables]), found none"
                    )
                if var.type != "Real":
                    raise PlantError(
                        f"{self.fmu_path.name}: expected {name!r} of type Real, found {var.type}"
                    )
                if var.causality not in causality:
                    raise PlantError(
                        f"{self.fmu_path.name}: expected {name!r} with causality {'/'.join(causality)}, "
                        f"found {var.causality}"
                    )
                refs.append(var.valueReference)
            return refs

        inputs = ("input",)
        outputs = ("output", "local")
        self._vr_torque = resolve(variables.torque, inputs, True)
        self._vr_d_link = resolve(variables.d_link, inputs, False)
        self._vr_d_motor = resolve(variables.d_motor, inputs, False)
        self._vr_outputs = (
            resolve(variables.q, outputs, True)
            + resolve(variables.qd, outputs, True)
            + resolve(variables.qm, outputs, True)
            + resolve(variables.qmd, outputs, True)
        )
        tau_applied = resolve(variables.tau_applied, outputs, False)
        self.has_tau_applied = tau_applied is not None
        if tau_applied:
            self._vr_outputs += tau_applied
        self._vr_inputs = list(self._vr_torque)
        if self._vr_d_link:
            self._vr_inputs += self._vr_d_link
        if self._vr_d_motor:
            self._vr_inputs += self._vr_d_motor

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
        return self._stepper.get_outputs()[:]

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
        if self._vr_d_link:
            values += self._zeros if d_link_nm is None else d_link_nm
        if self._vr_d_motor:
            values += self._zeros if d_motor_nm is None else d_motor_nm
        try:
            self._outputs = self._stepper.step_values(self.time, dt, values)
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
