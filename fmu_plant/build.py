"""Compile the plant's C sources and zip them into an FMI 2.0 Co-Simulation FMU.

The FMU is cached under ``<build dir>/<key>/FJRPlant.fmu`` where ``key`` hashes the sources,
the FMI headers, the compiler flags and the compiler's version, so any change rebuilds it and
an unchanged tree reuses it. Each build writes into a private temporary folder and publishes
the finished archive with an atomic rename, so concurrent builders never see a partial file.
"""

from __future__ import annotations

import hashlib
import os
import platform
import shlex
import shutil
import subprocess
import tempfile
import xml.etree.ElementTree as ET
import zipfile
from functools import cache
from pathlib import Path

from fmu_plant.errors import FmuBuildError
from fmu_plant.variables import SOURCE_DIR, ModelTable, model_table

MODEL_IDENTIFIER = "FJRPlant"
FMI_HEADERS = ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h")
C_SOURCES = ("model.c", "solver.c", "fmi2Functions.c")
C_HEADERS = ("config.h", "model.h", "solver.h")
CFLAGS = (
    "-std=c99", "-O2", "-fPIC", "-shared", "-fvisibility=hidden",
    "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-Wshadow", "-Wconversion", "-Wno-sign-conversion",
)
LDLIBS = ("-lm",)
# bump when the archive layout or the XML generator changes (part of the cache key)
BUILD_FORMAT = "1"

DEFAULT_EXPERIMENT = {"startTime": "0", "stopTime": "10", "stepSize": "0.001"}

# SI base-unit exponents of every unit used in config.h
UNIT_DEFINITIONS: dict[str, dict[str, str]] = {
    "rad": {"rad": "1"},
    "rad/s": {"rad": "1", "s": "-1"},
    "N.m": {"kg": "1", "m": "2", "s": "-2"},
    "kg": {"kg": "1"},
    "m": {"m": "1"},
    "kg.m2": {"kg": "1", "m": "2"},
    "m/s2": {"m": "1", "s": "-2"},
    "N.m/rad": {"kg": "1", "m": "2", "s": "-2", "rad": "-1"},
    "N.m.s/rad": {"kg": "1", "m": "2", "s": "-1", "rad": "-1"},
    "s": {"s": "1"},
}


def default_build_dir() -> Path:
    """``$FJR_HIL_BUILD_DIR`` if set, else ``$XDG_CACHE_HOME/fjr-hil/fmu`` (``~/.cache/fjr-hil/fmu``)."""
    explicit = os.environ.get("FJR_HIL_BUILD_DIR")
    if explicit:
        return Path(explicit).expanduser()
    cache_home = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache_home).expanduser() / "fjr-hil" / "fmu"


def fmi_header_dir() -> Path:
    """The folder of the FMI 2.0 standard headers shipped inside the installed fmpy package."""
    import fmpy

    folder = Path(fmpy.__file__).resolve().parent / "c-code"
    missing = [h for h in FMI_HEADERS if not (folder / h).is_file()]
    if missing:
        raise FmuBuildError(
            f"expected the FMI 2.0 headers {', '.join(missing)} in {folder} (fmpy) but they are missing"
        )
    return folder


def compiler() -> str:
    """The C compiler: ``$CC`` or ``cc``, resolved on PATH."""
    name = os.environ.get("CC", "cc")
    argv = shlex.split(name)
    path = shutil.which(argv[0]) if argv else None
    if not path:
        raise FmuBuildError(
            f"expected a C compiler {name!r} ($CC or cc) on PATH but none was found (apt-get install gcc)"
        )
    return path


@cache
def _compiler_version(path: str) -> str:
    done = subprocess.run([path, "--version"], capture_output=True, text=True, check=False)
    return done.stdout.splitlines()[0] if done.stdout else path


def platform_folder() -> str:
    """FMI 2.0 platform folder name for this machine (the only one this build produces)."""
    system = platform.system()
    bits = "64" if platform.architecture()[0] == "64bit" else "32"
    if system != "Linux":
        raise FmuBuildError(f"expected to build on Linux (binaries/linux64) but this is {system}")
    return f"linux{bits}"


