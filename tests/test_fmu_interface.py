"""The FMU's interface: fmpy validation, modelDescription.xml against the C declarations,
start values, the build cache and the CLI."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import pytest

import fmu_plant
from fmu_plant import build as fmu_build
from fmu_plant.errors import FmuBuildError, FmuPlantError
from fmu_plant.fastio import open_plant

SRC = Path(fmu_plant.__file__).parent / "src"
REPO = Path(fmu_plant.__file__).parent.parent

# the interface names of issue 2 (the contract), independent of config.h
CONTRACT = {
    "input": [f"{n}[{i}]" for n in ("tau", "d_link", "d_motor") for i in (1, 2)],
    "output": [
        f"{n}[{i}]"
        for n in ("q", "qd", "qm", "qmd", "tau_applied", "tau_spring", "saturated")
        for i in (1, 2)
    ],
    "parameter": [
        f"{n}[{i}]"
        for n in ("m", "l", "lc", "I", "K", "J", "B", "r", "fv", "fc", "q0", "qd0", "qm0", "qmd0")
        for i in (1, 2)
    ]
    + ["g", "fc_eps", "tau_max", "coupling", "start_at_equilibrium", "h_max"],
}


@pytest.fixture(scope="module")
def fmu_path() -> Path:
    return fmu_plant.default_fmu_path()


def xml_variables(path: Path) -> dict[str, dict]:
    with zipfile.ZipFile(path) as archive:
        root = ET.fromstring(archive.read("modelDescription.xml"))
    found = {}
    for sv in root.iter("ScalarVariable"):
        (type_element,) = list(sv)
        found[sv.get("name")] = {
            "vr": int(sv.get("valueReference")),
            "type": type_element.tag,
            "causality": sv.get("causality"),
            "start": type_element.get("start"),
        }
    return found


def test_fmpy_validation_finds_no_problems(fmu_path: Path) -> None:
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(fmu_path)) == []


def test_archive_is_complete(fmu_path: Path) -> None:
    with zipfile.ZipFile(fmu_path) as archive:
        names = set(archive.namelist())
        root = ET.fromstring(archive.read("modelDescription.xml"))
    assert {
        "modelDescription.xml",
        "binaries/linux64/FJRPlant.so",
        "sources/model.c",
        "sources/fmi2Functions.c",
        "sources/config.h",
        "sources/fmi2Functions.h",
        "sources/fmi2TypesPlatform.h",
    } <= names
    cs = root.find("CoSimulation")
    assert cs.get("modelIdentifier") == fmu_plant.MODEL_IDENTIFIER == "FJRPlant"
    for flag in ("canHandleVariableCommunicationStepSize", "canGetAndSetFMUstate", "canSerializeFMUstate"):
        assert cs.get(flag) == "true"
    listed = {f.get("name") for f in cs.iter("File")}
    assert listed and all(f"sources/{name}" in names for name in listed)


def test_sources_in_the_archive_compile_on_their_own(fmu_path: Path, tmp_path: Path) -> None:
    # what another platform would do: compile sources/ with nothing but a C compiler
    with zipfile.ZipFile(fmu_path) as archive:
        archive.extractall(tmp_path)
        root = ET.fromstring(archive.read("modelDescription.xml"))
    sources = [str(tmp_path / "sources" / f.get("name")) for f in root.iter("File")]
    done = subprocess.run(
        [
            "cc",
            "-std=c99",
            "-shared",
            "-fPIC",
            "-O1",
            "-o",
            str(tmp_path / "x.so"),
            f"-I{tmp_path / 'sources'}",
            *sources,
            "-lm",
        ],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr


def test_interface_names_match_the_contract(fmu_path: Path) -> None:
    variables = xml_variables(fmu_path)
    for causality, names in CONTRACT.items():
        for name in names:
            assert name in variables, name
            assert variables[name]["causality"] == causality, name
    assert variables["saturated[1]"]["type"] == "Boolean"
    assert variables["start_at_equilibrium"]["type"] == "Boolean"
    assert variables["tau_max"]["start"] == "50.0"


def c_declarations(tmp_path: Path) -> dict[str, tuple[int, str, str, str]]:
    """What the C compiler sees: compile a probe that prints every vr_ enum value with its row."""
    probe = tmp_path / "probe.c"
    probe.write_text(
        '#include <stdio.h>\n#include "config.h"\n'
        "#define PRINT_ROW(id, name, type, causality, variability, start, unit, description) \\\n"
        '    printf("%s|%d|%s|%s|%.17g\\n", name, (int)vr_##id, #type, #causality, (double)(start));\n'
        "int main(void) { FJR_VARIABLES(PRINT_ROW) return 0; }\n"
    )
    exe = tmp_path / "probe"
    subprocess.run(["cc", "-std=c99", f"-I{SRC}", str(probe), "-o", str(exe)], check=True)
    rows = {}
    for line in subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.splitlines():
        name, vr, type_name, causality, start = line.split("|")
        rows[name] = (int(vr), type_name, causality, start)
    return rows


def test_model_description_agrees_with_c_value_references(fmu_path: Path, tmp_path: Path) -> None:
    from_xml = xml_variables(fmu_path)
    from_c = c_declarations(tmp_path)
    assert set(from_xml) == set(from_c)
    enum_body = re.search(r"FJR_VARIABLES\(X\)(.*?)/\* clang-format on", (SRC / "config.h").read_text(), re.S)
    assert enum_body and enum_body.group(1).count("X(") == len(from_c)
    for name, (vr, type_name, causality, start) in from_c.items():
        xml = from_xml[name]
        assert (xml["vr"], xml["type"], xml["causality"]) == (vr, type_name, causality), name
        if causality != "output":
            if type_name == "Boolean":
                assert xml["start"] == ("true" if float(start) else "false"), name
            else:
                assert float(xml["start"]) == float(start), name
    assert sorted(v["vr"] for v in from_xml.values()) == list(range(len(from_xml)))


def test_fmu_reports_the_declared_start_values(fmu_path: Path) -> None:
    plant = open_plant(fmu_path, initialize=False)
    try:
        for name, info in xml_variables(fmu_path).items():
            if info["causality"] == "output":
                continue
            vr = info["vr"]
            if info["type"] == "Real":
                assert plant.fmu.getReal([vr]) == [float(info["start"])], name
            elif info["type"] == "Integer":
                assert plant.fmu.getInteger([vr]) == [int(info["start"])], name
            else:
                assert bool(plant.fmu.getBoolean([vr])[0]) == (info["start"] == "true"), name
    finally:
        plant.fmu.freeInstance()


@pytest.mark.slow
def test_build_is_cached_and_rebuilt_when_sources_change(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    sources = tmp_path / "src"
    shutil.copytree(SRC, sources)
    monkeypatch.setattr(fmu_build, "SOURCE_DIR", sources)
    first = fmu_build.build_fmu(build_dir=tmp_path / "cache")
    stamp = first.stat().st_mtime_ns
    assert fmu_build.build_fmu(build_dir=tmp_path / "cache") == first
    assert first.stat().st_mtime_ns == stamp  # reused, not rebuilt
    with (sources / "model.c").open("a") as f:
        f.write("/* changed */\n")
    second = fmu_build.build_fmu(build_dir=tmp_path / "cache")
    assert second != first and second.is_file()
    assert not list((tmp_path / "cache").glob("*/build-*"))  # no temporary folders left behind


def test_compile_error_is_one_line_with_details(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    sources = tmp_path / "src"
    shutil.copytree(SRC, sources)
    broken = (sources / "solver.c").read_text() + "\nint unused_broken(void) { return }\n"
    (sources / "solver.c").write_text(broken)
    monkeypatch.setattr(fmu_build, "SOURCE_DIR", sources)
    with pytest.raises(FmuBuildError) as info:
        fmu_build.build_fmu(build_dir=tmp_path / "cache")
    assert "\n" not in str(info.value) and "error" in str(info.value)
    assert "solver.c" in info.value.details
    assert isinstance(info.value, FmuPlantError)


def test_build_dir_follows_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("FJR_HIL_BUILD_DIR", str(tmp_path / "explicit"))
    assert fmu_build.default_build_dir() == tmp_path / "explicit"
    monkeypatch.delenv("FJR_HIL_BUILD_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert fmu_build.default_build_dir() == tmp_path / "xdg" / "fjr-hil" / "fmu"


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "fmu_plant", *args], capture_output=True, text=True, cwd=REPO, check=False
    )


def test_cli_build_prints_the_fmu_path_last(fmu_path: Path) -> None:
    done = run_cli("build")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == str(fmu_path)


def test_cli_info_lists_every_variable(fmu_path: Path) -> None:
    done = run_cli("info")
    assert done.returncode == 0, done.stderr
    for name in xml_variables(fmu_path):
        assert re.search(rf"^{re.escape(name)}\s", done.stdout, re.M), name


@pytest.mark.slow
def test_cli_simulate_writes_csv_and_png(tmp_path: Path) -> None:
    import numpy as np

    done = run_cli(
        "simulate",
        "--stop-time",
        "0.2",
        "--out",
        str(tmp_path),
        "--param",
        "coupling=0",
        "--torque",
        "tau[1]=60",
    )
    assert done.returncode == 0, done.stderr
    csv_path, png_path = (Path(line) for line in done.stdout.strip().splitlines()[-2:])
    assert png_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = np.genfromtxt(csv_path, delimiter=",", names=True)
    assert len(data) == 201 and data["time"][-1] == pytest.approx(0.2)
    assert np.all(data["tau_applied1"] == 50.0) and np.all(data["saturated1"] == 1)


def test_cli_rejects_unknown_parameter_with_one_line() -> None:
    done = run_cli("simulate", "--param", "stiffness=3")
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "unknown parameter 'stiffness'" in lines[0] and "K[1]" in lines[0]
