"""A low-overhead way to drive the plant FMU through fmpy.

fmpy's ``FMU2Slave.setReal/getReal`` build new ctypes arrays on every call; at a 1 ms control
period that costs more than the model itself. ``FastStepper`` keeps the value-reference and value
arrays preallocated and calls the fmpy-loaded ``fmi2SetReal``/``fmi2DoStep``/``fmi2GetReal``
function pointers of the same instance directly, checking every status.

``open_plant`` instantiates the FMU with a logger that keeps the FMU's messages, applies
parameters by name (unknown names rejected) and leaves the instance ready to step.
"""

from __future__ import annotations

import ctypes
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fmu_plant.errors import FmuParameterError, FmuRuntimeError
from fmu_plant.native import stepper_type

_STATUS_NAMES = {0: "OK", 1: "Warning", 2: "Discard", 3: "Error", 4: "Fatal", 5: "Pending"}
DEFAULT_OUTPUTS = (
    "q[1]",
    "q[2]",
    "qd[1]",
    "qd[2]",
    "qm[1]",
    "qm[2]",
    "qmd[1]",
    "qmd[2]",
    "tau_applied[1]",
    "tau_applied[2]",
    "tau_spring[1]",
    "tau_spring[2]",
)
DEFAULT_INPUTS = ("tau[1]", "tau[2]", "d_link[1]", "d_link[2]", "d_motor[1]", "d_motor[2]")


#: fmi2Status values (FMI 2.0 §2.1.3): messages below warning are not kept.
FMI2_WARNING = 1
#: How many of the FMU's latest warning/error messages are kept (drive.json shows them).
MAX_MESSAGES = 50


def last_messages(messages: Sequence[str] | None, count: int = 3) -> str:
    """The FMU's latest messages on one line (its own words: what failed and why), oldest first."""
    if not messages:
        return "no log message"
    lines = [" ".join(message.split()) for message in messages[-count:]]
    return " | ".join(dict.fromkeys(lines))  # repeated messages once


class FastStepper:
    """``set inputs -> doStep -> get outputs`` on an instantiated, initialised fmpy ``FMU2Slave``.

    Parameters:
        fmu          fmpy FMU2Slave after exitInitializationMode
        input_vrs    value references of the Real inputs, in the order ``step`` receives them
        output_vrs   value references of the Real outputs, in the order ``step`` returns them
        messages     list the FMU's logger appends to (used in error messages), optional

    ``step`` returns the preallocated ctypes output array (index it, or ``list(...)`` to copy);
    it is overwritten by the next call.
    """

    def __init__(
        self, fmu: Any, input_vrs: Sequence[int], output_vrs: Sequence[int], messages: list[str] | None = None
    ) -> None:
        self._component = ctypes.c_void_p(fmu.component)
        self._set_real = fmu.dll.fmi2SetReal
        self._do_step = fmu.dll.fmi2DoStep
        self._get_real = fmu.dll.fmi2GetReal
        self._n_in = len(input_vrs)
        self._n_out = len(output_vrs)
        self._in_vrs = (ctypes.c_uint * self._n_in)(*input_vrs)
        self._out_vrs = (ctypes.c_uint * self._n_out)(*output_vrs)
        self.inputs = (ctypes.c_double * self._n_in)()
        self.outputs = (ctypes.c_double * self._n_out)()
        self._messages = messages
        # The same three calls as one (fmu_plant/_native.c), when built: see step_values.
        native = stepper_type()
        self.implementation = "native" if native is not None else "python"
        self._native_step = None
        if native is not None:
            addresses = [
                ctypes.cast(function, ctypes.c_void_p).value
                for function in (self._set_real, self._do_step, self._get_real)
            ]
            stepper = native(*addresses, self._component.value, list(input_vrs), list(output_vrs))
            self._native_step = stepper.step

    def _fail(self, function: str, status: int) -> FmuRuntimeError:
        return FmuRuntimeError(
            f"{function} returned {_STATUS_NAMES.get(status, status)}: {last_messages(self._messages)}"
        )

    def set_inputs(self, values: Sequence[float]) -> None:
        """Set the Real inputs (``len(values)`` must equal the number of input references)."""
        self.inputs[:] = values
        status = self._set_real(self._component, self._in_vrs, self._n_in, self.inputs)
        if status > 1:
            raise self._fail("fmi2SetReal", status)

    def do_step(self, time: float, step_size: float) -> None:
        """Advance from communication point ``time`` by ``step_size`` seconds."""
        status = self._do_step(self._component, time, step_size, 1)
        if status > 1:
            raise self._fail("fmi2DoStep", status)

    def get_outputs(self) -> ctypes.Array:
        """Read the Real outputs into the preallocated array and return it."""
        status = self._get_real(self._component, self._out_vrs, self._n_out, self.outputs)
        if status > 1:
            raise self._fail("fmi2GetReal", status)
        return self.outputs

    def step_values(self, time: float, step_size: float, inputs: Sequence[float]) -> list[float]:
        """:meth:`step` with the outputs as a new list of floats (one call into C when built)."""
        if self._native_step is not None:
            result = self._native_step(time, step_size, inputs)
            if type(result) is not list:
                raise self._fail(*result)
            return result
        return self.step(time, step_size, inputs)[:]

    def step(self, time: float, step_size: float, inputs: Sequence[float]) -> ctypes.Array:
        """One cycle: set inputs, ``doStep(time, step_size)``, get outputs."""
        self.inputs[:] = inputs
        status = self._set_real(self._component, self._in_vrs, self._n_in, self.inputs)
        if status > 1:
            raise self._fail("fmi2SetReal", status)
        status = self._do_step(self._component, time, step_size, 1)
        if status > 1:
            raise self._fail("fmi2DoStep", status)
        status = self._get_real(self._component, self._out_vrs, self._n_out, self.outputs)
        if status > 1:
            raise self._fail("fmi2GetReal", status)
        return self.outputs


