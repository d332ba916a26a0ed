"""Plant FMUs as the drives load them: wrong FMUs are refused with one line naming the cause, and a
"third-party" FMU with its own variable names runs once they are mapped in the scenario.

The third-party and broken FMUs are made from the built-in one by editing its modelDescription.xml
(the binary addresses variables by value reference, so renamed variables still work).
"""

from __future__ import annotations

import re
import zipfile
from pathlib import Path

import numpy as np
import pytest

from bridge.cycle.loop import run_closed_loop
from bridge.cycle.plant import FmuPlant, PlantError
from bridge.scenario import SCENARIO_DIR, VariableMap, load_scenario
from fmu_plant import default_fmu_path


def rewrite_fmu(tmp_path: Path, name: str, edit) -> Path:
    source = default_fmu_path()
    target = tmp_path / name
    with zipfile.ZipFile(source) as zin, zipfile.ZipFile(target, "w", zipfile.ZIP_DEFLATED) as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "modelDescription.xml":
                data = edit(data.decode()).encode()
            zout.writestr(item, data)
    return target


def test_model_exchange_only_fmu_is_refused(tmp_path: Path) -> None:
    fmu = rewrite_fmu(
        tmp_path,
        "me.fmu",
        lambda xml: re.sub(
            r"<CoSimulation .*?</CoSimulation>",
            '<ModelExchange modelIdentifier="FJRPlant"/>',
            xml,
            flags=re.S,
        ),
    )
    with pytest.raises(PlantError, match="expected a co-simulation FMU, found model exchange only"):
        FmuPlant(fmu, 2)


def test_other_fmi_version_is_refused(tmp_path: Path) -> None:
    fmu = rewrite_fmu(tmp_path, "fmi3.fmu", lambda xml: xml.replace('fmiVersion="2.0"', 'fmiVersion="3.0"'))
    with pytest.raises(PlantError, match=r"expected an FMI 2\.0 FMU, found FMI 3\.0"):
        FmuPlant(fmu, 2)


def test_not_a_zip_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "junk.fmu"
    path.write_bytes(b"PK but not really")
    with pytest.raises(PlantError, match="not a readable FMU"):
        FmuPlant(path, 2)


def test_missing_variable_names_the_variable_and_the_fix() -> None:
    with pytest.raises(
        PlantError,
        match=r"expected a variable 'torque\[1\]' \(role torque, needed by every run\), found "
        r"none; map it in \[plant.variables\].torque",
    ):
        FmuPlant(default_fmu_path(), 2, variables=VariableMap(torque="torque[{i}]"))


def test_wrong_causality_is_refused() -> None:
    with pytest.raises(PlantError, match=r"expected 'q\[1\]' with causality input, found output"):
        FmuPlant(default_fmu_path(), 2, variables=VariableMap(torque="q[{i}]"))


def test_unknown_parameter_is_refused() -> None:
    with pytest.raises(PlantError, match="stiffness"):
        FmuPlant(default_fmu_path(), 2, parameters={"stiffness": 3.0})


def test_third_party_fmu_with_mapped_names_reproduces_the_builtin_run(tmp_path: Path) -> None:
    renames = {
        "tau": "motor_torque_",
        "q": "link_angle_",
        "qd": "link_rate_",
        "qm": "motor_angle_",
        "qmd": "motor_rate_",
    }

    def rename(xml: str) -> str:
        for old, new in renames.items():
            xml = re.sub(rf'name="{old}\[(\d)\]"', rf'name="{new}\1"', xml)
        return xml

    fmu = rewrite_fmu(tmp_path, "third_party.fmu", rename)
    base = load_scenario(SCENARIO_DIR / "paper.toml").with_overrides(**{"timing.duration_s": 0.5})
    mapped = base.with_overrides(
        **{
            "plant.fmu": str(fmu),
            "plant.variables.torque": "motor_torque_{i}",
            "plant.variables.q": "link_angle_{i}",
            "plant.variables.qd": "link_rate_{i}",
            "plant.variables.qm": "motor_angle_{i}",
            "plant.variables.qmd": "motor_rate_{i}",
        }
    )
    builtin = run_closed_loop(base, quantize=True)
    third_party = run_closed_loop(mapped, quantize=True)
    np.testing.assert_array_equal(
        third_party.drive_record.columns_matching("q"), builtin.drive_record.columns_matching("q")
    )
