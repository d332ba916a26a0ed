"""Named scenario signals: reference trajectories and disturbances, with analytic derivatives.

All signals are vectorised over joints: ``value(t)``, ``first(t)``, ``second(t)`` return arrays of shape
``(n_joint,)``. Registry names:

* ``"paper_q_d"``: the paper's reference (Section IV), 2 joints,
  ``q1d = 0.8 sin(0.8 t) + 0.3 cos(0.4 t)``, ``q2d = 0.6 cos(0.6 t) + 0.2 sin(0.3 t)`` [rad].
* ``"paper_q_d_per_joint"``: any joint count; joint i follows ``q1d`` when i is odd, ``q2d`` when even
  (for 2 joints: ``"paper_q_d"``).
* ``"paper_d_link"``: ``d1(t) = 0.5 sin(2 t)`` on every joint, added to the LINK acceleration (rad/s^2).
* ``"paper_d_motor"``: ``d2(t) = 0.4 cos(1.5 t)`` on every joint, added to the MOTOR acceleration (rad/s^2).
* ``"zero"``: zero on every joint.

Every signal but ``"paper_q_d"`` is defined for any joint count.

``get_disturbance("paper_disturbance")`` (also ``"zero"``) bundles link and motor parts; the paper adds
d1, d2 literally to the state equations (4), i.e. at acceleration level, on both joints
(paper-math.md §2 items 18-19). The plant FMU takes disturbance TORQUES; see
:meth:`Disturbance.torques` for the conversion and its limits.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from controller.errors import ControllerError, UnknownSignalError
from controller.native import harmonic_plan_type


@dataclass(frozen=True)
class Harmonic:
    """One term ``amplitude * sin(omega t + phase)``."""

    amplitude: float
    omega: float
    phase: float = 0.0


class HarmonicSignal:
    """Per joint a sum of harmonics; value and derivatives are analytic.

    Args:
        terms: for every joint, the list of its :class:`Harmonic` terms (an empty list is zero).
        name: registry name, for messages.
    """

    def __init__(self, terms: Sequence[Sequence[Harmonic]], name: str = "harmonic"):
        self.name = name
        self.terms = tuple(tuple(joint) for joint in terms)
        self.n_joint = len(self.terms)
        # Per derivative order and joint: (amplitude * omega**order, omega, phase, order * pi / 2) per
        # term, the same factors _eval multiplies (so the same floats), without attribute lookups.
        self._plans = {
            order: tuple(
                tuple((h.amplitude * h.omega**order, h.omega, h.phase, order * math.pi / 2) for h in joint)
                for joint in self.terms
            )
            for order in (0, 1, 2)
        }
        self._compile()

    def _compile(self) -> None:
        plan_type = harmonic_plan_type()
        self._compiled = None if plan_type is None else plan_type(self._plans[0])

    # Copies and pickles carry the plan, not its compiled form (built again where they land).
    def __getstate__(self) -> dict[str, object]:
        return {name: value for name, value in self.__dict__.items() if name != "_compiled"}

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        self._compile()

    def _eval(self, t: float, order: int) -> list[float]:
        plan = self._plans.get(order)
        if plan is None:
            plan = tuple(
                tuple((h.amplitude * h.omega**order, h.omega, h.phase, order * math.pi / 2) for h in joint)
                for joint in self.terms
            )
        sin = math.sin
        out = []
        for joint in plan:
            acc = 0.0
            for gain, omega, phase, shift in joint:
                acc += gain * sin(omega * t + phase + shift)
            out.append(acc)
        return out

    def scaled_values(self, t: float, factors: Sequence[float], scale: float) -> list[float]:
        """``factors[i] * value_i(t) * scale`` per joint, in one pass (the drive's per-cycle path)."""
        if self._compiled is not None:  # the same operations in the same order (tested equal)
            return self._compiled.scaled(t, factors, scale)
        return self.scaled_values_python(t, factors, scale)

    def scaled_values_python(self, t: float, factors: Sequence[float], scale: float) -> list[float]:
        """:meth:`scaled_values` in Python (the reference, and the path without the compiled one)."""
        sin = math.sin
        out = []
        for i, joint in enumerate(self._plans[0]):
            acc = 0.0
            for gain, omega, phase, shift in joint:
                acc += gain * sin(omega * t + phase + shift)
            out.append(factors[i] * acc * scale)
        return out

    def value(self, t: float) -> np.ndarray:
        """Signal value per joint."""
        return np.array(self._eval(t, 0))

    def value_list(self, t: float) -> list[float]:
        """:meth:`value` as a float list (same numbers; for per-cycle callers)."""
        return self._eval(t, 0)

    def first(self, t: float) -> np.ndarray:
        """First time derivative per joint."""
        return np.array(self._eval(t, 1))

    def second(self, t: float) -> np.ndarray:
        """Second time derivative per joint."""
        return np.array(self._eval(t, 2))

    def value_and_first(self, t: float) -> tuple[list[float], list[float]]:
        """Value and first derivative as float lists (the controller's hot path)."""
        return self._eval(t, 0), self._eval(t, 1)


class PaperReference(HarmonicSignal):
    """The paper's reference ``q1d = 0.8 sin 0.8t + 0.3 cos 0.4t``, ``q2d = 0.6 cos 0.6t + 0.2 sin 0.3t``.

    Written out (not via the generic harmonic sum) because it is evaluated every control step.
    """

    def __init__(self) -> None:
        half_pi = math.pi / 2
        super().__init__(
            [
                [Harmonic(0.8, 0.8), Harmonic(0.3, 0.4, half_pi)],
                [Harmonic(0.6, 0.6, half_pi), Harmonic(0.2, 0.3)],
            ],
            name="paper_q_d",
        )

    def value_and_first(self, t: float) -> tuple[list[float], list[float]]:
        s08, c08 = math.sin(0.8 * t), math.cos(0.8 * t)
        s04, c04 = math.sin(0.4 * t), math.cos(0.4 * t)
        s06, c06 = math.sin(0.6 * t), math.cos(0.6 * t)
        s03, c03 = math.sin(0.3 * t), math.cos(0.3 * t)
        return (
            [0.8 * s08 + 0.3 * c04, 0.6 * c06 + 0.2 * s03],
            [0.64 * c08 - 0.12 * s04, -0.36 * s06 + 0.06 * c03],
        )


@dataclass(frozen=True)
class Disturbance:
    """Link- and motor-side disturbances, both at ACCELERATION level (rad/s^2), as in the paper's (4).

    ``link`` is d1 (added to q''), ``motor`` is d2 (added to q_m'').
    """

    name: str
    link: HarmonicSignal
    motor: HarmonicSignal

    def d_link(self, t: float) -> np.ndarray:
        """d1(t) per joint [rad/s^2]."""
        return self.link.value(t)

    def d_motor(self, t: float) -> np.ndarray:
        """d2(t) per joint [rad/s^2]."""
        return self.motor.value(t)

    def torques(
        self, t: float, link_inertia: np.ndarray, motor_inertia: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Disturbance torques that reproduce d1, d2 in a torque-input plant.

        ``tau_link = D @ d1`` and ``tau_motor = J @ d2`` (D, J given as matrices or per-joint vectors).
        For the motor side this is exact (J is constant). For the link side it is exact only when the
        inertia passed is the plant's D(q) at that instant; passing a constant nominal D (what a plant
        with a fixed disturbance input can do) is exact only for a configuration-independent D, e.g. the
        decoupled normalised plant D = I. The caller chooses; nothing is hidden here.
        """
        return _apply_inertia(link_inertia, self.d_link(t)), _apply_inertia(motor_inertia, self.d_motor(t))

    def torque_lists(
        self, t: float, link_inertia: Sequence[float], motor_inertia: Sequence[float], scale: float = 1.0
    ) -> tuple[list[float], list[float]]:
        """:meth:`torques` for PER-JOINT inertias (one number per joint) as float lists, times ``scale``.

        The same products as the array version (elementwise, so bit-identical), without numpy; the
        per-cycle path of the drive emulator. Inertia matrices need :meth:`torques`.
        """
        if len(link_inertia) != self.link.n_joint or len(motor_inertia) != self.motor.n_joint:
            raise ControllerError(
                f"per-joint inertia must have {self.link.n_joint} entries, "
                f"found {len(link_inertia)} (link) and {len(motor_inertia)} (motor)"
            )
        link = self.link.scaled_values(t, link_inertia, scale)
        return link, self.motor.scaled_values(t, motor_inertia, scale)


def _apply_inertia(inertia: np.ndarray, acceleration: np.ndarray) -> np.ndarray:
    inertia = np.asarray(inertia, dtype=float)
    if inertia.ndim == 1:
        if inertia.shape != acceleration.shape:
            raise ControllerError(
                f"per-joint inertia must have shape {acceleration.shape}, found {inertia.shape}"
            )
        return inertia * acceleration
    if inertia.shape != (acceleration.size, acceleration.size):
        raise ControllerError(
            f"inertia matrix must have shape {(acceleration.size,) * 2}, found {inertia.shape}"
        )
    return inertia @ acceleration


def _same_on_all(term: Harmonic, n_joint: int, name: str) -> HarmonicSignal:
    return HarmonicSignal([[term] for _ in range(n_joint)], name=name)


def _zero(n_joint: int) -> HarmonicSignal:
    return HarmonicSignal([[] for _ in range(n_joint)], name="zero")


def _paper_reference(n_joint: int) -> HarmonicSignal:
    if n_joint != 2:
        raise ControllerError(
            f"signal 'paper_q_d' is defined for n_joint = 2, found n_joint = {n_joint} "
            "(for any joint count: 'paper_q_d_per_joint')"
        )
    return PaperReference()


def _paper_reference_per_joint(n_joint: int) -> HarmonicSignal:
    """Any joint count: joint i follows the paper's q1d when i is odd, its q2d when i is even."""
    if n_joint == 2:
        return PaperReference()  # the same terms, the written-out evaluation
    half_pi = math.pi / 2
    odd = [Harmonic(0.8, 0.8), Harmonic(0.3, 0.4, half_pi)]
    even = [Harmonic(0.6, 0.6, half_pi), Harmonic(0.2, 0.3)]
    return HarmonicSignal([odd if i % 2 == 0 else even for i in range(n_joint)], name="paper_q_d_per_joint")


_SIGNALS: dict[str, Callable[[int], HarmonicSignal]] = {
    "paper_q_d": _paper_reference,
    "paper_q_d_per_joint": _paper_reference_per_joint,
    "paper_d_link": lambda n: _same_on_all(Harmonic(0.5, 2.0), n, "paper_d_link"),
    "paper_d_motor": lambda n: _same_on_all(Harmonic(0.4, 1.5, math.pi / 2), n, "paper_d_motor"),
    "zero": _zero,
}

_DISTURBANCES: dict[str, Callable[[int], Disturbance]] = {
    "paper_disturbance": lambda n: Disturbance(
        "paper_disturbance", _SIGNALS["paper_d_link"](n), _SIGNALS["paper_d_motor"](n)
    ),
    "zero": lambda n: Disturbance("zero", _zero(n), _zero(n)),
}


def available_signals() -> tuple[str, ...]:
    """Names accepted by :func:`get_signal`."""
    return tuple(sorted(_SIGNALS))


def available_disturbances() -> tuple[str, ...]:
    """Names accepted by :func:`get_disturbance`."""
    return tuple(sorted(_DISTURBANCES))


def register_signal(name: str, factory: Callable[[int], HarmonicSignal]) -> None:
    """Add a signal factory ``factory(n_joint) -> signal`` under a new name."""
    if name in _SIGNALS:
        raise ControllerError(f"signal {name!r} is already registered")
    _SIGNALS[name] = factory


def get_signal(name: str, n_joint: int = 2) -> HarmonicSignal | Disturbance:
    """The named signal for n_joint joints.

    A disturbance name that is not also a plain signal name (``"paper_disturbance"``) returns the
    :class:`Disturbance` pair, same as :func:`get_disturbance`. Raises :class:`UnknownSignalError` if the
    name is not registered.
    """
    factory = _SIGNALS.get(name)
    if factory is not None:
        return factory(n_joint)
    if name in _DISTURBANCES:
        return get_disturbance(name, n_joint)
    raise UnknownSignalError(
        f"unknown signal {name!r}; expected one of {available_signals() + available_disturbances()}"
    )


def get_reference(name: str, n_joint: int = 2) -> HarmonicSignal:
    """The named reference trajectory (a plain signal, not a disturbance pair)."""
    factory = _SIGNALS.get(name)
    if factory is None:
        raise UnknownSignalError(f"unknown reference signal {name!r}; expected one of {available_signals()}")
    return factory(n_joint)


def get_disturbance(name: str, n_joint: int = 2) -> Disturbance:
    """The named link+motor disturbance pair; :class:`UnknownSignalError` if not registered."""
    try:
        factory = _DISTURBANCES[name]
    except KeyError:
        raise UnknownSignalError(
            f"unknown disturbance {name!r}; expected one of {available_disturbances()}"
        ) from None
    return factory(n_joint)
