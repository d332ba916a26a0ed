"""Median cost of one ``setReal + doStep(1 ms) + getReal`` cycle of the plant FMU under fmpy.

Prints, for the FMU at its default settings and for a baseline in the same run (fixed-step RK4
with h_max = 1 ms, i.e. one RK4 step per cycle), the median over N cycles of:
  * fmpy's public API (FMU2Slave.setReal / doStep / getReal: builds ctypes arrays per call)
  * the preallocated fast path (fmu_plant.fastio.FastStepper: same fmpy-loaded functions)
  * the same fast path with the doStep call alone, and an empty loop (timer overhead)
The arm is driven by its gravity-hold torque plus a small sine so the integrator does real work.

Usage: python bench/bench_fmu.py [--cycles N] [--param NAME=VALUE ...]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

from fmu_plant.fastio import DEFAULT_INPUTS, DEFAULT_OUTPUTS, open_plant

HOLD_TORQUE = (10.9, 2.0)  # ~ r G(q0) at the default q0 = (0.3, 0.6)
STEP = 1e-3


def _inputs(k: int) -> tuple[float, ...]:
    s = math.sin(2 * math.pi * 0.5 * k * STEP)
    return (HOLD_TORQUE[0] + s, HOLD_TORQUE[1] + 0.5 * s, 0.0, 0.0, 0.0, 0.0)


def bench_plain(parameters: dict, cycles: int) -> float:
    plant = open_plant(parameters=parameters)
    fmu = plant.fmu
    in_vrs = plant.references(DEFAULT_INPUTS)
    out_vrs = plant.references(DEFAULT_OUTPUTS)
    samples = []
    t = 0.0
    clock = time.perf_counter_ns
    for k in range(cycles):
        u = _inputs(k)
        start = clock()
        fmu.setReal(in_vrs, u)
        fmu.doStep(t, STEP)
        fmu.getReal(out_vrs)
        samples.append(clock() - start)
        t += STEP
    plant.close()
    return statistics.median(samples) / 1e3


def bench_fast(parameters: dict, cycles: int, step_only: bool = False) -> float:
    plant = open_plant(parameters=parameters)
    stepper = plant.stepper()
    samples = []
    t = 0.0
    clock = time.perf_counter_ns
    for k in range(cycles):
        u = _inputs(k)
        if step_only:
            stepper.set_inputs(u)
            start = clock()
            stepper.do_step(t, STEP)
        else:
            start = clock()
            stepper.step(t, STEP, u)
        samples.append(clock() - start)
        t += STEP
    plant.close()
    return statistics.median(samples) / 1e3


def bench_empty(cycles: int) -> float:
    clock = time.perf_counter_ns
    samples = []
    for _ in range(cycles):
        start = clock()
        samples.append(clock() - start)
    return statistics.median(samples) / 1e3


def _parse_param(text: str) -> tuple[str, float]:
    name, _, value = text.partition("=")
    return name, float(value)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=20000)
    parser.add_argument("--param", action="append", default=[], type=_parse_param, metavar="NAME=VALUE")
    args = parser.parse_args()
    extra = dict(args.param)
    configurations = {
        "default (DOPRI5, rtol 1e-10, h_max 1 ms)": {**extra},
        "baseline (RK4, h_max 1 ms)": {"solver": 1, "h_max": 1e-3, **extra},
    }
    print(f"median per 1 ms cycle over {args.cycles} cycles (us)")
    print(f"{'configuration':44s} {'fmpy API':>10s} {'fast path':>10s} {'doStep':>10s}")
    for label, parameters in configurations.items():
        plain = bench_plain(parameters, args.cycles)
        fast = bench_fast(parameters, args.cycles)
        step = bench_fast(parameters, args.cycles, step_only=True)
        print(f"{label:44s} {plain:10.2f} {fast:10.2f} {step:10.2f}")
    print(f"{'timer overhead (empty loop)':44s} {bench_empty(args.cycles):10.2f}")
    print("goal: fast path <= 5 us per cycle")


if __name__ == "__main__":
    main()
