"""The FMU's variables, read from the one table in ``src/config.h``.

``config.h`` holds one ``X(id, "name", type, causality, variability, start, "unit", "description")``
row per variable; the C enum of value references is generated from the same rows (a value
reference is the row's ordinal), and this module reads them to write ``modelDescription.xml``,
to list variables (``fjr fmu info``) and to check names given on the command line.
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass
from functools import cache
from pathlib import Path

from fmu_plant.errors import FmuPlantError

SOURCE_DIR = Path(__file__).resolve().parent / "src"
CONFIG_HEADER = SOURCE_DIR / "config.h"

_ROW = re.compile(r"^\s*X\((?P<fields>.*)\)\s*\\?\s*$")
_DEFINE = re.compile(r'^#define\s+(?P<key>MODEL_IDENTIFIER_STRING|INSTANTIATION_TOKEN)\s+"(?P<value>[^"]*)"')
_TYPES = {"Real", "Integer", "Boolean"}
_CAUSALITIES = {"input", "output", "parameter"}
_VARIABILITIES = {"continuous", "discrete", "fixed"}


@dataclass(frozen=True)
class Variable:
    """One scalar variable of the FMU, as declared in config.h."""

    value_reference: int
    c_id: str
    name: str
    type: str
    causality: str
    variability: str
    start: float | int | bool | None
    unit: str
    description: str


@dataclass(frozen=True)
class ModelTable:
    """Identity and variables of the FMU as declared in config.h."""

    model_identifier: str
    instantiation_token: str
    variables: tuple[Variable, ...]

    def by_name(self) -> dict[str, Variable]:
        return {v.name: v for v in self.variables}


def _parse_start(type_name: str, literal: str, where: str) -> float | int | bool:
    try:
        if type_name == "Real":
            return float(literal)
        if type_name == "Integer":
            return int(literal)
        if literal not in ("0", "1"):
            raise ValueError(literal)
        return literal == "1"
    except ValueError as exc:
        raise FmuPlantError(f"{where}: expected a {type_name} start literal but found {literal!r}") from exc


def parse_config_header(path: Path = CONFIG_HEADER) -> ModelTable:
    """Read the variable table and model identity from ``config.h``."""
    text = path.read_text(encoding="ascii")
    defines: dict[str, str] = {}
    variables: list[Variable] = []
    for line_number, line in enumerate(text.splitlines(), start=1):
        define = _DEFINE.match(line)
        if define:
            defines[define["key"]] = define["value"]
            continue
        row = _ROW.match(line)
        if not row:
            continue
        where = f"{path.name} line {line_number}"
        fields = next(csv.reader([row["fields"]], skipinitialspace=True))
        fields = [f.strip() for f in fields]
        if len(fields) != 8:
            raise FmuPlantError(f"{where}: expected 8 fields in the X(...) row but found {len(fields)}")
        c_id, name, type_name, causality, variability, start, unit, description = fields
        if type_name not in _TYPES or causality not in _CAUSALITIES or variability not in _VARIABILITIES:
            raise FmuPlantError(
                f"{where}: expected type in {sorted(_TYPES)}, causality in {sorted(_CAUSALITIES)} and "
                f"variability in {sorted(_VARIABILITIES)} but found {type_name}, {causality}, {variability}"
            )
        variables.append(
            Variable(
                value_reference=len(variables),
                c_id=c_id,
                name=name,
                type=type_name,
                causality=causality,
                variability=variability,
                start=None if causality == "output" else _parse_start(type_name, start, where),
                unit=unit,
                description=description,
            )
        )
    missing = {"MODEL_IDENTIFIER_STRING", "INSTANTIATION_TOKEN"} - defines.keys()
    if missing or not variables:
        raise FmuPlantError(
            f"{path}: expected MODEL_IDENTIFIER_STRING, INSTANTIATION_TOKEN and X(...) rows "
            f"but found missing {sorted(missing)} and {len(variables)} rows"
        )
    return ModelTable(defines["MODEL_IDENTIFIER_STRING"], defines["INSTANTIATION_TOKEN"], tuple(variables))


@cache
def model_table() -> ModelTable:
    """The parsed table of the installed sources (cached)."""
    return parse_config_header()
