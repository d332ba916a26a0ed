"""The built-in plant's parameters and inertia matrix in Python, for the nominal models others need.

The controller's ``nominal`` variants and the disturbance scaling need D(q) of the built-in arm; the
formula is the one ``src/model.c`` integrates (docs/fmu.md), written here once. Defaults are the start
values of ``src/config.h`` (read without compiling anything).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from fmu_plant.variables import model_table


def default_parameters() -> dict[str, float | int | bool]:
    """Start values of every parameter and input of the built-in FMU, by variable name."""
    return {v.name: v.start for v in model_table().variables if v.start is not None}


def inertia_matrix(parameters: Mapping[str, float | int | bool], q2_rad: float = 0.0) -> np.ndarray:
    """D(q) of the built-in 2-link arm at q2 = ``q2_rad`` (coupling = 1), or diag(I + m·lc²) (coupling = 0).

    ``parameters`` overrides the built-in defaults by variable name (``"m[1]"``, ``"lc[2]"``, …).
    """
    p = {**default_parameters(), **parameters}
    m1, m2, l1 = float(p["m[1]"]), float(p["m[2]"]), float(p["l[1]"])
    lc1, lc2, i1, i2 = float(p["lc[1]"]), float(p["lc[2]"]), float(p["I[1]"]), float(p["I[2]"])
    d1 = i1 + m1 * lc1**2
    d2 = i2 + m2 * lc2**2
    if int(p["coupling"]) != 1:
        return np.diag([d1, d2])
    d11 = d1 + d2 + m2 * (l1**2 + 2 * l1 * lc2 * math.cos(q2_rad))
    d12 = d2 + m2 * l1 * lc2 * math.cos(q2_rad)
    return np.array([[d11, d12], [d12, d2]])
