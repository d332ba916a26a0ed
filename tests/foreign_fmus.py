"""Plant FMUs built by a tool other than ours (PythonFMU, from PyPI), for the plant-contract tests.

Each FMU is a chain of decoupled single-link flexible joints (the built-in plant's equations with
``coupling = 0``, without the Coulomb term), integrated by fixed-step RK4 inside ``do_step``.
Variable names, the angle unit (rad or deg), which roles exist, and a failure at a given time are
chosen per build. Units come two ways. ``ForeignPlant.units``: the FMU's own PythonFMU model declares
them at build time, each ``<Unit name=...>`` without a ``<BaseUnit>`` (FMI 2.0 makes it optional).
PythonFMU 0.7 has no unit attribute of its own (upstream issue 33), so the model adds it through
PythonFMU's extension points: a ``Real`` whose ``to_xml`` carries the unit, and the slave's
``to_xml`` adding the ``<UnitDefinitions>``; PythonFMU's builder writes the result. Or :func:`declare_units`
edits a built FMU's model description the way a Modelica tool writes it (``unit`` attributes and
``<UnitDefinitions>`` with base units), so the bridge reads units exactly as it would from such a tool.

The FMUs run only inside a Python process (PythonFMU embeds the interpreter that loads them): the
drive host is one.
"""

from __future__ import annotations

import math
import subprocess
import sys
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from xml.etree import ElementTree

from bridge.plant_contract import ROLES

#: Per-joint physical parameters of every joint of the chain (SI): the paper's normalised joint
#: (scenarios/presets/paper-normalised.toml: D = I + m·lc² = 1, K = 10, r = 0.1, J = 1, g·m·lc = 10).
JOINT = {"m": 1.0, "lc": 1.0, "I": 0.0, "K": 10.0, "J": 1.0, "B": 1.0, "fv": 0.5}
GRAVITY = 10.0
GEAR_RATIO = 0.1
RK4_SUBSTEPS = 10

#: The contract's own names (bridge.plant_contract), for every role the chain fills.
CONTRACT_NAMES = {role.name: role.builtin for role in ROLES if role.name != "tau_applied"}

