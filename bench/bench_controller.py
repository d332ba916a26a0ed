"""Per-step cost of the controller: BSS vs fuzzy, 2 joints, same run (prints figures; asserts nothing).

Usage: python bench/bench_controller.py [--steps N]

Both controllers get the same measurement sequence: the paper's reference with a small offset and
matching motor states of the normalised plant (the cost of step() does not depend on the plant). Each
call is timed on its own with perf_counter_ns; the two controllers are interleaved in blocks so drift of
the shared machine affects both alike. Goals: BSS median <= 10 us, BSS/fuzzy <= 0.3 (issue 10;
issue 3 asked <= 20 us).
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from controller import ControllerParams, Measurement, get_reference, make_controller


def measurements(n_steps: int, dt: float) -> list[Measurement]:
    ref = get_reference("paper_q_d")
    out = []
    for k in range(n_steps):
        t = k * dt
        q = ref.value(t) + 0.01 * np.sin(7.0 * t)
        qd = ref.first(t)
        qm = 10.0 * q + 10.0 * np.cos(q)
        qmd = (10.0 - 10.0 * np.sin(q)) * qd
        out.append(Measurement(q, qd, qm, qmd))
    return out


def time_steps(controller, sequence: list[Measurement], dt: float, start: int, out: list[int]) -> None:
    step = controller.step
    clock = time.perf_counter_ns
    for k, m in enumerate(sequence, start):
        t0 = clock()
        step(k * dt, m, dt)
        out.append(clock() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20000, help="timed steps per controller")
    parser.add_argument("--block", type=int, default=1000, help="steps per interleaved block")
    args = parser.parse_args()
    dt = 1e-3
    sequence = measurements(args.steps, dt)
    controllers = {
        "bss": make_controller(ControllerParams(approximator="bss")),  # compiled where built
        "bss-python": make_controller(ControllerParams(approximator="bss"), native=False),
        "fuzzy": make_controller(ControllerParams(approximator="fuzzy")),  # Python (numpy)
    }
    timings: dict[str, list[int]] = {name: [] for name in controllers}
    # warm-up (first call initialises the filters and computes the transition matrix)
    for c in controllers.values():
        time_steps(c, sequence[:200], dt, 0, [])
        c.reset()
    for start in range(0, args.steps, args.block):
        block = sequence[start : start + args.block]
        for name, c in controllers.items():
            time_steps(c, block, dt, start, timings[name])

    print(
        f"controller.step() cost, n_joint = 2, {args.steps} steps each, {platform.python_implementation()} "
        f"{platform.python_version()}, numpy {np.__version__}"
    )
    stats = {}
    for name, c in controllers.items():
        us = np.array(timings[name]) / 1000.0
        stats[name] = (np.median(us), np.percentile(us, 99))
        print(
            f"  {name:10s} ({c.implementation:6s}): median {stats[name][0]:6.2f} us   p99 "
            f"{stats[name][1]:6.2f} us   adaptive weights {c.adaptive_parameter_count}"
        )
    ratio_median = stats["bss"][0] / stats["fuzzy"][0]
    ratio_p99 = stats["bss"][1] / stats["fuzzy"][1]
    like_for_like = stats["bss-python"][0] / stats["fuzzy"][0]
    print(f"  BSS/fuzzy as run: median {ratio_median:.2f}   p99 {ratio_p99:.2f}")
    print(f"  BSS/fuzzy both in Python (like for like): median {like_for_like:.2f}")
    print(
        f"  goal: BSS median <= 10 us -> {'met' if stats['bss'][0] <= 10.0 else 'NOT met'}; "
        f"BSS/fuzzy <= 0.3 -> {'met' if ratio_median <= 0.3 else 'NOT met'} as run, "
        f"{'met' if like_for_like <= 0.3 else 'NOT met'} like for like"
    )


if __name__ == "__main__":
    main()
