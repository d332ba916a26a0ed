"""Errors raised by the plant FMU's Python side (build, CLI, fast I/O).

Every error carries a one-line message naming what was expected and what was found;
``FmuBuildError`` keeps the full compiler output in ``details``.
"""

from __future__ import annotations


class FmuPlantError(Exception):
    """Base class for all fmu_plant errors: the message is one line meant for the user."""


class FmuBuildError(FmuPlantError):
    """The C sources did not compile/link, or the FMU archive could not be written.

    ``str(exc)`` is a one-line summary (the first compiler diagnostic); ``details`` holds the
    full command line and compiler output.
    """

    def __init__(self, summary: str, details: str = "") -> None:
        super().__init__(summary)
        self.summary = summary
        self.details = details


class FmuParameterError(FmuPlantError):
    """A parameter or input name/value given by the user is not one the FMU has or accepts."""


class FmuRuntimeError(FmuPlantError):
    """An FMI call into the plant returned fmi2Error/fmi2Fatal; the FMU's log message is included."""