_SCRIPT = """
import math
from xml.etree.ElementTree import Element, SubElement

from pythonfmu import Boolean, Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real

N = {n}
NAMES = {names!r}
UNITS = {units!r}  # role -> the unit its variables declare (defined without a BaseUnit)
SCALE = {scale!r}  # FMU angle unit per rad (1 for rad, 180/pi for deg)
FAIL_AT = {fail_at!r}
MISBEHAVE_AT = {misbehave_at!r}  # from then on, parameter `misbehaviour`: 1 raise, 2 hang, 3 SIGKILL
P = {joint!r}
G = {gravity!r}
SUB = {substeps!r}
RATIOS = {ratios!r}


class UnitReal(Real):  # a Real with a unit attribute (PythonFMU 0.7's Real has none)
    def __init__(self, name, unit=None, **kwargs):
        super().__init__(name, **kwargs)
        self.unit = unit

    def to_xml(self):
        element = super().to_xml()
        if self.unit is not None:
            element.find("Real").set("unit", self.unit)
        return element


class {cls}(Fmi2Slave):
    def to_xml(self, model_options=dict()):
        root = super().to_xml(model_options)
        units = sorted({{v.unit for v in self.vars.values() if getattr(v, "unit", None)}})
        if units:
            definitions = Element("UnitDefinitions")
            for unit in units:
                SubElement(definitions, "Unit", name=unit)  # name only: no BaseUnit
            # FMI 2.0 order: ModelExchange?, CoSimulation?, UnitDefinitions?, TypeDefinitions? ...
            root.insert(list(root).index(root.find("CoSimulation")) + 1, definitions)
        return root

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.v = {{}}
        for i in range(1, N + 1):
            for role in ("torque", "d_link", "d_motor"):
                self._var(role, i, 0.0, Fmi2Causality.input, Fmi2Variability.continuous)
            for role in ("q", "qd", "qm", "qmd"):
                self._var(role, i, 0.0, Fmi2Causality.output, Fmi2Variability.continuous)
            for role, start in (("q0", 0.0), ("qd0", 0.0), ("qmd0", 0.0), ("gear_ratio", RATIOS[i - 1])):
                self._var(role, i, start, Fmi2Causality.parameter, Fmi2Variability.tunable)
        if "start_at_equilibrium" in NAMES:
            name = NAMES["start_at_equilibrium"]
            self.v[name] = False
            self.register_variable(Boolean(name, causality=Fmi2Causality.parameter,
                                           variability=Fmi2Variability.tunable,
                                           getter=lambda: self.v[name],
                                           setter=lambda value: self.v.__setitem__(name, value)))
        if MISBEHAVE_AT is not None:
            self.misbehaviour = 0
            self.register_variable(Integer("misbehaviour", causality=Fmi2Causality.parameter,
                                           variability=Fmi2Variability.tunable))
        self.x = [0.0] * (4 * N)

    def _var(self, role, i, start, causality, variability):
        if role not in NAMES:
            return
        name = NAMES[role].format(i=i)
        self.v[name] = start
        setter = None if causality == Fmi2Causality.output else (lambda x: self.v.__setitem__(name, x))
        self.register_variable(UnitReal(name, unit=UNITS.get(role), causality=causality,
                                        variability=variability, getter=lambda: self.v[name],
                                        setter=setter))

    def _get(self, role, i, default=0.0):
        return self.v[NAMES[role].format(i=i)] if role in NAMES else default

    def exit_initialization_mode(self):
        for j in range(N):
            i = j + 1
            r = self._get("gear_ratio", i, RATIOS[j])
            q0 = self._get("q0", i) / SCALE
            qd0 = self._get("qd0", i) / SCALE
            qm0 = 0.0
            if self.v.get(NAMES.get("start_at_equilibrium"), False):
                qm0 = (q0 + P["m"] * G * P["lc"] * math.cos(q0) / P["K"]) / r
            self.x[4 * j: 4 * j + 4] = [q0, qd0, qm0, self._get("qmd0", i) / SCALE]
        self._publish()

    def _publish(self):
        for j in range(N):
            q, qd, qm, qmd = self.x[4 * j: 4 * j + 4]
            for role, value in (("q", q), ("qd", qd), ("qm", qm), ("qmd", qmd)):
                if role in NAMES:
                    self.v[NAMES[role].format(i=j + 1)] = value * SCALE

    def _f(self, x, u):
        dx = [0.0] * len(x)
        D = P["I"] + P["m"] * P["lc"] ** 2
        for j in range(N):
            q, qd, qm, qmd = x[4 * j: 4 * j + 4]
            tau, dl, dm, r = u[j]
            spring = P["K"] * (r * qm - q)
            dx[4 * j] = qd
            dx[4 * j + 1] = (spring + dl - P["m"] * G * P["lc"] * math.cos(q) - P["fv"] * qd) / D
            dx[4 * j + 2] = qmd
            dx[4 * j + 3] = (tau + dm - P["B"] * qmd - r * spring) / P["J"]
        return dx

    def do_step(self, current_time, step_size):
        if FAIL_AT is not None and current_time >= FAIL_AT:
            raise RuntimeError(f"joint 1 left its travel at t={{current_time:.3f}} s (test FMU)")
        if MISBEHAVE_AT is not None and current_time >= MISBEHAVE_AT and self.misbehaviour:
            import os, signal, time
            if self.misbehaviour == 1:
                raise RuntimeError(f"the test FMU raises at t={{current_time:.3f}} s")
            if self.misbehaviour == 2:
                time.sleep(3600)  # a hang that releases the GIL, like an FMU stuck in its C code
            if self.misbehaviour == 3:
                os.kill(os.getpid(), signal.SIGKILL)
        u = [(self._get("torque", i), self._get("d_link", i), self._get("d_motor", i),
              self._get("gear_ratio", i, RATIOS[i - 1])) for i in range(1, N + 1)]
        h = step_size / SUB
        x = self.x
        for _ in range(SUB):
            k1 = self._f(x, u)
            k2 = self._f([a + 0.5 * h * b for a, b in zip(x, k1)], u)
            k3 = self._f([a + 0.5 * h * b for a, b in zip(x, k2)], u)
            k4 = self._f([a + h * b for a, b in zip(x, k3)], u)
            x = [a + h / 6.0 * (b + 2.0 * c + 2.0 * d + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4)]
        self.x = x
        self._publish()
        return True
"""


