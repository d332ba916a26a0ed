"""FMU state save/restore, error behaviour, and a second importer (libcosimpy)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException

import fmu_plant
from fmu_plant.errors import FmuParameterError, FmuRuntimeError
from fmu_plant.fastio import DEFAULT_OUTPUTS, open_plant


def torque(k: int) -> tuple[float, ...]:
    return (10.9 + math.sin(0.01 * k), 2.0 + math.cos(0.013 * k), 0.1, -0.1, 0.0, 0.2)


def run(stepper, t0: float, k0: int, n: int) -> list[list[float]]:
    rows = []
    for k in range(k0, k0 + n):
        rows.append(list(stepper.step(t0 + (k - k0) * 1e-3, 1e-3, torque(k))))
    return rows


@pytest.mark.parametrize("solver", [1, 2])
def test_get_set_fmu_state_reproduces_outputs_bit_for_bit(solver: int) -> None:
    plant = open_plant(parameters={"solver": solver, "h_max": 2.5e-4 if solver == 1 else 1e-3})
    stepper = plant.stepper()
    run(stepper, 0.0, 0, 300)
    state = plant.fmu.getFMUstate()
    first = run(stepper, 0.3, 300, 500)
    plant.fmu.setFMUstate(state)
    second = run(stepper, 0.3, 300, 500)
    assert first == second  # exact float equality
    plant.fmu.freeFMUstate(state)
    plant.close()


def test_serialized_state_restores_in_a_fresh_instance() -> None:
    plant = open_plant()
    stepper = plant.stepper()
    run(stepper, 0.0, 0, 250)
    state = plant.fmu.getFMUstate()
    blob = plant.fmu.serializeFMUstate(state)
    plant.fmu.freeFMUstate(state)
    expected = run(stepper, 0.25, 250, 400)
    plant.close()

    other = open_plant(instance_name="restored")
    restored = other.fmu.deSerializeFMUstate(blob)
    other.fmu.setFMUstate(restored)
    assert run(other.stepper(), 0.25, 250, 400) == expected
    other.fmu.freeFMUstate(restored)
    # a corrupted blob is refused with a message, not loaded
    with pytest.raises(FMICallException):
        other.fmu.deSerializeFMUstate(b"\0" * len(blob))
    assert "expected an FJRPlant state" in other.messages[-1]
    other.close()


@pytest.mark.parametrize(
    ("parameters", "message"),
    [
        ({"K[1]": 0.0}, "Expected K[1] > 0"),
        ({"J[2]": -0.1}, "Expected J[2] > 0"),
        ({"r[1]": 0.0}, "Expected r[1] != 0"),
        # link 1 without mass or inertia: D(q) is singular at q2 = 0
        ({"m[1]": 0.0, "I[1]": 0.0, "I[2]": 0.0}, "Expected the inertia matrix D(q) to be positive definite"),
        ({"coupling": 0, "m[2]": 0.0, "I[2]": 0.0}, "D22 = 0"),
        ({"coupling": 2}, "Expected coupling = 0 or 1 but was 2"),
        ({"h_max": 0.0}, "Expected h_max > 0"),
    ],
)
def test_bad_parameters_give_fmi2error_with_a_message(parameters: dict, message: str) -> None:
    with pytest.raises(FmuParameterError) as info:
        open_plant(parameters=parameters)
    assert message in str(info.value)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_inputs_are_rejected(bad: float) -> None:
    plant = open_plant()
    stepper = plant.stepper()
    before = list(stepper.get_outputs())
    with pytest.raises(FmuRuntimeError) as info:
        stepper.step(0.0, 1e-3, (bad, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert "expected a finite value for tau[1]" in str(info.value)
    assert list(stepper.get_outputs()) == before  # nothing stepped, nothing stored
    assert plant.fmu.getReal(plant.references(["tau[1]"])) == [0.0]
    # the instance is still usable with a good value
    assert np.isfinite(list(stepper.step(0.0, 1e-3, (1.0, 0.0, 0.0, 0.0, 0.0, 0.0)))).all()
    plant.close()


def test_non_finite_parameter_is_rejected() -> None:
    with pytest.raises(FmuParameterError) as info:
        open_plant(parameters={"K[1]": math.nan})
    assert "expected a finite value for K[1]" in str(info.value)


def test_wrong_communication_point_says_expected_and_found() -> None:
    plant = open_plant()
    stepper = plant.stepper()
    stepper.step(0.0, 1e-3, (0.0,) * 6)
    with pytest.raises(FmuRuntimeError) as info:
        stepper.do_step(0.5, 1e-3)
    assert "expected currentCommunicationPoint = 0.001 but was 0.5" in str(info.value)
    with pytest.raises(FmuRuntimeError):
        stepper.do_step(1e-3, -1e-3)
    assert "expected a finite communicationStepSize > 0 but was -0.001" in plant.messages[-1]
    plant.close()


def test_parameters_cannot_change_after_initialisation() -> None:
    plant = open_plant()
    with pytest.raises(FMICallException):
        plant.fmu.setReal(plant.references(["K[1]"]), [1.0])
    assert "fixed parameter" in plant.messages[-1]
    with pytest.raises(FMICallException):
        plant.fmu.setReal(plant.references(["q[1]"]), [1.0])
    assert "an output" in plant.messages[-1]
    plant.close()


def test_variable_communication_steps_are_accepted() -> None:
    # 1 ms x 100 vs steps of 0.3, 0.7, 2.5, 96.5 ms with the same constant input agree closely
    results = []
    for steps in ([1e-3] * 100, [3e-4, 7e-4, 2.5e-3, 96.5e-3]):
        plant = open_plant()
        stepper = plant.stepper()
        t = 0.0
        for dt in steps:
            out = list(stepper.step(t, dt, (11.0, 2.0, 0.0, 0.0, 0.0, 0.0)))
            t += dt
        results.append(out)
        plant.close()
    np.testing.assert_allclose(results[0], results[1], rtol=0, atol=1e-7)


def test_libcosimpy_runs_the_fmu_like_fmpy() -> None:
    pytest.importorskip("libcosimpy", reason="libcosimpy is not installed (test extra)")
    try:
        from libcosimpy.CosimExecution import CosimExecution
        from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
        from libcosimpy.CosimManipulator import CosimManipulator
        from libcosimpy.CosimObserver import CosimObserver
        from libcosimpy.CosimSlave import CosimLocalSlave

        log_output_level(CosimLogLevel.WARNING)
    except OSError as exc:  # the native libcosimc shipped in the wheel could not be loaded on this machine
        pytest.skip(f"libcosimpy's native library cannot be loaded: {exc}")

    path = str(fmu_plant.default_fmu_path())
    execution = CosimExecution.from_step_size(step_size=1_000_000)  # 1 ms in ns
    index = execution.add_local_slave(CosimLocalSlave(fmu_path=path, instance_name="plant"))
    observer = CosimObserver.create_last_value()
    execution.add_observer(observer)
    manipulator = CosimManipulator.create_override()
    execution.add_manipulator(manipulator)

    plant = open_plant(path)
    stepper = plant.stepper()
    output_vrs = plant.references(DEFAULT_OUTPUTS)
    input_vrs = plant.references(["tau[1]", "tau[2]", "d_link[1]", "d_link[2]", "d_motor[1]", "d_motor[2]"])
    segments = [(10.5, 2.2, 0.0, 0.1, 0.0, 0.0), (11.4, 1.7, 0.2, 0.0, -0.1, 0.0), (60.0, -60.0, 0, 0, 0, 0)]
    k = 0
    for u in segments:
        assert manipulator.slave_real_values(index, input_vrs, list(u))
        assert execution.step(200)
        for _ in range(200):
            # libcosim keeps time in integer ns and passes dt = t(k+1) - t(k) in seconds, which differs
            # from 1e-3 in the last bits; use the same communication points here
            t_now, t_next = k * 1_000_000 / 1e9, (k + 1) * 1_000_000 / 1e9
            fmpy_out = list(stepper.step(t_now, t_next - t_now, u))
            k += 1
        cosim_out = observer.last_real_values(index, output_vrs)
        assert cosim_out == fmpy_out  # same binary, same inputs, same steps: identical numbers
    plant.close()
