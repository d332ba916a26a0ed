"""The compiled controller step (controller/_native.c) against the Python path, bit for bit.

Both paths run the same closed loop (the independent plant of test_controller_loop, integrated
here), fed the same measurements; every command, every logged value and every diagnostic must be
the same float, for each variant the kernel covers. The judge is the Python path, which the other
controller tests check against the paper's equations and independent solutions.
"""

from __future__ import annotations

import copy
import math
import shutil

import numpy as np
import pytest

from controller import ControllerError, ControllerInputError, ControllerParams, Measurement, make_controller
from tests.test_controller_loop import TORQUE_LIMIT, initial_state, plant_rhs, rk4

native = pytest.importorskip("controller._native", reason="compiled controller step not built")


def test_the_kernel_is_built_where_a_compiler_is() -> None:
    # A silent fallback would hide a broken build: where cc exists the install must have built it.
    if shutil.which("cc") is None:
        pytest.skip("no C compiler here")
    assert make_controller().implementation == "native"


def _loop(params: ControllerParams, use_native: bool, steps: int, tau_applied: bool, dt_of) -> dict:
    controller = make_controller(params, native=use_native)
    assert controller.implementation == ("native" if use_native else "python")
    n = params.n_joint
    x = initial_state()
    out: dict[str, list] = {"u": [], "log": [], "diag": []}
    applied = None
    for k in range(steps):
        dt = dt_of(k)
        t = k * 1e-3
        qs = [x[i % 2] + 0.01 * i for i in range(n)]  # n joints from the 2-joint plant
        m = Measurement(
            q=qs,
            qd=[x[2 + i % 2] for i in range(n)],
            qm=[x[4 + i % 2] for i in range(n)],
            qmd=[x[6 + i % 2] for i in range(n)],
            tau_applied=applied if tau_applied else None,
        )
        u = controller.step_values(t, m, dt)
        out["u"].append(list(u))
        out["log"].append(controller.log_values())
        if k % 97 == 0:
            out["diag"].append(controller.diagnostics.as_dict())
        applied = [min(max(value, -TORQUE_LIMIT), TORQUE_LIMIT) for value in u]
        x = rk4(plant_rhs, t, x, applied[:2] if n >= 2 else applied * 2, dt)
    return out


VARIANTS = {
    "paper default": {},
    "printed step 4": {"step4": "printed"},
    "fix_b": {"step4": "fix_b"},
    "printed basis": {"bss": {"basis": "paper"}},
    "measured argument, no clip": {"regressor_argument": {"source": "measured", "clip": False}},
    "no adaptation": {"adaptation": {"enabled": False}},
    "q = 1, degree 9": {"bss": {"q_par": 1.0, "n_deg": 7, "p_shift": 2}},
    "tight torque limit": {"torque_limit_nm": 5.0},
}


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_compiled_step_equals_python_bit_for_bit(name: str) -> None:
    params = ControllerParams(**VARIANTS[name])
    runs = [_loop(params, flag, 1500, tau_applied=False, dt_of=lambda k: 1e-3) for flag in (True, False)]
    compiled, python = runs
    assert compiled["u"] == python["u"]  # lists of floats: == is bitwise here (no NaN by construction)
    assert compiled["log"] == python["log"]
    for a, b in zip(compiled["diag"], python["diag"], strict=True):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert max(abs(u) for row in compiled["u"] for u in row) > 0.1  # the loop did something


@pytest.mark.parametrize("n_joint", [1, 3])
def test_compiled_step_equals_python_for_other_joint_counts(n_joint: int) -> None:
    params = ControllerParams(n_joint=n_joint, reference="paper_d_link")
    compiled, python = (
        _loop(params, flag, 800, tau_applied=False, dt_of=lambda k: 1e-3) for flag in (True, False)
    )
    assert compiled["u"] == python["u"] and compiled["log"] == python["log"]


def test_applied_torque_and_changing_intervals_equal_python() -> None:
    # tau_applied feeds the auxiliary system; a new dt makes both paths rebuild the transition.
    def dt_of(k: int) -> float:
        return 1e-3 if k < 300 else (2e-3 if k < 600 else 5e-4)

    params = ControllerParams(torque_limit_nm=8.0)
    compiled, python = (_loop(params, flag, 900, tau_applied=True, dt_of=dt_of) for flag in (True, False))
    assert compiled["u"] == python["u"] and compiled["log"] == python["log"]


