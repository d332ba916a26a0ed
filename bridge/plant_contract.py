"""The contract between the bridge and a plant FMU, written once: the roles an FMU fills.

Every plant FMU — the built-in one or one built elsewhere (a Modelica tool, PythonFMU, Simulink,
20-sim) — is bound to the drives through these roles. A scenario's ``[plant.variables]`` names the
FMU variable behind each role (``{i}`` is the 1-based joint number; the defaults are the built-in
plant's names). ``bridge.cycle.plant`` resolves them, ``bridge.cycle.plant_check`` checks them
against a scenario before anything runs, and docs/plant-contract.md is this table
(:func:`contract_markdown`; a test keeps the two equal).

Units: the bridge works in SI (rad, rad/s, N.m). A variable's declared unit is looked up in the
FMU's ``UnitDefinitions`` (base-unit exponents, factor, offset: SI value = factor · value + offset)
and converted when it measures the same quantity (deg, deg/s, rpm, kN.m ...), rejected when it
does not (an angle declared in m); a unit the FMU does not define, or defines without a
``<BaseUnit>`` (FMI 2.0 makes it optional), is accepted only under its SI name or a few well-known
names (deg, deg/s, rpm). Pure data and arithmetic: no FMU is read here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

#: The base units of FMI 2.0's ``<BaseUnit>``, in the order of :attr:`Quantity.base`.
BASE_UNITS = ("kg", "m", "s", "A", "K", "mol", "cd", "rad")


@dataclass(frozen=True)
class Quantity:
    """What a role's value measures, and the SI unit the bridge uses for it."""

    name: str
    unit: str
    base: tuple[int, ...]  # exponents over BASE_UNITS
    aliases: tuple[str, ...] = ()  # other spellings of the SI unit, accepted without a definition


ANGLE = Quantity("angle", "rad", (0, 0, 0, 0, 0, 0, 0, 1))
ANGULAR_VELOCITY = Quantity("angular velocity", "rad/s", (0, 0, -1, 0, 0, 0, 0, 1))
TORQUE = Quantity("torque", "N.m", (1, 2, -2, 0, 0, 0, 0, 0), ("Nm", "N*m", "N·m", "N m"))
RATIO = Quantity("ratio", "1", (0, 0, 0, 0, 0, 0, 0, 0), ("",))

#: Units an FMU may declare without defining them (name → quantity, SI factor): the common ones only.
WELL_KNOWN_UNITS: dict[str, tuple[Quantity, float]] = {
    "deg": (ANGLE, math.pi / 180.0),
    "deg/s": (ANGULAR_VELOCITY, math.pi / 180.0),
    "rpm": (ANGULAR_VELOCITY, 2.0 * math.pi / 60.0),
}

#: What a role is needed for: every run, or the scenario option that uses it (else optional).
ALWAYS = "always"
OPTIONAL = "optional"


@dataclass(frozen=True)
class Role:
    """One thing the bridge reads from or writes to the plant FMU."""

    name: str  # the key in [plant.variables]
    builtin: str  # the built-in plant's variable (name pattern; ``{i}`` = joint)
    type: str  # FMI type: Real | Boolean
    causalities: tuple[str, ...]
    variabilities: tuple[str, ...]
    quantity: Quantity | None  # None: no unit (a flag)
    per_joint: bool
    needed_by: str  # ALWAYS, OPTIONAL, or the scenario option that needs it
    description: str

    def variable(self, pattern: str, joint: int | None) -> str:
        """The FMU variable name of this role for 1-based ``joint`` (None for a role of the plant)."""
        return pattern.format(i=joint) if self.per_joint else pattern


_SIGNAL = ("continuous", "discrete")
_SETTABLE = ("fixed", "tunable")

ROLES: tuple[Role, ...] = (
    Role(
        "torque",
        "tau[{i}]",
        "Real",
        ("input",),
        _SIGNAL,
        TORQUE,
        True,
        ALWAYS,
        "the drive's applied motor torque of joint i (held over the step)",
    ),
    Role("q", "q[{i}]", "Real", ("output", "local"), _SIGNAL, ANGLE, True, ALWAYS, "link angle of joint i"),
    Role(
        "qd",
        "qd[{i}]",
        "Real",
        ("output", "local"),
        _SIGNAL,
        ANGULAR_VELOCITY,
        True,
        ALWAYS,
        "link angular velocity of joint i",
    ),
    Role(
        "qm",
        "qm[{i}]",
        "Real",
        ("output", "local"),
        _SIGNAL,
        ANGLE,
        True,
        ALWAYS,
        "motor angle of joint i (motor side of the gear: the wire sends r·qm)",
    ),
    Role(
        "qmd",
        "qmd[{i}]",
        "Real",
        ("output", "local"),
        _SIGNAL,
        ANGULAR_VELOCITY,
        True,
        ALWAYS,
        "motor angular velocity of joint i",
    ),
    Role(
        "d_link",
        "d_link[{i}]",
        "Real",
        ("input",),
        _SIGNAL,
        TORQUE,
        True,
        "disturbance.signal",
        "disturbance torque on link i (needed when the scenario's link disturbance is not zero)",
    ),
    Role(
        "d_motor",
        "d_motor[{i}]",
        "Real",
        ("input",),
        _SIGNAL,
        TORQUE,
        True,
        "disturbance.signal",
        "disturbance torque on motor i (needed when the scenario's motor disturbance is not zero)",
    ),
    Role(
        "tau_applied",
        "tau_applied[{i}]",
        "Real",
        ("output", "local"),
        _SIGNAL,
        TORQUE,
        True,
        OPTIONAL,
        "torque the plant applied at motor i (recorded when present)",
    ),
    Role(
        "q0",
        "q0[{i}]",
        "Real",
        ("parameter",),
        _SETTABLE,
        ANGLE,
        True,
        "plant.initial_on_reference",
        "start link angle of joint i (set to q_d(0))",
    ),
    Role(
        "qd0",
        "qd0[{i}]",
        "Real",
        ("parameter",),
        _SETTABLE,
        ANGULAR_VELOCITY,
        True,
        "plant.initial_on_reference",
        "start link angular velocity of joint i (set to q̇_d(0))",
    ),
    Role(
        "qmd0",
        "qmd0[{i}]",
        "Real",
        ("parameter",),
        _SETTABLE,
        ANGULAR_VELOCITY,
        True,
        OPTIONAL,
        "start motor angular velocity of joint i (set to q̇_d(0)/r when present)",
    ),
    Role(
        "start_at_equilibrium",
        "start_at_equilibrium",
        "Boolean",
        ("parameter",),
        _SETTABLE,
        None,
        False,
        "plant.initial_on_reference",
        "start the motors where the springs hold the links still (set true)",
    ),
    Role(
        "gear_ratio",
        "r[{i}]",
        "Real",
        ("parameter", "calculatedParameter", "constant"),
        ("fixed", "tunable", "constant"),
        RATIO,
        True,
        "drive.gear_ratio",
        "gear ratio r of joint i, read for the wire's link-referred motor values (unless drive.gear_ratio)",
    ),
)