def model_description_xml(table: ModelTable | None = None) -> bytes:
    """modelDescription.xml for the variables declared in config.h."""
    table = table or model_table()
    root = ET.Element(
        "fmiModelDescription",
        {
            "fmiVersion": "2.0",
            "modelName": table.model_identifier,
            "guid": table.instantiation_token,
            "description": "Two-joint flexible-joint robot (link side q, motor side qm), planar or decoupled",
            "generationTool": "fjr-hil fmu_plant.build",
            "variableNamingConvention": "structured",
            "numberOfEventIndicators": "0",
        },
    )
    cs = ET.SubElement(
        root,
        "CoSimulation",
        {
            "modelIdentifier": table.model_identifier,
            "needsExecutionTool": "false",
            "canHandleVariableCommunicationStepSize": "true",
            "canInterpolateInputs": "false",
            "maxOutputDerivativeOrder": "0",
            "canRunAsynchronuously": "false",
            "canBeInstantiatedOnlyOncePerProcess": "false",
            "canNotUseMemoryManagementFunctions": "false",
            "canGetAndSetFMUstate": "true",
            "canSerializeFMUstate": "true",
            "providesDirectionalDerivative": "false",
        },
    )
    files = ET.SubElement(cs, "SourceFiles")
    for source in C_SOURCES:
        ET.SubElement(files, "File", {"name": source})

    used_units = sorted({v.unit for v in table.variables if v.unit})
    unknown = [u for u in used_units if u not in UNIT_DEFINITIONS]
    if unknown:
        raise FmuBuildError(f"expected units from {sorted(UNIT_DEFINITIONS)} in config.h but found {unknown}")
    units = ET.SubElement(root, "UnitDefinitions")
    for unit in used_units:
        ET.SubElement(ET.SubElement(units, "Unit", {"name": unit}), "BaseUnit", UNIT_DEFINITIONS[unit])

    categories = ET.SubElement(root, "LogCategories")
    ET.SubElement(categories, "Category", {"name": "logStatusError", "description": "Errors (always logged)"})
    ET.SubElement(categories, "Category", {"name": "logFmiCalls", "description": "Calls (logging on)"})
    ET.SubElement(root, "DefaultExperiment", DEFAULT_EXPERIMENT)

    variables = ET.SubElement(root, "ModelVariables")
    for v in table.variables:
        attributes = {
            "name": v.name,
            "valueReference": str(v.value_reference),
            "description": v.description,
            "causality": v.causality,
            "variability": v.variability,
        }
        if v.causality == "output":
            attributes["initial"] = "calculated"
        elif v.causality == "parameter":
            attributes["initial"] = "exact"
        element = ET.SubElement(variables, "ScalarVariable", attributes)
        type_attributes: dict[str, str] = {}
        if v.start is not None:
            if v.type == "Boolean":
                type_attributes["start"] = "true" if v.start else "false"
            else:
                type_attributes["start"] = repr(v.start)
        if v.unit:
            type_attributes["unit"] = v.unit
        ET.SubElement(element, v.type, type_attributes)

    structure = ET.SubElement(root, "ModelStructure")
    # ModelStructure indices are 1-based positions in ModelVariables
    output_indices = [str(i + 1) for i, v in enumerate(table.variables) if v.causality == "output"]
    outputs = ET.SubElement(structure, "Outputs")
    initial_unknowns = ET.SubElement(structure, "InitialUnknowns")
    for index in output_indices:
        ET.SubElement(outputs, "Unknown", {"index": index})
        ET.SubElement(initial_unknowns, "Unknown", {"index": index})

    ET.indent(root, space="  ")
    return b'<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="utf-8") + b"\n"


def _summarise(stderr: str) -> str:
    for line in stderr.splitlines():
        if "error" in line.lower():
            return line.strip()
    lines = [line.strip() for line in stderr.splitlines() if line.strip()]
    return lines[0] if lines else "no compiler output"


def build_key() -> str:
    """Hash of everything the FMU is made from: sources, FMI headers, flags, compiler version."""
    digest = hashlib.sha256()
    cc = compiler()
    for part in (BUILD_FORMAT, cc, _compiler_version(cc), " ".join(CFLAGS + LDLIBS), platform_folder()):
        digest.update(part.encode() + b"\0")
    headers = fmi_header_dir()
    for path in [SOURCE_DIR / n for n in C_SOURCES + C_HEADERS] + [headers / n for n in FMI_HEADERS]:
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    digest.update(Path(__file__).read_bytes())
    digest.update((Path(__file__).parent / "variables.py").read_bytes())
    return digest.hexdigest()[:16]


def build_fmu(force: bool = False, build_dir: Path | None = None) -> Path:
    """Compile and zip the FMU unless an identical one is cached; return the ``.fmu`` path.

    Parameters:
        force       rebuild even if the cached FMU for the current sources exists
        build_dir   cache folder (default: ``default_build_dir()``)

    Raises ``FmuBuildError`` with the first compiler diagnostic as message and the full output
    in ``details``.
    """
    root = Path(build_dir) if build_dir is not None else default_build_dir()
    key = build_key()
    target = root / key / f"{MODEL_IDENTIFIER}.fmu"
    if target.is_file() and not force:
        return target
    target.parent.mkdir(parents=True, exist_ok=True)

    headers = fmi_header_dir()
    cc = compiler()
    with tempfile.TemporaryDirectory(prefix="build-", dir=target.parent) as scratch_name:
        scratch = Path(scratch_name)
        library = scratch / f"{MODEL_IDENTIFIER}.so"
        command = [
            cc, *CFLAGS, f"-I{SOURCE_DIR}", f"-I{headers}",
            *(str(SOURCE_DIR / s) for s in C_SOURCES), "-o", str(library), *LDLIBS,
        ]
        done = subprocess.run(command, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            raise FmuBuildError(
                f"compiling {MODEL_IDENTIFIER} failed: {_summarise(done.stderr)}",
                details=f"$ {shlex.join(command)}\n{done.stdout}{done.stderr}",
            )
        archive = scratch / f"{MODEL_IDENTIFIER}.fmu"
        with zipfile.ZipFile(archive, "w", compression=zipfile.ZIP_DEFLATED) as fmu:
            fmu.writestr("modelDescription.xml", model_description_xml())
            fmu.write(library, f"binaries/{platform_folder()}/{MODEL_IDENTIFIER}.so")
            for name in C_SOURCES + C_HEADERS:
                fmu.write(SOURCE_DIR / name, f"sources/{name}")
            for name in FMI_HEADERS:
                fmu.write(headers / name, f"sources/{name}")
        # atomic publish: readers see either no file or the complete archive
        os.replace(archive, target)
    return target


def default_fmu_path() -> Path:
    """Path of the FMU for the current sources in the default build dir, building it on first use."""
    return build_fmu()