@dataclass(frozen=True)
class ForeignPlant:
    """What to build: joint count, names per role (a role left out does not exist), angle unit."""

    n_joint: int
    names: dict[str, str] = field(default_factory=lambda: dict(CONTRACT_NAMES))
    angle_unit: str = "rad"  # "rad" or "deg" (then rates are deg/s)
    fail_at_s: float | None = None
    misbehave_at_s: float | None = None  # then the `misbehaviour` parameter: 1 raise, 2 hang, 3 SIGKILL
    gear_ratios: tuple[float, ...] | None = None
    substeps: int = RK4_SUBSTEPS  # RK4 steps per communication step
    units: dict[str, str] = field(default_factory=dict)  # role -> unit the model declares (no BaseUnit)

    def ratios(self) -> list[float]:
        return list(self.gear_ratios) if self.gear_ratios else [GEAR_RATIO] * self.n_joint


def build(plant: ForeignPlant, folder: Path, class_name: str) -> Path:
    """Build the FMU with PythonFMU into ``folder``; returns its path (``<class_name>.fmu``)."""
    folder.mkdir(parents=True, exist_ok=True)
    script = folder / f"{class_name}.py"
    script.write_text(
        _SCRIPT.format(
            n=plant.n_joint,
            names=plant.names,
            scale=180.0 / math.pi if plant.angle_unit == "deg" else 1.0,
            fail_at=plant.fail_at_s,
            misbehave_at=plant.misbehave_at_s,
            joint=JOINT,
            gravity=GRAVITY,
            substeps=plant.substeps,
            ratios=plant.ratios(),
            units=plant.units,
            cls=class_name,
        )
    )
    subprocess.run(
        [sys.executable, "-m", "pythonfmu", "build", "-f", str(script), "-d", str(folder)],
        check=True,
        capture_output=True,
        text=True,
    )
    return folder / f"{class_name}.fmu"


#: SI base units of the units the tests declare (as a Modelica tool writes them).
UNIT_DEFINITIONS = {
    "rad": {"rad": "1"},
    "rad/s": {"rad": "1", "s": "-1"},
    "deg": {"rad": "1", "factor": repr(math.pi / 180.0)},
    "deg/s": {"rad": "1", "s": "-1", "factor": repr(math.pi / 180.0)},
    "N.m": {"kg": "1", "m": "2", "s": "-2"},
    "m": {"m": "1"},
}


def declare_units(fmu: Path, units: dict[str, str], define: bool = True) -> None:
    """Give variables ``units`` (name → unit) in the FMU's model description, with UnitDefinitions."""
    with zipfile.ZipFile(fmu) as archive:
        items = [(info, archive.read(info.filename)) for info in archive.infolist()]
    rewritten = fmu.with_suffix(".tmp")
    with zipfile.ZipFile(rewritten, "w", zipfile.ZIP_DEFLATED) as archive:
        for info, data in items:
            if info.filename == "modelDescription.xml":
                data = _with_units(data, units, define)
            archive.writestr(info, data)
    rewritten.replace(fmu)


def _with_units(xml: bytes, units: dict[str, str], define: bool) -> bytes:
    root = ElementTree.fromstring(xml)
    for variable in root.iter("ScalarVariable"):
        unit = units.get(variable.get("name", ""))
        real = variable.find("Real")
        if unit is not None and real is not None:
            real.set("unit", unit)
    if define:
        definitions = ElementTree.Element("UnitDefinitions")
        for unit in sorted(set(units.values())):
            element = ElementTree.SubElement(definitions, "Unit", {"name": unit})
            ElementTree.SubElement(element, "BaseUnit", UNIT_DEFINITIONS[unit])
        # FMI 2.0 order: ModelExchange?, CoSimulation?, UnitDefinitions?, TypeDefinitions? ...
        position = (
            max(i for i, child in enumerate(root) if child.tag in ("CoSimulation", "ModelExchange")) + 1
        )
        root.insert(position, definitions)
    return ElementTree.tostring(root, encoding="utf-8", xml_declaration=True)


def role_units(angle_unit: str) -> dict[str, str]:
    """The unit each role of the chain really has with angles in ``angle_unit`` (rad or deg)."""
    rate = f"{angle_unit}/s"
    return {
        "torque": "N.m",
        "d_link": "N.m",
        "d_motor": "N.m",
        "q": angle_unit,
        "qd": rate,
        "qm": angle_unit,
        "qmd": rate,
        "q0": angle_unit,
        "qd0": rate,
        "qmd0": rate,
    }


def si_units(plant: ForeignPlant) -> dict[str, str]:
    """Every variable of ``plant`` with the unit it really has (rad or deg, per role)."""
    units = {}
    for role, unit in role_units(plant.angle_unit).items():
        if role in plant.names:
            for i in range(1, plant.n_joint + 1):
                units[plant.names[role].format(i=i)] = unit
    return units
