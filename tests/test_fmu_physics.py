"""Physical checks of the FMU: energy conservation, static equilibrium, torque saturation.

Energies and equilibrium torques are computed by the independent reference model of
test_fmu_accuracy.py (written from the equations, not from the C code).
"""

from __future__ import annotations

import numpy as np
import pytest
from test_fmu_accuracy import DEFAULTS, ReferencePlant

from fmu_plant.fastio import open_plant

LOSSLESS = {"B[1]": 0.0, "B[2]": 0.0, "fv[1]": 0.0, "fv[2]": 0.0, "fc[1]": 0.0, "fc[2]": 0.0}


@pytest.mark.parametrize("coupling", [1, 0])
@pytest.mark.slow
def test_energy_is_conserved_without_losses(coupling: int) -> None:
    # springs relaxed at t = 0 (qm0 = q0) and no input: the arm falls and swings for 10 s
    q0 = DEFAULTS["q0"]
    parameters = {
        **LOSSLESS,
        "coupling": coupling,
        "start_at_equilibrium": False,
        "qm0[1]": q0[0],
        "qm0[2]": q0[1],
    }
    reference = ReferencePlant(coupling=coupling, B=(0, 0), fv=(0, 0), fc=(0, 0))
    plant = open_plant(parameters=parameters)
    stepper = plant.stepper()
    energies, kinetic = [], []
    t, dt = 0.0, 1e-3
    x = np.array(list(stepper.get_outputs())[:8])
    for _ in range(10_000):
        energies.append(reference.energy(x))
        at_rest = np.concatenate([x[:2], [0, 0], x[4:6], [0, 0]])
        kinetic.append(reference.energy(x) - reference.energy(at_rest))
        x = np.array(list(stepper.step(t, dt, (0.0,) * 6))[:8])
        t += dt
    plant.close()
    energies.append(reference.energy(x))
    # relative to the energy that is exchanged (largest kinetic energy), which does not depend on
    # where the gravity potential is zero
    scale = max(kinetic)
    drift = np.max(np.abs(np.array(energies) - energies[0])) / scale
    print(f"coupling={coupling}: max kinetic {scale:.3g} J, relative energy drift {drift:.3g}")
    assert scale > 1.0  # the motion is large
    assert drift <= 1e-8


@pytest.mark.parametrize("coupling", [1, 0])
def test_start_at_equilibrium_holds_still(coupling: int) -> None:
    # the springs carry gravity; the motors are held by tau = r K (r qm - q) = r G(q0)
    reference = ReferencePlant(coupling=coupling)
    q0 = np.array(DEFAULTS["q0"])
    hold = reference.r * reference.gravity(q0)
    plant = open_plant(parameters={"coupling": coupling, "start_at_equilibrium": True})
    stepper = plant.stepper()
    initial = np.array(list(stepper.get_outputs()))
    np.testing.assert_allclose(initial[4:6], reference.equilibrium_motor_angle(q0), rtol=0, atol=1e-14)
    np.testing.assert_allclose(initial[10:12], reference.gravity(q0), rtol=1e-13)  # tau_spring = G(q0)
    max_velocity = 0.0
    max_deviation = 0.0
    t = 0.0
    for _ in range(5000):
        out = stepper.step(t, 1e-3, (hold[0], hold[1], 0.0, 0.0, 0.0, 0.0))
        t += 1e-3
        max_velocity = max(max_velocity, abs(out[2]), abs(out[3]))
        max_deviation = max(max_deviation, abs(out[0] - q0[0]), abs(out[1] - q0[1]))
    plant.close()
    assert max_velocity <= 1e-9
    assert max_deviation <= 1e-9


def test_equilibrium_with_normalised_preset() -> None:
    # the controller's "normalised with gravity" plant: D = 1, r = 0.1, K = 10 (rK = 1), J = 1, 10 cos q
    preset = {
        "coupling": 0,
        "I[1]": 0.0,
        "I[2]": 0.0,
        "m[1]": 1.0,
        "m[2]": 1.0,
        "lc[1]": 1.0,
        "lc[2]": 1.0,
        "g": 10.0,
        "K[1]": 10.0,
        "K[2]": 10.0,
        "r[1]": 0.1,
        "r[2]": 0.1,
        "J[1]": 1.0,
        "J[2]": 1.0,
    }
    reference = ReferencePlant(
        coupling=0, I=(0, 0), m=(1, 1), lc=(1, 1), g=10.0, K=(10, 10), r=(0.1, 0.1), J=(1, 1)
    )
    q0 = np.array(DEFAULTS["q0"])
    np.testing.assert_allclose(reference.inertia(q0), np.eye(2))
    plant = open_plant(parameters=preset)
    stepper = plant.stepper()
    initial = list(stepper.get_outputs())
    np.testing.assert_allclose(initial[4:6], (q0 + 10 * np.cos(q0) / 10) / 0.1, rtol=1e-14)
    hold = 0.1 * 10 * np.cos(q0)
    t = 0.0
    for _ in range(2000):
        out = stepper.step(t, 1e-3, (hold[0], hold[1], 0.0, 0.0, 0.0, 0.0))
        t += 1e-3
    assert abs(out[0] - q0[0]) <= 1e-9 and abs(out[2]) <= 1e-9
    plant.close()


def test_saturation_clamps_and_flags_exactly() -> None:
    plant = open_plant(parameters={"tau_max": 5.0})
    fmu = plant.fmu
    stepper = plant.stepper()
    tau_vrs = plant.references(["tau[1]", "tau[2]"])
    applied_vrs = plant.references(["tau_applied[1]", "tau_applied[2]"])
    saturated_vrs = plant.references(["saturated[1]", "saturated[2]"], "Boolean")
    rng = np.random.default_rng(7)
    commands = list(rng.uniform(-12, 12, size=(300, 2))) + [
        np.array(v) for v in [(5.0, -5.0), (5.0000001, -5.0000001), (-5.0, 0.0)]
    ]
    t = 0.0
    for command in commands:
        fmu.setReal(tau_vrs, list(command))
        applied = np.array(fmu.getReal(applied_vrs))
        saturated = fmu.getBoolean(saturated_vrs)
        expected_saturated = [abs(c) > 5.0 for c in command]
        assert [bool(s) for s in saturated] == expected_saturated
        np.testing.assert_array_equal(applied, np.clip(command, -5.0, 5.0))
        assert np.all(np.abs(applied) <= 5.0)
        stepper.do_step(t, 1e-3)
        t += 1e-3
        # still consistent after the step (the outputs reflect the held input)
        assert [bool(s) for s in fmu.getBoolean(saturated_vrs)] == expected_saturated
    plant.close()


def test_saturated_torque_drives_the_motor_like_the_clamped_value() -> None:
    # tau = 80 with tau_max = 50 must give the same trajectory as tau = 50
    runs = []
    for command in (80.0, 50.0):
        plant = open_plant()
        stepper = plant.stepper()
        t = 0.0
        for _ in range(100):
            out = list(stepper.step(t, 1e-3, (command, -command, 0.0, 0.0, 0.0, 0.0)))
            t += 1e-3
        runs.append(out)
        plant.close()
    assert runs[0] == runs[1]
