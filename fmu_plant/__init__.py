"""The flexible-joint robot plant as an FMI 2.0 Co-Simulation FMU (C sources + Python build).

Public API:
    build_fmu(force=False, build_dir=None) -> Path   compile + zip (cached by a hash of the inputs)
    default_fmu_path() -> Path                      the FMU for the current sources, built on first use
    MODEL_IDENTIFIER                                "FJRPlant"
Errors live in ``fmu_plant.errors``; the preallocated fmpy fast path in ``fmu_plant.fastio``.
"""

from fmu_plant.build import MODEL_IDENTIFIER, build_fmu, default_build_dir, default_fmu_path

__all__ = ["MODEL_IDENTIFIER", "build_fmu", "default_build_dir", "default_fmu_path"]
