"""How much loss does the paper's controller tolerate on this plant? (issue 12's robustness curve)

The paper scenario (20 s, in process, lockstep) with seeded command loss: Bernoulli at rising
rates, and Gilbert–Elliott bursts of rising mean length at a fixed mean loss. Prints, per point,
the max tracking error after 5 s (both joints), the watchdog trips and the exit code, and draws
docs/figures/fault_tolerance.png. Each point is a real ``run_scenario`` (``fjr run``'s path).

Run: ``.venv/bin/python bench/sweep_faults.py [--duration 20] [--seed 1] [--plot PATH]``.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RATES = (0.0, 1.0, 2.0, 5.0, 10.0, 20.0, 30.0, 50.0)
BURSTS = (1.0, 2.0, 5.0, 10.0, 20.0, 40.0)  # mean burst length (cycles) at BURST_LOSS
BURST_LOSS = 5.0  # percent of commands lost in the burst series


def run(rule: dict[str, Any] | None, duration: float, seed: int) -> dict[str, Any]:
    from bridge.run import run_scenario
    from bridge.scenario import SCENARIO_DIR, load_scenario

    overrides: dict[str, Any] = {
        "transport.kind": "inprocess",
        "timing.duration_s": duration,
        "outputs.plots": False,
        "faults": {"seed": seed, "rule": [rule] if rule else []},
    }
    scenario = load_scenario(SCENARIO_DIR / "paper.toml").with_overrides(**overrides)
    with tempfile.TemporaryDirectory() as folder:
        outcome = run_scenario(scenario, Path(folder), show_progress=False)
        summary = dict(outcome.summary)
    errors = (summary.get("tracking") or {}).get("max_error_after_5s_rad") or [float("nan")] * 2
    return {"exit": outcome.exit_code, "error": max(errors), "trips": summary.get("watchdog_trips", 0),
            "lost": summary["frames"]["command"]["lost"]}


def gemodel_for(mean_burst: float, loss_percent: float) -> list[float]:
    """[p, r, 1-h, 1-k] (percent) with bursts of mean length ``mean_burst`` (1-h = 100, 1-k = 0)
    and a stationary loss of ``loss_percent``: r = 1/mean, p/(p+r) = loss."""
    r = 1.0 / mean_burst
    loss = loss_percent / 100.0
    p = loss * r / (1.0 - loss)
    return [100.0 * p, 100.0 * r, 100.0, 0.0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--plot", type=Path, default=ROOT / "docs" / "figures" / "fault_tolerance.png")
    args = parser.parse_args()
    bernoulli = []
    print("Bernoulli command loss: percent | max error after 5 s (rad) | watchdog trips | exit")
    for rate in RATES:
        point = run({"stream": "command", "loss": rate} if rate else None, args.duration, args.seed)
        bernoulli.append(point)
        print(f"  {rate:5.1f} % | {point['error']:.6f} | {point['trips']} | {point['exit']}")
    bursts = []
    print(f"Gilbert-Elliott bursts at {BURST_LOSS:g} % loss: mean burst (cycles) | max error | trips | exit")
    for mean in BURSTS:
        rule = {"stream": "command", "gemodel": gemodel_for(mean, BURST_LOSS)}
        point = run(rule, args.duration, args.seed)
        bursts.append(point)
        print(f"  {mean:5.1f} | {point['error']:.6f} | {point['trips']} | {point['exit']}")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    for axis, xs, points, label in (
        (left, RATES, bernoulli, "commands lost at random (%)"),
        (right, BURSTS, bursts, f"mean burst length (cycles), {BURST_LOSS:g} % lost"),
    ):
        axis.plot(xs, [p["error"] for p in points], "o-", label="max |e| after 5 s (rad)")
        axis.set_xlabel(label)
        axis.set_ylabel("max tracking error after 5 s (rad)")
        axis.grid(True, alpha=0.3)
        axis.set_ylim(0, max(0.05, 1.1 * max(p["error"] for p in points)))  # no zoom into the noise
        twin = axis.twinx()
        twin.bar(xs, [p["trips"] for p in points], width=0.6 if axis is left else 0.8, alpha=0.3, color="red")
        twin.set_ylim(0, max(1, max(p["trips"] for p in points) + 1))
        twin.set_ylabel("watchdog trips", color="red")
    figure.suptitle(f"paper scenario, {args.duration:g} s in process, seeded command loss (seed {args.seed})")
    figure.tight_layout()
    args.plot.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(args.plot, dpi=110)
    print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
