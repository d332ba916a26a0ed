"""Cost per cycle as the joint count grows (issue 11): 1, 2, 3, 6 joints, in process and over Zenoh.

The plants are foreign-built: PythonFMU chains of the paper's normalised single-link flexible
joints (tests/foreign_fmus.py), built here into a temporary folder, one RK4 step per communication
step (their physics is Python, so it is kept small and reported apart). Each run is a real
``run_scenario`` (``fjr run``'s code path) in a child interpreter; the figures are its summary.json's
``cycle_budget``: the wall time per cycle, the physics part (FMU step + controller step) and what the
bridge spends beyond it. Goal: linear growth of the part beyond physics; a least-squares line
through it is printed with each point's residual.

Run: ``.venv/bin/python bench/bench_joints.py [--duration 2] [--joints 1 2 3 6]``. No asserts.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT / "tests"))

import bench_bridge  # noqa: E402  (bench/ and tests/ are not packages)
import foreign_fmus  # noqa: E402


def run(fmu: Path, n: int, transport: str, duration: float) -> dict[str, Any]:
    overrides = {
        "plant.fmu": str(fmu),
        "plant.preset": None,
        "plant.parameters": {},
        "drive.node_ids": list(range(1, n + 1)),
        "controller.reference": "paper_q_d_per_joint",
        "disturbance.signal": "zero",
        "transport.kind": transport,
        "timing.duration_s": duration,
        "outputs.bus_log": False,
    }
    return bench_bridge.run_transported(overrides)


def budget_figures(summary: dict[str, Any]) -> tuple[float, float, float]:
    """Per cycle p50 (µs): wall of the drive host, physics (drive + controller), beyond physics (both)."""
    budget = summary["cycle_budget"]
    drive, ctrl = budget["drive"], budget.get("controller") or {}
    physics = drive["parts_us"]["physics"]["p50"]
    beyond = drive["cpu_beyond_physics_us"]["p50"]
    if ctrl:  # two hosts: the controller's own step and work
        physics += ctrl["parts_us"]["physics"]["p50"]
        beyond += ctrl["cpu_beyond_physics_us"]["p50"]
    return drive["wall_us"]["p50"], physics, beyond


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=2.0, help="simulated s per run")
    parser.add_argument("--joints", type=int, nargs="+", default=[1, 2, 3, 6])
    args = parser.parse_args()
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}; "
          f"PythonFMU chains (RK4, 1 sub-step), {args.duration:g} s simulated per run")
    rows = []
    with tempfile.TemporaryDirectory(prefix="fjr-joints-") as tmp:
        for n in args.joints:
            plant = foreign_fmus.ForeignPlant(n, substeps=1)
            fmu = foreign_fmus.build(plant, Path(tmp) / f"n{n}", f"Chain{n}")
            foreign_fmus.declare_units(fmu, foreign_fmus.si_units(plant))
            inprocess = budget_figures(run(fmu, n, "inprocess", args.duration))
            zenoh = budget_figures(run(fmu, n, "zenoh", args.duration / 2))
            rows.append((n, inprocess, zenoh))
    print("joints | in process: wall, physics, beyond physics (us/cycle), beyond per joint | "
          "Zenoh lockstep, both hosts: wall, physics, beyond, beyond per joint")
    for n, (w, p, b), (zw, zp, zb) in rows:
        print(
            f"  {n:2d}   | {w:7.1f} {p:7.1f} {b:7.1f}  {b / n:6.1f} "
            f"| {zw:7.1f} {zp:7.1f} {zb:7.1f}  {zb / n:6.1f}"
        )
    joints = np.array([r[0] for r in rows], dtype=float)
    for label, index in (("in process", 1), ("Zenoh", 2)):
        beyond = np.array([r[index][2] for r in rows])
        slope, intercept = np.polyfit(joints, beyond, 1)
        residual = beyond - (slope * joints + intercept)
        print(f"{label}: beyond physics ~ {intercept:.1f} + {slope:.1f} us x joints; residuals "
              + ", ".join(f"{r:+.1f}" for r in residual) + " us")


if __name__ == "__main__":
    main()
