"""Per drive profile, in one run (issue 23's closing figures; no asserts):

* bus load of the paper scenario's frames (2 joints, 1 kHz, 1 Mbit/s, worst-case stuffing) and the
  fastest rate the bus carries them at;
* lockstep real-time factor in process and over Zenoh (two processes);
* realtime for ``--realtime-seconds`` over Zenoh: deadline misses, release lateness p99, command
  latency p99, commands lost and late.

Each profile's figures are printed beside the ``fjr`` profile's, measured in the same run, in the
order fjr, then each other profile (so a change in the machine's speed shows as a change in fjr's).
Every run is a real ``run_scenario`` (``fjr run``'s code path) in a child interpreter
(bench/bench_bridge.py's harness). The mit profile runs with ``drive.mit.position_rad = 25`` (the
paper plant's motor angle does not fit ±12.5 rad; docs/profiles.md#mit).

Run: ``.venv/bin/python bench/bench_profiles.py [--duration 3] [--realtime-seconds 60]``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_bridge

#: Label -> the scenario overrides of that profile's runs (cia402-eds: the EDS's own PDO mapping).
PROFILE_SETS: dict[str, dict[str, Any]] = {
    "fjr": {"drive.profile": "fjr"},
    "odrive": {"drive.profile": "odrive"},
    "cia402": {"drive.profile": "cia402"},
    "cia402-eds": {"drive.profile": "cia402", "drive.cia402.pdo_mapping": "eds"},
    "mit": {"drive.profile": "mit", "drive.mit.position_rad": 25.0},
}


def bus_load(profile: str) -> tuple[float, float]:
    from bridge.protocol.profiles import get_profile
    from bridge.scenario import load_scenario

    scenario = load_scenario(bench_bridge.PAPER).with_overrides(**PROFILE_SETS[profile])
    load = get_profile(scenario.drive.profile).bus_load(scenario)
    return load.percent, load.percent_without_stuffing, load.fastest_rate_hz


def in_process_rtf(profile: str, duration_s: float) -> dict[str, Any]:
    summary = bench_bridge.run_transported(
        {
            **PROFILE_SETS[profile],
            "transport.kind": "inprocess",
            "timing.mode": "lockstep",
            "timing.duration_s": duration_s,
            "outputs.bus_log": False,
        }
    )
    return {"real_time_factor": summary["real_time_factor"] or 0.0, "failure": summary["bench_failure"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=3.0, help="simulated seconds per lockstep run")
    parser.add_argument("--realtime-seconds", type=float, default=60.0, help="each realtime run (0: skip)")
    parser.add_argument(
        "--profiles", default="fjr,odrive,cia402,cia402-eds,mit", help="comma-separated, fjr first"
    )
    args = parser.parse_args()
    profiles = args.profiles.split(",")
    print("per profile: paper scenario, 2 joints, 1 kHz, 1 Mbit/s", flush=True)
    for profile in profiles:
        percent, nominal, fastest = bus_load(profile)
        print(
            f"  {profile:<10} bus load {percent:6.2f} % ({nominal:6.2f} % without stuffing)   "
            f"fastest rate {fastest:7.0f} Hz",
            flush=True,
        )
    print(f"lockstep real-time factor ({args.duration:g} s simulated)", flush=True)
    for profile in profiles:
        bench_bridge.COMMON_OVERRIDES.clear()  # (the runs before set another profile's options)
        inproc = in_process_rtf(profile, args.duration)
        bench_bridge.COMMON_OVERRIDES.update(PROFILE_SETS[profile])
        zenoh = bench_bridge.lockstep("zenoh", args.duration, None, False)
        failed = " ".join(f"FAILED ({r['failure']})" for r in (inproc, zenoh) if r.get("failure"))
        print(
            f"  {profile:<10} in process RTF {inproc['real_time_factor']:6.2f}   "
            f"over Zenoh RTF {zenoh['real_time_factor']:6.2f}  {failed}",
            flush=True,
        )
    if args.realtime_seconds > 0:
        print(f"realtime over Zenoh, {args.realtime_seconds:g} s each", flush=True)
        for profile in profiles:
            bench_bridge.COMMON_OVERRIDES.clear()
            bench_bridge.COMMON_OVERRIDES.update(PROFILE_SETS[profile])
            bench_bridge.print_realtime(
                profile, bench_bridge.realtime("zenoh", args.realtime_seconds, None, False)
            )


if __name__ == "__main__":
    main()
