"""Validated parameters of the controller (pydantic v2; unknown keys are rejected).

Defaults are the paper's published values (Section IV): n = 5, p = 2, alpha = 0.5, beta = 1, q = 0.95,
k = 15/20/18/22, filter time constants 0.02 s, gamma = 20, delta = 0.01, auxiliary gains 5/6/7/8, torque
limit +-50 N m. The paper reuses n, p, q, alpha for different things; here every symbol has its own
name (paper-math.md §2 item 7): ``n_joint`` (joints), ``n_deg`` (operator degree), ``p_shift`` (Schurer
shift), ``p_aux*`` (auxiliary-system gains), ``q_par`` (q-parameter), ``alpha_st``/``beta_st`` (Stancu),
``tau_x*c_s`` (command-filter time constants, the paper's alpha_{ji}).

A per-joint field accepts one number (same for every joint) or a list of ``n_joint`` numbers.
"""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from controller.signals import available_signals

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegativeFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
PerJointPositive = PositiveFloat | list[PositiveFloat]
PerJointNonNegative = NonNegativeFloat | list[NonNegativeFloat]
MatrixOrDiagonal = list[list[FiniteFloat]] | list[FiniteFloat]


class _Params(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class BacksteppingGains(_Params):
    """Backstepping gains k_{1i}..k_{4i} of (8), (18), (30), (40)."""

    k1: PerJointPositive = 15.0
    k2: PerJointPositive = 20.0
    k3: PerJointPositive = 18.0
    k4: PerJointPositive = 22.0


class AuxiliaryGains(_Params):
    """Gains p_{1i}..p_{4i} of the auxiliary saturation system (6)."""

    p_aux1: PerJointPositive = 5.0
    p_aux2: PerJointPositive = 6.0
    p_aux3: PerJointPositive = 7.0
    p_aux4: PerJointPositive = 8.0


class CommandFilterParams(_Params):
    """Time constants [s] of the first-order command filters (9), (19), (31) (the paper's alpha_{ji})."""

    tau_x2c_s: PerJointPositive = 0.02
    tau_x3c_s: PerJointPositive = 0.02
    tau_x4c_s: PerJointPositive = 0.02


class AdaptationParams(_Params):
    """sigma-modified adaptive laws ``dTheta/dt = gamma (v Phi - delta Theta)`` (paper-math.md §2 item 9).

    ``enabled = False`` freezes the weights at their initial values (gamma = 0).
    """

    enabled: bool = True
    gamma1: PerJointNonNegative = 20.0
    gamma2: PerJointNonNegative = 20.0
    delta1: PerJointNonNegative = 0.01
    delta2: PerJointNonNegative = 0.01
    theta1_init: FiniteFloat = 0.0
    theta2_init: FiniteFloat = 0.0


class BssParams(_Params):
    """BSS operator parameters; basis degree is ``n_deg + p_shift`` (8 weights per approximator)."""

    n_deg: Annotated[int, Field(ge=1)] = 5
    p_shift: Annotated[int, Field(ge=0)] = 2
    q_par: PositiveFloat = 0.95
    alpha_st: NonNegativeFloat = 0.5
    beta_st: NonNegativeFloat = 1.0
    basis: Literal["phillips", "paper"] = "phillips"

    @model_validator(mode="after")
    def _stancu_order(self) -> BssParams:
        if self.alpha_st > self.beta_st:
            raise ValueError(
                f"Stancu parameters must satisfy 0 <= alpha_st <= beta_st, found alpha_st={self.alpha_st}, "
                f"beta_st={self.beta_st}"
            )
        return self


class RegressorArgumentParams(_Params):
    """Argument of the BSS regressor: ``xbar = (s + offset) / scale``, clipped to [0, 1] if ``clip``.

    ``source = "reference"`` uses s = q_d (default; paper-math.md §2 item 12), ``"measured"`` uses s = q.
    The same Phi serves Theta_1 (f1) and Theta_2 (f2) of a joint.
    """

    source: Literal["reference", "measured"] = "reference"
    offset: FiniteFloat = 1.2
    scale: Annotated[float, Field(allow_inf_nan=False)] = 2.4
    clip: bool = True

    @model_validator(mode="after")
    def _nonzero_scale(self) -> RegressorArgumentParams:
        if self.scale == 0.0:
            raise ValueError("regressor_argument.scale must be nonzero, found 0")
        return self


class FuzzyInputSet(_Params):
    """Membership functions of one fuzzy input: Gaussian centres and one width."""

    centres: Annotated[list[FiniteFloat], Field(min_length=1)]
    width: PositiveFloat


def _uniform_set(low: float, high: float, count: int = 7) -> FuzzyInputSet:
    centres = np.linspace(low, high, count).tolist()
    return FuzzyInputSet(centres=centres, width=(high - low) / (count - 1))


class FuzzyParams(_Params):
    """Fuzzy baseline: f1 uses inputs (q, qdot), f2 uses (q_m, qdot_m), 7 MFs each (paper-math.md §5).

    Defaults: q and qdot centres linspace(-1.5, 1.5, 7), width 0.5; q_m centres linspace(-12, 22, 7),
    qdot_m centres linspace(-8, 8, 7), width = spacing (set for the normalised plant of §3.3).
    """

    link_position: FuzzyInputSet = Field(default_factory=lambda: _uniform_set(-1.5, 1.5))
    link_velocity: FuzzyInputSet = Field(default_factory=lambda: _uniform_set(-1.5, 1.5))
    motor_position: FuzzyInputSet = Field(default_factory=lambda: _uniform_set(-12.0, 22.0))
    motor_velocity: FuzzyInputSet = Field(default_factory=lambda: _uniform_set(-8.0, 8.0))


class ControllerParams(_Params):
    """All parameters of the command-filtered adaptive backstepping controller.

    ``step4`` selects the last backstepping step (paper-math.md §2 item 10):
    ``"fix_a"`` (default) ``u = -Theta2^T Phi - k4 w4 - w3 + x4c' - p4 l4`` with ``z4' = -k4 z4 - z3``;
    ``"fix_b"`` keeps ``-v3`` in u and uses ``z4' = -k4 z4``; ``"printed"`` is (40) with (42) as printed.

    ``input_gain_scaling = "nominal"`` scales the virtual controls by the nominal link-side input gain
    G0 = D0^-1 r K (``nominal_link_input_gain``) and motor inertia J0 (``nominal_motor_inertia``), each a
    matrix or a per-joint diagonal; ``"none"`` is the printed unit-gain design. ``"nominal_model"`` also
    uses the nominal spring model: stiffness K0 (``nominal_spring_stiffness``), gear ratio r0
    (``nominal_gear_ratio``) and motor damping B0 (``nominal_motor_damping``, default 0), and runs the
    unit-gain chain in link-acceleration coordinates. See docs/controller.md.
    """

    n_joint: Annotated[int, Field(ge=1)] = 2
    approximator: Literal["bss", "fuzzy"] = "bss"
    reference: str = "paper_q_d"
    torque_limit_nm: PerJointPositive = 50.0
    step4: Literal["fix_a", "fix_b", "printed"] = "fix_a"
    gains: BacksteppingGains = Field(default_factory=BacksteppingGains)
    aux: AuxiliaryGains = Field(default_factory=AuxiliaryGains)
    filters: CommandFilterParams = Field(default_factory=CommandFilterParams)
    adaptation: AdaptationParams = Field(default_factory=AdaptationParams)
    bss: BssParams = Field(default_factory=BssParams)
    regressor_argument: RegressorArgumentParams = Field(default_factory=RegressorArgumentParams)
    fuzzy: FuzzyParams = Field(default_factory=FuzzyParams)
    input_gain_scaling: Literal["none", "nominal", "nominal_model"] = "none"
    nominal_link_input_gain: MatrixOrDiagonal | None = None
    nominal_motor_inertia: MatrixOrDiagonal | None = None
    nominal_spring_stiffness: MatrixOrDiagonal | None = None
    nominal_gear_ratio: MatrixOrDiagonal | None = None
    nominal_motor_damping: MatrixOrDiagonal | None = None

    @model_validator(mode="after")
    def _check_consistency(self) -> ControllerParams:
        n = self.n_joint
        groups = {
            "gains": self.gains,
            "aux": self.aux,
            "filters": self.filters,
            "adaptation": self.adaptation,
        }
        for group_name, group in groups.items():
            for field_name, value in group:
                if isinstance(value, list) and len(value) != n:
                    raise ValueError(
                        f"{group_name}.{field_name} must be one number or a list of n_joint={n} numbers, "
                        f"found a list of {len(value)}"
                    )
        if isinstance(self.torque_limit_nm, list) and len(self.torque_limit_nm) != n:
            raise ValueError(
                f"torque_limit_nm must be one number or a list of n_joint={n} numbers, "
                f"found a list of {len(self.torque_limit_nm)}"
            )
        if self.reference not in available_signals():
            raise ValueError(f"reference must be one of {available_signals()}, found {self.reference!r}")
        scaling = self.input_gain_scaling
        model_fields = ("nominal_spring_stiffness", "nominal_gear_ratio", "nominal_motor_damping")
        if scaling in ("nominal", "nominal_model"):
            required = ["nominal_link_input_gain", "nominal_motor_inertia"]
            if scaling == "nominal_model":
                required += ["nominal_spring_stiffness", "nominal_gear_ratio"]
            for field_name in required:
                value = getattr(self, field_name)
                if value is None:
                    raise ValueError(f"input_gain_scaling={scaling!r} needs {field_name}, found None")
                matrix = as_matrix(value, n, field_name)
                if field_name == "nominal_spring_stiffness":
                    continue  # K0 = 0 is allowed: no nominal spring (the variant then reduces, see docs)
                if abs(np.linalg.det(matrix)) < 1e-12 * max(1.0, float(np.abs(matrix).max()) ** n):
                    raise ValueError(f"{field_name} must be an invertible matrix, found {value}")
            if self.nominal_motor_damping is not None:
                as_matrix(self.nominal_motor_damping, n, "nominal_motor_damping")
        if scaling != "nominal_model":
            for field_name in model_fields:
                if getattr(self, field_name) is not None:
                    raise ValueError(
                        f"{field_name} is used only with input_gain_scaling='nominal_model', "
                        f"found input_gain_scaling={scaling!r}"
                    )
        return self

    def per_joint(self, value: float | list[float]) -> list[float]:
        """Broadcast a per-joint field to a list of n_joint floats."""
        if isinstance(value, list):
            return [float(v) for v in value]
        return [float(value)] * self.n_joint


def as_matrix(value: list[list[float]] | list[float], n_joint: int, name: str) -> np.ndarray:
    """A matrix-or-diagonal field as an (n_joint, n_joint) array; ValueError on a wrong shape."""
    array = np.asarray(value, dtype=float)
    if array.ndim == 1 and array.shape == (n_joint,):
        return np.diag(array)
    if array.shape == (n_joint, n_joint):
        return array
    raise ValueError(
        f"{name} must be a list of {n_joint} numbers (diagonal) or a {n_joint}x{n_joint} matrix, "
        f"found shape {array.shape}"
    )