ROLE_BY_NAME: dict[str, Role] = {role.name: role for role in ROLES}
#: The roles the drives read every cycle, in the order of the plant's flat output list.
STATE_ROLES = ("q", "qd", "qm", "qmd")


@dataclass(frozen=True)
class UnitDefinition:
    """One ``<Unit>`` of an FMU's ``UnitDefinitions``: SI value = factor · value + offset.

    ``base`` None: the unit is defined without a ``<BaseUnit>`` — a name only, which says nothing
    about SI, so it resolves by its name as a unit the FMU does not define.
    """

    base: tuple[int, ...] | None
    factor: float = 1.0
    offset: float = 0.0


@dataclass(frozen=True)
class UnitResolution:
    """How a declared unit maps onto a role's quantity."""

    level: str  # "ok" | "converted" | "warning" | "error"
    factor: float = 1.0
    offset: float = 0.0
    note: str = ""

    @property
    def converts(self) -> bool:
        return self.factor != 1.0 or self.offset != 0.0


def _a(noun: str) -> str:
    return f"{'an' if noun[0] in 'aeiou' else 'a'} {noun}"


def _same_quantity(base: tuple[int, ...], quantity: Quantity) -> bool:
    if base == quantity.base:
        return True
    # FMI makes the rad exponent optional: a tool may define angles as dimensionless.
    return base[7] == 0 and base[:7] == quantity.base[:7]


def resolve_unit(
    quantity: Quantity | None, declared: str | None, definitions: Mapping[str, UnitDefinition]
) -> UnitResolution:
    """Map the unit a variable declares onto ``quantity`` (convert, accept, warn or reject)."""
    if quantity is None:
        return UnitResolution("ok")
    if not declared:
        if quantity is RATIO:
            return UnitResolution("ok")
        return UnitResolution("warning", note=f"declares no unit: taken as {quantity.unit}")
    definition = definitions.get(declared)
    if definition is not None and definition.base is not None:
        if not _same_quantity(definition.base, quantity):
            base = (
                ".".join(
                    f"{unit}{exponent if exponent != 1 else ''}"
                    for unit, exponent in zip(BASE_UNITS, definition.base, strict=True)
                    if exponent
                )
                or "1"
            )
            return UnitResolution(
                "error",
                note=f"declares unit {declared!r} (base {base}), which is not {_a(quantity.name)} "
                f"({quantity.unit})",
            )
        if definition.factor == 1.0 and definition.offset == 0.0:
            return UnitResolution("ok")
        return UnitResolution(
            "converted",
            definition.factor,
            definition.offset,
            f"converted {declared} -> {quantity.unit} (x {definition.factor:.9g}"
            + (f", + {definition.offset:g}" if definition.offset else "")
            + ")",
        )
    if declared == quantity.unit or declared in quantity.aliases:
        return UnitResolution("ok")
    # Only a name to go by: the FMU does not define the unit, or defines it without a BaseUnit.
    bare = definition is not None
    known = WELL_KNOWN_UNITS.get(declared)
    if known is not None and known[0] is quantity:
        return UnitResolution(
            "converted",
            known[1],
            0.0,
            f"converted {declared} -> {quantity.unit} (x {known[1]:.9g}; by its name: the FMU defines "
            + ("it without a BaseUnit)" if bare else "no such unit)"),
        )
    return UnitResolution(
        "error",
        note=f"declares unit {declared!r}, which is not {quantity.unit} and which its UnitDefinitions "
        + ("define without a BaseUnit" if bare else "do not define"),
    )


def contract_markdown() -> str:
    """The roles as the Markdown table of docs/plant-contract.md."""
    lines = [
        "| role (`[plant.variables]` key) | built-in variable | type | causality | variability | unit | "
        "per joint | needed | what it is |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for role in ROLES:
        unit = role.quantity.unit if role.quantity is not None else "—"
        needed = {ALWAYS: "always", OPTIONAL: "optional"}.get(role.needed_by, f"by `{role.needed_by}`")
        lines.append(
            f"| `{role.name}` | `{role.builtin}` | {role.type} | {' / '.join(role.causalities)} | "
            f"{' / '.join(role.variabilities)} | {unit} | {'yes' if role.per_joint else 'no'} | "
            f"{needed} | {role.description} |"
        )
    return "\n".join(lines) + "\n"
