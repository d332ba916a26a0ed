"""Typed errors of the controller package.

Every error is a ``ValueError`` subclass so callers that only know "bad input" can catch that,
and every message names what was expected and what was found.
"""

from __future__ import annotations


class ControllerError(ValueError):
    """Base class of all errors raised by :mod:`controller`."""


class OperatorParameterError(ControllerError):
    """Invalid parameters for the q-calculus / BSS operator (e.g. q <= 0, alpha > beta, n < 1)."""


class ControllerInputError(ControllerError):
    """Invalid input to :meth:`controller.Controller.step` (NaN/inf measurement, wrong shape, dt <= 0)."""


class UnknownSignalError(ControllerError):
    """A reference/disturbance signal name that is not in the registry."""
