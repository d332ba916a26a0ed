"""Replay speed (issue 26's closing figure; no asserts): cycles per second of ``fjr replay`` beside
the in-process run of the same scenario (``--transport inprocess``: plant, drives and controller in
one loop, values handed over), measured in the same session, the two alternated.

* The record: one lockstep run of the scenario over Zenoh (two host processes), made first.
* In-process run: ``run_scenario`` with ``transport.kind = "inprocess"``; its rate is the lockstep
  loop's (``real_time_factor`` / ``step_s``: cycles per second of the loop, start-up, plots and the
  merge of the records excluded).
* Replay, the same way: ``replay_frames`` (the loop; ``replay.json`` ``cycles_per_s``), and the loop
  with the record's reading (parsing ``controller_bus.log``), both in this process; the controller
  side alone on the recorded frames (``on_frame`` and nothing else: the ceiling of a replay through
  the host's own code); and the whole
  ``fjr replay`` command (a fresh interpreter: imports, reading, loop, replay.csv) beside the whole
  ``fjr run --transport inprocess`` command, wall clock.

The goal is replay ≥ 2 × the in-process run. Run:
``.venv/bin/python bench/bench_replay.py [--duration 20] [--repeat 3] [--profile fjr]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bridge.replay import load_source, replay_frames
from bridge.run import run_scenario
from bridge.scenario import load_scenario

FJR = [sys.executable, "-m", "bridge.cli"]
QUIET = {"outputs.plots": False, "outputs.mcap": False}


def _scenario(duration_s: float, profile: str, **overrides: object):
    sets = {"timing.duration_s": duration_s, "drive.profile": profile, **QUIET, **overrides}
    if profile == "mit":
        sets["drive.mit.position_rad"] = 25.0
    return load_scenario("paper").with_overrides(**sets)


def in_process(duration_s: float, profile: str, out: Path) -> float:
    """Cycles per second of the in-process lockstep loop."""
    scenario = _scenario(duration_s, profile, **{"transport.kind": "inprocess"})
    outcome = run_scenario(scenario, out, show_progress=False)
    if outcome.exit_code != 0:
        raise SystemExit(f"in-process run failed: {outcome.message}")
    return float(outcome.summary["real_time_factor"]) / scenario.timing.step_s


def replay_rates(folder: Path) -> tuple[float, float, int]:
    """(loop cycles/s, reading + loop cycles/s, cycles) of a replay in this process."""
    started = time.perf_counter()
    source = load_source(folder)
    read_s = time.perf_counter() - started
    result = replay_frames(
        source.scenario, source.record, native=source.native, clock_offset_s=source.clock_offset_s
    )
    if result.first_difference is not None or result.commands_compared == 0:
        raise SystemExit(f"replay of {folder} did not reproduce the run: {result.first_difference}")
    return result.cycles / result.loop_s, result.cycles / (result.loop_s + read_s), result.cycles


def side_alone(folder: Path) -> float:
    """Cycles per second of the controller side alone on the record's received frames: on_frame
    and nothing else (no comparison, no reading) — what any replay through the host's own code
    costs at least, the ceiling of this design."""
    import gc

    from bridge.cycle.assembly import make_controller_side
    from bridge.replay import _NoBudget

    source = load_source(folder)
    record = source.record
    received = [
        (f, s - source.clock_offset_s)
        for f, s, r in zip(record.frames, record.stamps, record.received, strict=True)
        if r
    ]
    side = make_controller_side(source.scenario, native=source.native)
    side.budget = _NoBudget()
    side.startup_frames()
    on_frame = side.on_frame
    gc.disable()
    try:
        started = time.perf_counter()
        for frame, stamp in received:
            on_frame(frame, stamp)
        elapsed = time.perf_counter() - started
    finally:
        gc.enable()
    return side.cycles_done / elapsed


def command_s(*args: str) -> float:
    started = time.perf_counter()
    result = subprocess.run([*FJR, *args], capture_output=True, text=True, check=False)
    if result.returncode != 0:
        raise SystemExit(f"fjr {' '.join(args)}: exit {result.returncode}: {result.stderr}")
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0, help="simulated seconds of the scenario")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument(
        "--profile", default="fjr", help="drive profile of the runs (fjr, odrive, cia402, mit)"
    )
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-replay-") as tmp:
        root = Path(tmp)
        record = root / "record"
        sets = [f"--set=timing.duration_s={args.duration}", f"--set=drive.profile={args.profile}",
                "--set=outputs.plots=false", "--set=outputs.mcap=false", "--no-progress"]  # fmt: skip
        if args.profile == "mit":
            sets.append("--set=drive.mit.position_rad=25.0")
        command_s("run", "paper", "--out", str(record), *sets)
        rows: dict[str, list[float]] = {
            k: [] for k in ("inprocess", "loop", "read_loop", "side", "run_cmd", "replay_cmd")
        }
        cycles = 0
        for i in range(args.repeat):
            rows["inprocess"].append(in_process(args.duration, args.profile, root / f"inproc-{i}"))
            loop, read_loop, cycles = replay_rates(record)
            rows["loop"].append(loop)
            rows["read_loop"].append(read_loop)
            rows["side"].append(side_alone(record))
            rows["run_cmd"].append(
                command_s("run", "paper", "--transport", "inprocess", "--out", str(root / f"cmd-{i}"), *sets)
            )
            rows["replay_cmd"].append(command_s("replay", str(record), "--out", str(root / f"replay-{i}")))
            print(
                f"  round {i + 1}: in-process {rows['inprocess'][-1]:,.0f} cycles/s; replay loop "
                f"{loop:,.0f}, with reading {read_loop:,.0f}; the controller side alone "
                f"{rows['side'][-1]:,.0f}; commands: fjr run --transport inprocess "
                f"{rows['run_cmd'][-1]:.2f} s, fjr replay {rows['replay_cmd'][-1]:.2f} s",
                flush=True,
            )
    median = {key: statistics.median(values) for key, values in rows.items()}
    base = median["inprocess"]
    # Each round's pair ran back to back: the ratio within a round is steadier than the ratio of
    # medians when the machine's speed drifts (it does here, by up to 2x within the hour).
    paired = [b / a for a, b in zip(rows["inprocess"], rows["read_loop"], strict=True)]
    paired_loop = [b / a for a, b in zip(rows["inprocess"], rows["loop"], strict=True)]
    report = {
        "scenario": f"paper, {args.duration:g} s, profile {args.profile}, {cycles} cycles",
        "repeat": args.repeat,
        "inprocess_cycles_per_s": base,
        "replay_loop_cycles_per_s": median["loop"],
        "replay_with_reading_cycles_per_s": median["read_loop"],
        "ratio_loop": median["loop"] / base,
        "ratio_with_reading": median["read_loop"] / base,
        "controller_side_alone_cycles_per_s": median["side"],
        "ratio_ceiling_side_alone": median["side"] / base,
        "fjr_run_inprocess_s": median["run_cmd"],
        "fjr_replay_s": median["replay_cmd"],
        "ratio_commands": median["run_cmd"] / median["replay_cmd"],
        "ratio_with_reading_per_round": paired,
        "ratio_loop_per_round": paired_loop,
        "median_of_round_ratios_with_reading": statistics.median(paired),
        "median_of_round_ratios_loop": statistics.median(paired_loop),
        "goal": "replay >= 2x the in-process run",
    }
    print(json.dumps(report, indent=2))
    print(
        f"replay {median['read_loop']:,.0f} cycles/s with reading ({median['loop']:,.0f} the loop alone) "
        f"beside the in-process run's {base:,.0f}: {report['ratio_with_reading']:.2f}x "
        f"({report['ratio_loop']:.2f}x); per round {statistics.median(paired):.2f}x "
        f"({statistics.median(paired_loop):.2f}x); whole commands {report['ratio_commands']:.2f}x "
        "(goal >= 2x)"
    )


if __name__ == "__main__":
    main()
