"""Whether this installation has the compiled bit packing (bridge/protocol/_native.c), and whether to
use it.

Built by ``pip install`` (setup.py) where a C compiler and Python's headers are; optional.
``FJR_NATIVE=0`` turns it off (the pure-Python packing runs; the two are byte-identical).
"""

from __future__ import annotations

import os
from typing import Any


def frame_plan_type() -> tuple[Any | None, str]:
    """(the compiled FramePlan class or None, why not when None)."""
    if os.environ.get("FJR_NATIVE", "1").strip() == "0":
        return None, "turned off by FJR_NATIVE=0"
    try:
        from bridge.protocol._native import FramePlan
    except ImportError as exc:  # not built (no compiler or headers at install time)
        return None, f"not built in this installation ({exc})"
    return FramePlan, ""


def wire_functions() -> tuple[Any, Any] | None:
    """The compiled WireValues.feedback and .torques (bridge/protocol/_native.c), or None."""
    plan_type, _why = frame_plan_type()
    if plan_type is None:
        return None
    from bridge.protocol._native import wire_feedback, wire_torques

    return wire_feedback, wire_torques
