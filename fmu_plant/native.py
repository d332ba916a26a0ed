"""Whether this installation has the one-call plant step (fmu_plant/_native.c), and whether to use it.

Built by ``pip install`` (setup.py) where a C compiler and Python's headers are; optional.
``FJR_NATIVE=0`` turns it off (FastStepper's three ctypes calls run; the FMU computes the same).
"""

from __future__ import annotations

import os
from typing import Any


def stepper_type() -> Any | None:
    """The compiled Stepper class, or None (not built, or FJR_NATIVE=0)."""
    if os.environ.get("FJR_NATIVE", "1").strip() == "0":
        return None
    try:
        from fmu_plant._native import Stepper
    except ImportError:  # not built (no compiler or headers at install time)
        return None
    return Stepper
