"""Third-party plant FMUs against the plant contract (issue 11), with FMUs built by PythonFMU.

Every FMU here is built in the test by a tool other than ours (tests/foreign_fmus.py): a chain of
the paper's normalised single-link flexible joints. The judges are independent of the code under
test: scipy's adaptive integrator for the 1-joint physics, the built-in C plant for the 2-joint
chain, fmpy's schema validation for the edited model descriptions.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import zipfile
from pathlib import Path
from xml.etree import ElementTree

import foreign_fmus as ff
import numpy as np
import pytest
from pydantic import ValidationError
from scipy.integrate import solve_ivp

from bridge.cli import main as fjr_main
from bridge.cycle.loop import run_closed_loop
from bridge.cycle.plant_check import check_fmu, check_plant
from bridge.plant_contract import (
    ANGLE,
    ANGULAR_VELOCITY,
    RATIO,
    TORQUE,
    UnitDefinition,
    contract_markdown,
    resolve_unit,
)
from bridge.results.records import load_record
from bridge.run import run_scenario
from bridge.scenario import SCENARIO_DIR, Scenario, load_scenario

ROOT = Path(__file__).resolve().parents[1]


def _child(mode: str, scenario: Scenario, out: Path) -> str:
    """tests/foreign_child.py: a foreign FMU is instantiated in a child process (see there why)."""
    spec = out.parent / f"{out.name}.scenario.json"
    spec.parent.mkdir(parents=True, exist_ok=True)
    spec.write_text(scenario.model_dump_json())
    result = subprocess.run(
        [sys.executable, str(ROOT / "tests" / "foreign_child.py"), mode, str(spec), str(out)],
        capture_output=True,
        text=True,
        check=False,
        cwd=ROOT,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    return result.stdout


def run_child(scenario: Scenario, out_dir: Path) -> tuple[int, str]:
    """``run_scenario`` in a child process: (exit code, message)."""
    outcome = json.loads(_child("run", scenario, out_dir).strip().splitlines()[-1])
    return outcome["exit_code"], outcome["message"]


def loop_child(scenario: Scenario, out: Path, quantize: bool = True):
    """``run_closed_loop(...).drive_record`` of a child process."""
    _child("loop" if quantize else "loop-exact", scenario, out)
    return load_record(out)


def scenario_for(fmu: Path, n: int, **sections: dict) -> Scenario:
    data: dict = {
        "name": f"foreign-{n}",
        "plant": {"fmu": str(fmu)},
        "drive": {"node_ids": list(range(1, n + 1))},
        "controller": {"reference": "paper_q_d_per_joint"},
        "transport": {"kind": "inprocess"},
        "timing": {"duration_s": 1.0},
        "outputs": {"plots": False, "bus_log": False},
    }
    for key, value in sections.items():
        data[key] = {**data.get(key, {}), **value}
    return Scenario.model_validate(data)


@pytest.fixture(scope="module")
def fmus(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("foreign")
    built = {}

    def make(key: str, plant: ff.ForeignPlant, units: bool = True) -> None:
        path = ff.build(plant, folder / key, f"Chain{key.title().replace('_', '')}")
        if units:
            ff.declare_units(path, ff.si_units(plant))
        built[key] = path

    make("one", ff.ForeignPlant(1))
    make("two", ff.ForeignPlant(2))
    make("three", ff.ForeignPlant(3))
    make("deg", ff.ForeignPlant(2, angle_unit="deg"))
    renamed = {role: f"joint{{i}}.{role}" for role in ff.CONTRACT_NAMES}
    renamed["start_at_equilibrium"] = "init.equilibrium"
    make("renamed", ff.ForeignPlant(2, names=renamed))
    bare = {
        role: name
        for role, name in ff.CONTRACT_NAMES.items()
        if role not in ("q0", "qd0", "qmd0", "start_at_equilibrium", "gear_ratio", "d_link", "d_motor")
    }
    make("bare", ff.ForeignPlant(1, names=bare))
    make("fails", ff.ForeignPlant(1, fail_at_s=0.2))
    make("no_units", ff.ForeignPlant(1), units=False)
    return built


# ---- the contract as data -----------------------------------------------------------------------
DEG = UnitDefinition((0, 0, 0, 0, 0, 0, 0, 1), math.pi / 180)


@pytest.mark.parametrize(
    ("quantity", "declared", "definitions", "level", "factor"),
    [
        (ANGLE, "rad", {}, "ok", 1.0),
        (ANGLE, "rad", {"rad": UnitDefinition((0, 0, 0, 0, 0, 0, 0, 1))}, "ok", 1.0),
        (ANGLE, "rad", {"rad": UnitDefinition((0,) * 8)}, "ok", 1.0),  # rad exponent left out
        (ANGLE, "deg", {"deg": DEG}, "converted", math.pi / 180),
        (ANGLE, "deg", {}, "converted", math.pi / 180),  # by its well-known name
        (ANGULAR_VELOCITY, "rpm", {}, "converted", 2 * math.pi / 60),
        (ANGLE, "m", {"m": UnitDefinition((0, 1, 0, 0, 0, 0, 0, 0))}, "error", 1.0),
        (ANGLE, "deg/s", {}, "error", 1.0),  # a rate where an angle is needed
        (ANGLE, "furlong", {}, "error", 1.0),
        (ANGLE, "", {}, "warning", 1.0),
        (TORQUE, "Nm", {}, "ok", 1.0),
        (TORQUE, "kN.m", {"kN.m": UnitDefinition((1, 2, -2, 0, 0, 0, 0, 0), 1000.0)}, "converted", 1000.0),
        (TORQUE, "N", {"N": UnitDefinition((1, 1, -2, 0, 0, 0, 0, 0))}, "error", 1.0),
        (RATIO, "", {}, "ok", 1.0),
        (RATIO, "1", {}, "ok", 1.0),
        # defined without a BaseUnit (FMI 2.0 makes it optional): a name only, resolved by it
        (TORQUE, "N.m", {"N.m": UnitDefinition(None)}, "ok", 1.0),
        (ANGULAR_VELOCITY, "rad/s", {"rad/s": UnitDefinition(None)}, "ok", 1.0),
        (ANGLE, "deg", {"deg": UnitDefinition(None)}, "converted", math.pi / 180),
        (ANGULAR_VELOCITY, "rpm", {"rpm": UnitDefinition(None)}, "converted", 2 * math.pi / 60),
        (TORQUE, "rad", {"rad": UnitDefinition(None)}, "error", 1.0),
        (ANGLE, "furlong", {"furlong": UnitDefinition(None)}, "error", 1.0),
    ],
)
def test_unit_resolution(quantity, declared, definitions, level, factor) -> None:
    resolution = resolve_unit(quantity, declared, definitions)
    assert resolution.level == level
    assert resolution.factor == pytest.approx(factor, rel=1e-15)


def test_docs_carry_the_contract_table_as_the_code_has_it() -> None:
    assert contract_markdown() in (ROOT / "docs" / "plant-contract.md").read_text()


def test_builtin_plant_fills_every_role_under_the_contract_names_in_si() -> None:
    check = check_plant(load_scenario(SCENARIO_DIR / "paper.toml"))
    assert check.ok and not check.warnings, check.table()
    assert {row.level for row in check.binding.rows} == {"ok"}


def test_builtin_two_joint_plant_with_one_node_id_is_an_error_not_half_an_arm(tmp_path: Path) -> None:
    scenario = load_scenario(SCENARIO_DIR / "paper.toml").with_overrides(
        **{"drive.node_ids": [1], "controller.reference": "paper_q_d_per_joint"}
    )
    errors = check_plant(scenario).errors
    assert any("torque input 'tau[2]' for joint 2" in e and "unpowered" in e for e in errors), errors
    outcome = run_scenario(scenario, tmp_path, show_progress=False)
    assert outcome.exit_code == 2 and "'tau[2]'" in outcome.message
    assert json.loads((tmp_path / "summary.json").read_text())["plant_check"]["ok"] is False


# ---- any number of joints -------------------------------------------------------------------------
def _one_link_rhs(tau: float, r: float):
    p, g = ff.JOINT, ff.GRAVITY
    d = p["I"] + p["m"] * p["lc"] ** 2

    def rhs(_t: float, x: np.ndarray) -> list[float]:
        q, qd, qm, qmd = x
        spring = p["K"] * (r * qm - q)
        return [
            qd,
            (spring - p["m"] * g * p["lc"] * math.cos(q) - p["fv"] * qd) / d,
            qmd,
            (tau - p["B"] * qmd - r * spring) / p["J"],
        ]

    return rhs


@pytest.mark.slow
def test_one_joint_run_equals_a_one_link_reference_integration(fmus: dict[str, Path], tmp_path: Path) -> None:
    code, message = run_child(scenario_for(fmus["one"], 1), tmp_path)
    assert code == 0, message
    record = load_record(tmp_path / "plant.csv")
    state = np.column_stack([record.column(name) for name in ("q[1]", "qd[1]", "qm[1]", "qmd[1]")])
    applied = record.column("tau_applied[1]")
    dt = 1e-3
    worst = 0.0
    for k in range(400):  # scipy's adaptive DOP853 over each step, from the recorded state, ZOH torque
        step = solve_ivp(
            _one_link_rhs(applied[k], ff.GEAR_RATIO),
            (0, dt),
            state[k],
            method="DOP853",
            rtol=1e-12,
            atol=1e-13,
        )
        worst = max(worst, float(np.max(np.abs(step.y[:, -1] - state[k + 1]))))
    # RK4 with 10 sub-steps inside the FMU against an adaptive 8th-order method: ~1e-10 per step.
    assert worst < 1e-8, worst
    # The start came from the reference (plant.initial_on_reference), at spring equilibrium.
    assert state[0][0] == pytest.approx(0.3, abs=1e-12)  # q1d(0) = 0.3 cos 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["plant_check"]["ok"] and summary["plant_check"]["n_joint"] == 1


@pytest.mark.slow
def test_three_joints_end_to_end_over_zenoh_equal_the_in_process_loop(
    fmus: dict[str, Path], tmp_path: Path
) -> None:
    base = scenario_for(fmus["three"], 3, timing={"duration_s": 0.3}, outputs={"plots": True})
    code, message = run_child(base, tmp_path / "inprocess")
    assert code == 0, message
    code, message = run_child(base.with_overrides(**{"transport.kind": "zenoh"}), tmp_path / "zenoh")
    assert code == 0, message
    assert (tmp_path / "zenoh" / "plant.csv").read_bytes().splitlines()[0] == (
        tmp_path / "inprocess" / "plant.csv"
    ).read_bytes().splitlines()[0]
    a, b = load_record(tmp_path / "inprocess" / "plant.csv"), load_record(tmp_path / "zenoh" / "plant.csv")
    for i in (1, 2, 3):
        np.testing.assert_array_equal(a.column(f"q[{i}]"), b.column(f"q[{i}]"))
    summary = json.loads((tmp_path / "zenoh" / "summary.json").read_text())
    assert len(summary["tracking"]["rms_error_0_5s_rad"]) == 3
    assert (tmp_path / "inprocess" / "tracking.png").is_file()


@pytest.mark.slow
def test_two_joint_foreign_chain_tracks_as_the_builtin_plant_does(
    fmus: dict[str, Path], tmp_path: Path
) -> None:
    # The same physics (the paper's decoupled joints, no Coulomb term) in C (DOPRI5, rtol 1e-10) and in
    # the PythonFMU chain (RK4): without the wire's rounding the two loops agree to integration error.
    builtin = load_scenario(SCENARIO_DIR / "paper.toml").with_overrides(
        **{"timing.duration_s": 1.0, "disturbance.signal": "zero"}
    )
    foreign = builtin.with_overrides(
        **{"plant.fmu": str(fmus["two"]), "plant.preset": None, "plant.parameters": {}}
    )
    a = run_closed_loop(builtin, quantize=False).drive_record
    b = loop_child(foreign, tmp_path / "foreign.csv", quantize=False)
    for name in ("q[1]", "q[2]", "qm[1]", "qm[2]"):
        np.testing.assert_allclose(b.column(name), a.column(name), atol=1e-7, rtol=0)


# ---- names, units ---------------------------------------------------------------------------------
@pytest.mark.slow
def test_renamed_variables_run_once_mapped_and_equal_the_contract_names(
    fmus: dict[str, Path], tmp_path: Path
) -> None:
    mapping = {role: f"joint{{i}}.{role}" for role in ff.CONTRACT_NAMES}
    mapping["start_at_equilibrium"] = "init.equilibrium"
    unmapped = scenario_for(fmus["renamed"], 2)
    errors = check_plant(unmapped).errors
    assert any("'tau[1]'" in e and "[plant.variables].torque" in e for e in errors), errors
    mapped = scenario_for(fmus["renamed"], 2, plant={"variables": mapping})
    assert check_plant(mapped).ok
    a = loop_child(mapped, tmp_path / "mapped.csv")
    b = loop_child(scenario_for(fmus["two"], 2), tmp_path / "contract.csv")
    for name in ("q[1]", "q[2]", "qmd[2]"):
        np.testing.assert_array_equal(a.column(name), b.column(name))


@pytest.mark.slow
def test_degrees_are_converted_and_track_as_the_radian_fmu(fmus: dict[str, Path], tmp_path: Path) -> None:
    rad, deg = scenario_for(fmus["two"], 2), scenario_for(fmus["deg"], 2)
    check = check_plant(deg)
    assert check.ok, check.errors
    converted = check.binding.conversions()
    assert any(c.startswith("q[1] (q): converted deg -> rad") for c in converted), converted
    assert any(c.startswith("qd0[2] (qd0): converted deg/s -> rad/s") for c in converted), converted
    a = loop_child(rad, tmp_path / "rad.csv", quantize=False)
    b = loop_child(deg, tmp_path / "deg.csv", quantize=False)
    for name in ("q[1]", "q[2]", "qd[1]", "qm[2]"):
        np.testing.assert_allclose(b.column(name), a.column(name), atol=1e-9, rtol=0)
    code, message = run_child(deg, tmp_path / "run")
    assert code == 0, message
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert any("deg -> rad" in c for c in summary["plant_check"]["conversions"])


def test_a_unit_of_another_quantity_is_rejected(fmus: dict[str, Path], tmp_path: Path) -> None:
    fmu = tmp_path / "metres.fmu"
    fmu.write_bytes(fmus["no_units"].read_bytes())
    ff.declare_units(fmu, {"q[1]": "m"})
    errors = check_plant(scenario_for(fmu, 1)).errors
    assert errors == [f"{fmu.name}: 'q[1]' (role q) declares unit 'm' (base m), which is not an angle (rad)"]
    assert fjr_main(["fmu", "check", str(fmu)]) == 2


def test_no_declared_unit_is_a_warning_in_the_table(fmus: dict[str, Path], capsys) -> None:
    check = check_fmu(fmus["no_units"])
    assert check.ok
    assert any("'q[1]' (role q) declares no unit: taken as rad" in w for w in check.warnings)
    assert fjr_main(["fmu", "check", str(fmus["no_units"])]) == 0
    assert "warning: declares no unit: taken as rad" in capsys.readouterr().out


# ---- units defined without a BaseUnit (issue 21 §2) -----------------------------------------------
@pytest.fixture(scope="module")
def bare_units(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """FMUs whose PythonFMU model declares its units, each a ``<Unit name=...>`` with no BaseUnit."""
    folder = tmp_path_factory.mktemp("bare_units")
    plants = {
        "rad": ff.ForeignPlant(2, units=ff.role_units("rad")),
        "deg": ff.ForeignPlant(2, angle_unit="deg", units=ff.role_units("deg")),
        "furlong": ff.ForeignPlant(1, units={**ff.role_units("rad"), "q": "furlong"}),
    }
    return {key: ff.build(plant, folder / key, f"Bare{key.title()}") for key, plant in plants.items()}


def _built_units(fmu: Path) -> tuple[dict[str, bool], dict[str, str]]:
    """The built modelDescription.xml's units (name -> has a BaseUnit) and variables' units."""
    with zipfile.ZipFile(fmu) as archive:
        root = ElementTree.fromstring(archive.read("modelDescription.xml"))
    defined = {unit.get("name", ""): unit.find("BaseUnit") is not None for unit in root.iter("Unit")}
    declared = {
        variable.get("name", ""): real.get("unit", "")
        for variable in root.iter("ScalarVariable")
        if (real := variable.find("Real")) is not None and real.get("unit")
    }
    return defined, declared


@pytest.mark.slow
def test_si_units_defined_without_a_base_unit_run_as_si(
    bare_units: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    fmu = bare_units["rad"]
    defined, declared = _built_units(fmu)
    assert defined == {"N.m": False, "rad": False, "rad/s": False}, defined
    assert (declared["tau[1]"], declared["q[2]"], declared["qmd[1]"]) == ("N.m", "rad", "rad/s")
    check = check_fmu(fmu)
    assert check.ok and not check.warnings, check.table()
    assert {row.level for row in check.binding.rows} == {"ok", "absent"}  # absent: tau_applied
    assert fjr_main(["fmu", "check", str(fmu)]) == 0
    assert "error" not in capsys.readouterr().out
    code, message = run_child(scenario_for(fmu, 2, timing={"duration_s": 0.2}), tmp_path)
    assert code == 0, message
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["plant_check"]["ok"] and not summary["plant_check"]["conversions"]


@pytest.mark.slow
def test_degrees_defined_without_a_base_unit_are_converted_by_name(
    bare_units: dict[str, Path], tmp_path: Path
) -> None:
    defined, declared = _built_units(bare_units["deg"])
    assert defined == {"N.m": False, "deg": False, "deg/s": False}, defined
    assert (declared["q[1]"], declared["qd0[2]"]) == ("deg", "deg/s")
    rad, deg = (scenario_for(bare_units[key], 2, timing={"duration_s": 0.3}) for key in ("rad", "deg"))
    check = check_plant(deg)
    assert check.ok, check.errors
    converted = check.binding.conversions()
    assert (
        "q[1] (q): converted deg -> rad (x 0.0174532925; by its name: the FMU defines it without a "
        "BaseUnit)" in converted
    ), converted
    assert any(c.startswith("qd0[2] (qd0): converted deg/s -> rad/s") for c in converted), converted
    for key, scenario in (("rad", rad), ("deg", deg)):
        code, message = run_child(scenario, tmp_path / key)
        assert code == 0, message
    summary = json.loads((tmp_path / "deg" / "summary.json").read_text())
    assert any("deg -> rad" in c for c in summary["plant_check"]["conversions"])
    a, b = (load_record(tmp_path / key / "plant.csv") for key in ("rad", "deg"))
    assert a.column("q[1]")[0] == pytest.approx(0.3, abs=1e-12)  # q0 set from the reference, in rad
    for name in ("q[1]", "q[2]"):
        np.testing.assert_allclose(b.column(name), a.column(name), atol=1e-9, rtol=0)


@pytest.mark.slow
def test_an_unknown_unit_without_a_base_unit_is_one_line_naming_variable_and_unit(
    bare_units: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    fmu = bare_units["furlong"]
    defined, declared = _built_units(fmu)
    assert defined["furlong"] is False and declared["q[1]"] == "furlong"
    expected = (
        f"{fmu.name}: 'q[1]' (role q) declares unit 'furlong', which is not rad and which its "
        "UnitDefinitions define without a BaseUnit"
    )
    assert check_fmu(fmu).errors == [expected]
    assert fjr_main(["fmu", "check", str(fmu)]) == 2
    out = capsys.readouterr().out
    assert [line for line in out.splitlines() if line.startswith("error:")] == [f"error: {expected}"], out
    # fjr run in a child: were the check to pass, the PythonFMU would load (one per process).
    scenario = tmp_path / "furlong.toml"
    scenario.write_text(
        f'name = "furlong"\n[plant]\nfmu = {json.dumps(str(fmu))}\n[drive]\nnode_ids = [1]\n'
        '[controller]\nreference = "paper_q_d_per_joint"\n[transport]\nkind = "inprocess"\n'
        "[timing]\nduration_s = 0.1\n[outputs]\nplots = false\nbus_log = false\n"
    )
    result = subprocess.run(
        [sys.executable, "-m", "bridge.cli", "run", str(scenario), "--out", str(tmp_path / "run")],
        capture_output=True,
        text=True,
        check=False,
        cwd=ROOT,
        timeout=120,
    )
    assert result.returncode == 2, result.stderr
    assert result.stderr.splitlines() == [f"fjr run: plant check: {expected} (exit 2)"], result.stderr


# ---- no silent fallbacks --------------------------------------------------------------------------
def test_options_the_fmu_cannot_honour_are_each_one_line_naming_option_and_variable(
    fmus: dict[str, Path],
) -> None:
    bare = fmus["bare"]
    errors = check_plant(scenario_for(bare, 1)).errors
    expected = {
        "q0[1]": "plant.initial_on_reference",
        "qd0[1]": "plant.initial_on_reference",
        "start_at_equilibrium": "plant.initial_on_reference",
        "r[1]": "drive.gear_ratio",
    }
    for variable, option in expected.items():
        lines = [e for e in errors if f"'{variable}'" in e]
        assert len(lines) == 1 and option in lines[0] and "\n" not in lines[0], (variable, errors)
    # stated instead: the run needs nothing more from the FMU
    stated = scenario_for(bare, 1, plant={"initial_on_reference": False}, drive={"gear_ratio": [0.1]})
    assert check_plant(stated).ok
    disturbed = scenario_for(
        bare,
        1,
        plant={"initial_on_reference": False},
        drive={"gear_ratio": [0.1]},
        disturbance={"signal": "paper_disturbance", "link_inertia": [1.0], "motor_inertia": [1.0]},
    )
    errors = check_plant(disturbed).errors
    assert [e for e in errors if "'d_link[1]'" in e and "disturbance.signal" in e], errors
    assert [e for e in errors if "'d_motor[1]'" in e and "disturbance.signal" in e], errors


def test_disturbance_inertias_are_never_guessed_for_a_foreign_fmu(fmus: dict[str, Path]) -> None:
    errors = check_plant(scenario_for(fmus["one"], 1, disturbance={"signal": "paper_disturbance"})).errors
    assert [e for e in errors if e.startswith("disturbance.link_inertia:") and "'I[1]'" in e], errors
    assert check_plant(
        scenario_for(
            fmus["one"],
            1,
            disturbance={"signal": "paper_disturbance", "link_inertia": [1.0], "motor_inertia": [1.0]},
        )
    ).ok


def test_a_disturbance_is_logged_as_applied_only_when_applied(fmus: dict[str, Path], tmp_path: Path) -> None:
    scenario = scenario_for(
        fmus["one"],
        1,
        timing={"duration_s": 0.05},
        disturbance={"signal": "paper_disturbance", "link_inertia": [2.0], "motor_inertia": [1.0]},
    )
    record = loop_child(scenario, tmp_path / "disturbed.csv")
    t = record.column("t")
    np.testing.assert_allclose(record.column("d_link[1]"), 2.0 * 0.5 * np.sin(2 * t), rtol=1e-12, atol=1e-15)


# ---- joint counts of the scenario and the signals -------------------------------------------------
def test_one_node_id_is_enough_to_make_a_one_joint_scenario(fmus: dict[str, Path]) -> None:
    scenario = scenario_for(fmus["one"], 1)
    assert scenario.controller.n_joint == 1
    paper_reference = scenario.with_overrides(**{"controller.reference": "paper_q_d"})
    errors = check_plant(paper_reference).errors
    assert any(e.startswith("controller.reference:") and "paper_q_d_per_joint" in e for e in errors), errors
    with pytest.raises(ValidationError, match="found 2 != 1"):
        Scenario.model_validate({"name": "x", "drive": {"node_ids": [1]}, "controller": {"n_joint": 2}})


# ---- the FMU's own log ----------------------------------------------------------------------------
@pytest.mark.slow
def test_an_fmu_raising_in_do_step_shows_its_message_exit_4_files_flushed(
    fmus: dict[str, Path], tmp_path: Path
) -> None:
    code, message = run_child(scenario_for(fmus["fails"], 1), tmp_path)
    assert code == 4
    assert "joint 1 left its travel at t=0.200 s" in message, message
    assert "\n" not in message
    rows = load_record(tmp_path / "plant.csv")
    # Rows are written before their step: cycles 0..200 are on disk, the step from 200 failed.
    assert rows.column("k").tolist() == list(range(201))
    drive = json.loads((tmp_path / "drive.json").read_text())
    assert any("left its travel" in m for m in drive["fmu_messages"])
