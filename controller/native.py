"""Whether this installation has the compiled controller step, and whether to use it.

``controller._native`` is built from ``controller/_native.c`` by ``pip install`` (setup.py) when a
C compiler and Python's headers are there; it is optional. ``FJR_NATIVE=0`` in the environment
turns it off (the pure-Python path runs; the two are equal bit for bit). Reading one environment
variable is configuration, not I/O: the controller stays pure numerics.
"""

from __future__ import annotations

import os
from typing import Any


def kernel_type() -> tuple[Any | None, str]:
    """(the compiled kernel class or None, why not when None)."""
    if os.environ.get("FJR_NATIVE", "1").strip() == "0":
        return None, "turned off by FJR_NATIVE=0"
    try:
        from controller._native import BssUnitGainKernel
    except ImportError as exc:  # not built (no compiler or headers at install time)
        return None, f"not built in this installation ({exc})"
    return BssUnitGainKernel, ""


def harmonic_plan_type() -> Any | None:
    """The compiled HarmonicPlan class (controller/_native.c), or None (then signals.py's loop)."""
    kernel, _why = kernel_type()
    if kernel is None:
        return None
    from controller._native import HarmonicPlan

    return HarmonicPlan