def test_reset_and_copies_are_independent() -> None:
    m = Measurement(q=[0.3, 0.6], qd=[0.0, 0.1], qm=[3.0, 6.0], qmd=[0.0, 0.0])
    controller = make_controller(native=True)
    first = [controller.step_values(k * 1e-3, m, 1e-3) for k in range(50)]
    twin = copy.deepcopy(controller)
    assert twin.step_values(0.05, m, 1e-3) == controller.step_values(0.05, m, 1e-3)
    controller.step_values(0.051, m, 1e-3)  # only the original moves on
    assert twin.diagnostics.t == 0.05 and controller.diagnostics.t == 0.051
    controller.reset()
    assert [controller.step_values(k * 1e-3, m, 1e-3) for k in range(50)] == first


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("q", [0.1, math.nan], "measurement.q must be finite"),
        ("qd", [0.1], "measurement.qd must have shape (2,)"),
        ("qmd", ["a", 0.0], "measurement.qmd must be a sequence of 2 numbers"),
    ],
)
def test_bad_measurements_get_the_python_messages(field: str, value: object, message: str) -> None:
    good = {"q": [0.3, 0.6], "qd": [0.0, 0.0], "qm": [3.0, 6.0], "qmd": [0.0, 0.0]}
    for flag in (True, False):
        controller = make_controller(native=flag)
        controller.step_values(0.0, Measurement(**good), 1e-3)
        with pytest.raises(ControllerInputError, match=message.replace("(", r"\(").replace(")", r"\)")):
            controller.step_values(1e-3, Measurement(**{**good, field: value}), 1e-3)
        # nothing changed: the next good step equals a controller that never saw the bad one
        reference = make_controller(native=flag)
        reference.step_values(0.0, Measurement(**good), 1e-3)
        assert controller.step_values(1e-3, Measurement(**good), 1e-3) == reference.step_values(
            1e-3, Measurement(**good), 1e-3
        )


def test_configurations_it_does_not_cover_run_python_or_refuse_when_required() -> None:
    assert make_controller(ControllerParams(approximator="fuzzy")).implementation == "python"
    with pytest.raises(ControllerError, match="covers the BSS approximator only"):
        make_controller(ControllerParams(approximator="fuzzy"), native=True)
    scaled = ControllerParams(
        input_gain_scaling="nominal", nominal_link_input_gain=[1.0, 2.0], nominal_motor_inertia=[1.0, 1.0]
    )
    with pytest.raises(ControllerError, match="input_gain_scaling = 'none' only"):
        make_controller(scaled, native=True)


def test_fjr_native_0_turns_it_off(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FJR_NATIVE", "0")
    assert make_controller().implementation == "python"
    with pytest.raises(ControllerError, match="FJR_NATIVE=0"):
        make_controller(native=True)


def test_the_quick_measurement_is_an_ordinary_frozen_measurement() -> None:
    import dataclasses

    quick = Measurement.of([0.1, 0.2], [0.0, 0.1], [1.0, 2.0], [0.0, 0.0])
    assert quick == Measurement([0.1, 0.2], [0.0, 0.1], [1.0, 2.0], [0.0, 0.0])
    assert quick.tau_applied is None
    with pytest.raises(dataclasses.FrozenInstanceError):
        quick.q = [0.0, 0.0]  # type: ignore[misc]


def test_the_compiled_harmonic_sums_equal_the_python_loop_bit_for_bit() -> None:
    # controller/_native.c's HarmonicPlan against HarmonicSignal.scaled_values_python, on seeded
    # signals (empty joints included), times, factors and scales; and through a copy and a pickle.
    import pickle
    import random

    from controller.signals import Harmonic, HarmonicSignal, get_disturbance

    if get_disturbance("paper_disturbance").link._compiled is None:
        pytest.skip("the compiled controller is not built in this installation (the Python loop runs)")
    rng = random.Random(13)
    signals = [get_disturbance("paper_disturbance").link, get_disturbance("paper_disturbance").motor]
    for _ in range(40):
        joints = [
            [
                Harmonic(rng.uniform(-2, 2), rng.uniform(0, 40), rng.uniform(-4, 4))
                for _ in range(rng.randrange(5))
            ]
            for _ in range(rng.randrange(1, 7))
        ]
        signals.append(HarmonicSignal(joints))
    for signal in signals:
        for twin in (signal, copy.deepcopy(signal), pickle.loads(pickle.dumps(signal))):
            for _ in range(300):
                t = rng.uniform(-100.0, 1e4)
                factors = [rng.choice([rng.uniform(-5, 5), 1, 0.0]) for _ in range(signal.n_joint)]
                scale = rng.choice([1.0, -0.5, 3.0])
                compiled, python = (
                    twin.scaled_values(t, factors, scale),
                    signal.scaled_values_python(t, factors, scale),
                )
                assert [(v, math.copysign(1.0, v)) for v in compiled] == [
                    (v, math.copysign(1.0, v)) for v in python
                ]