@dataclass
class Plant:
    """An instantiated plant FMU (fmpy ``FMU2Slave``) with its variables and captured log."""

    fmu: Any
    model_description: Any
    unzip_dir: str
    value_references: dict[str, int]
    variable_types: dict[str, str]
    messages: list[str] = field(default_factory=list)
    _callbacks: Any = None

    def stepper(
        self, inputs: Sequence[str] = DEFAULT_INPUTS, outputs: Sequence[str] = DEFAULT_OUTPUTS
    ) -> FastStepper:
        """A ``FastStepper`` for the named Real inputs/outputs of this instance."""
        return FastStepper(
            self.fmu, self.references(inputs, "Real"), self.references(outputs, "Real"), self.messages
        )

    def references(self, names: Sequence[str], expected_type: str | None = None) -> list[int]:
        """Value references for ``names``; ``FmuParameterError`` for unknown names or wrong types."""
        refs = []
        for name in names:
            if name not in self.value_references:
                raise FmuParameterError(
                    f"unknown FMU variable {name!r}; expected one of: " + ", ".join(self.value_references)
                )
            if expected_type and self.variable_types[name] != expected_type:
                raise FmuParameterError(
                    f"expected {name!r} to be a {expected_type} variable "
                    f"but it is {self.variable_types[name]}"
                )
            refs.append(self.value_references[name])
        return refs

    def close(self) -> None:
        """Terminate (if possible) and free the instance."""
        import contextlib

        with contextlib.suppress(Exception):
            self.fmu.terminate()
        if "pythonfmu" in (self.model_description.generationTool or "").lower():
            # A PythonFMU binary leaves objects of its own in this interpreter; unloading the library
            # (fmpy's freeInstance does) makes the next garbage collection crash on them. The
            # instance is freed, the library stays loaded until the process ends.
            self.fmu.fmi2FreeInstance(self.fmu.component)
        else:
            self.fmu.freeInstance()


def set_parameters(plant: Plant, parameters: Mapping[str, float | int | bool]) -> None:
    """Set parameters/start values by name, each with the setter of its declared type."""
    from fmpy.fmi1 import FMICallException

    for name, value in parameters.items():
        (vr,) = plant.references([name])
        kind = plant.variable_types[name]
        try:
            if kind == "Real":
                plant.fmu.setReal([vr], [float(value)])
            elif kind == "Integer":
                plant.fmu.setInteger([vr], [int(value)])
            else:
                plant.fmu.setBoolean([vr], [bool(value)])
        except FMICallException as exc:
            last = last_messages(plant.messages) if plant.messages else str(exc)
            raise FmuParameterError(f"setting {name} = {value!r} failed: {last}") from exc


def open_plant(
    fmu_path: str | Path | None = None,
    parameters: Mapping[str, float | int | bool] | None = None,
    start_time: float = 0.0,
    instance_name: str = "plant",
    initialize: bool = True,
) -> Plant:
    """Instantiate the plant FMU with fmpy, set ``parameters`` by name, and initialise it.

    With ``initialize=False`` the instance is left in initialization mode (so inputs can still be
    set before ``plant.fmu.exitInitializationMode()``). Errors from the FMU raise
    ``FmuParameterError`` / ``FmuRuntimeError`` carrying the FMU's log message.
    """
    from fmpy import calloc, extract, free, read_model_description
    from fmpy.fmi1 import FMICallException
    from fmpy.fmi2 import (
        FMU2Slave,
        fmi2CallbackAllocateMemoryTYPE,
        fmi2CallbackFreeMemoryTYPE,
        fmi2CallbackFunctions,
        fmi2CallbackLoggerTYPE,
    )

    from fmu_plant.build import default_fmu_path

    path = str(fmu_path if fmu_path is not None else default_fmu_path())
    model_description = read_model_description(path)
    unzip_dir = extract(path)
    messages: list[str] = []

    def logger(_env: Any, _name: bytes, status: int, category: bytes, message: bytes) -> None:
        # Logging is on (so FMUs that only log when asked, e.g. PythonFMU's exceptions, say why
        # they failed); what is kept is warnings and worse, the latest MAX_MESSAGES of them.
        if status < FMI2_WARNING:
            return
        text = message.decode("utf-8", "replace").replace("%%", "%")
        messages.append(text)
        if len(messages) > 2 * MAX_MESSAGES:
            del messages[:-MAX_MESSAGES]

    callbacks = fmi2CallbackFunctions()
    callbacks.logger = fmi2CallbackLoggerTYPE(logger)
    callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)

    fmu = FMU2Slave(
        guid=model_description.guid,
        unzipDirectory=unzip_dir,
        modelIdentifier=model_description.coSimulation.modelIdentifier,
        instanceName=instance_name,
    )
    fmu.instantiate(callbacks=callbacks, loggingOn=True)
    plant = Plant(
        fmu=fmu,
        model_description=model_description,
        unzip_dir=unzip_dir,
        value_references={v.name: v.valueReference for v in model_description.modelVariables},
        variable_types={v.name: v.type for v in model_description.modelVariables},
        messages=messages,
        _callbacks=callbacks,
    )
    try:
        fmu.setupExperiment(startTime=start_time)
        set_parameters(plant, parameters or {})
        fmu.enterInitializationMode()
        if initialize:
            try:
                fmu.exitInitializationMode()
            except FMICallException as exc:
                reason = last_messages(messages) if messages else str(exc)
                raise FmuParameterError(f"initialising the plant failed: {reason}") from exc
    except BaseException:
        fmu.freeInstance()
        raise
    return plant
