"""The one-call plant step (fmu_plant/_native.c) against FastStepper's three ctypes calls.

Two instances of the built-in FMU, one stepped each way with the same inputs: every output after
every step must be the same float (the FMU computes the same thing; only the calling differs).
An FMU error must read the same through both (the FMU's own log message).
"""

from __future__ import annotations

import math
import shutil

import pytest

from fmu_plant.errors import FmuRuntimeError
from fmu_plant.fastio import DEFAULT_INPUTS, DEFAULT_OUTPUTS, FastStepper, open_plant

pytest.importorskip("fmu_plant._native", reason="one-call plant step not built")


def test_the_one_call_step_is_built_where_a_compiler_is() -> None:
    if shutil.which("cc") is None:
        pytest.skip("no C compiler here")
    plant = open_plant()
    try:
        assert plant.stepper().implementation == "native"
    finally:
        plant.close()


def _python_stepper(plant, monkeypatch: pytest.MonkeyPatch) -> FastStepper:
    monkeypatch.setenv("FJR_NATIVE", "0")
    stepper = plant.stepper()
    monkeypatch.delenv("FJR_NATIVE")
    assert stepper.implementation == "python"
    return stepper


def test_outputs_equal_the_ctypes_path_bit_for_bit(monkeypatch: pytest.MonkeyPatch) -> None:
    native_plant, python_plant = open_plant(), open_plant()
    try:
        native, python = native_plant.stepper(), _python_stepper(python_plant, monkeypatch)
        assert native.implementation == "native"
        t = 0.0
        for k in range(3000):
            s = math.sin(2 * math.pi * 0.7 * t)
            inputs = (10.9 + 3 * s, 2.0 - s, 0.1 * s, 0.0, 0.0, 0.05 * s)
            a = native.step_values(t, 1e-3, inputs)
            b = python.step_values(t, 1e-3, inputs)
            assert a == b, k
            assert len(a) == len(DEFAULT_OUTPUTS)
            t += 1e-3
        assert a != [0.0] * len(a)  # the arm moved
    finally:
        native_plant.close()
        python_plant.close()


def test_an_fmu_error_reads_the_same_both_ways(monkeypatch: pytest.MonkeyPatch) -> None:
    messages = []
    for native in (True, False):
        plant = open_plant()
        try:
            if not native:
                monkeypatch.setenv("FJR_NATIVE", "0")
            refs = plant.references(DEFAULT_INPUTS) + [999999]  # a value reference the FMU refuses
            stepper = FastStepper(plant.fmu, refs, plant.references(DEFAULT_OUTPUTS), plant.messages)
            monkeypatch.delenv("FJR_NATIVE", raising=False)
            assert stepper.implementation == ("native" if native else "python")
            with pytest.raises(FmuRuntimeError) as caught:
                stepper.step_values(0.0, 1e-3, [0.0] * len(refs))
            messages.append(str(caught.value))
        finally:
            plant.close()
    assert messages[0] == messages[1]
    assert messages[0].startswith("fmi2SetReal returned Error: ") and "999999" in messages[0]
