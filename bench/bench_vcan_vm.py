"""Lockstep over real SocketCAN vcan0 beside udp_multicast, both in the same QEMU VM (issue 10).

This kernel has no CAN, so vcan0 exists only inside the project's VM (tools/vcan_vm.py: TCG
emulation, far slower than the host). Absolute figures there say little; the ratio does: the
same paper scenario, lockstep, the same two processes, once over python-can's ``socketcan``
interface on vcan0 and once over ``udp_multicast`` on the VM's loopback, back to back in one boot.
Prints RTF and per-host CPU beyond physics for each, and vcan0 / udp. No asserts.

Run: ``.venv/bin/python bench/bench_vcan_vm.py [--duration 1.0]`` (boot + runs ≈ 3-6 min).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_bridge  # noqa: E402 - sibling script: run_transported

MARK = "BENCH_VCAN_VM "


def inside(duration_s: float) -> None:
    """In the VM (root, own kernel, only lo): multicast on lo, then the two runs."""
    subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
    subprocess.run(["ip", "route", "replace", "224.0.0.0/4", "dev", "lo"], check=True)
    figures = {}
    for label, overrides in (
        ("vcan0", {"transport.kind": "socketcan", "transport.channel": "vcan0"}),
        ("udp_multicast", {"transport.kind": "udp_multicast"}),
    ):
        summary = bench_bridge.run_transported({**overrides, "timing.duration_s": duration_s}, timeout=1800)
        budget = summary.get("cycle_budget") or {}
        figures[label] = {
            "rtf": summary.get("real_time_factor"),
            "cycles": summary.get("cycles_completed"),
            "failure": summary.get("bench_failure"),
            "cpu_beyond_physics_us": {
                host: part["cpu_beyond_physics_us"]["p50"] for host, part in budget.items() if part
            },
        }
    print(MARK + json.dumps(figures), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=1.0, help="simulated s of each run")
    parser.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.inside:
        inside(args.duration)
        return
    sys.path.insert(0, str(ROOT / "tools"))
    import vcan_vm

    run = vcan_vm.run_in_vm(
        [sys.executable, str(Path(__file__).resolve()), "--inside", "--duration", str(args.duration)],
        timeout_s=2400,
        cwd=ROOT,
    )
    lines = [line for line in run.output.splitlines() if line.startswith(MARK)]
    if run.exit_code != 0 or not lines:
        print(f"VM run failed (exit {run.exit_code}):\n{run.output[-3000:]}")
        sys.exit(1)
    figures = json.loads(lines[-1][len(MARK) :])
    where = f"in the QEMU (TCG) VM (boot {run.boot_s:.0f} s)"
    print(f"paper scenario, lockstep, {args.duration:g} s simulated, {where}")
    for label, row in figures.items():
        rtf = row["rtf"] or 0.0
        cpu = ", ".join(f"{host} {value:.0f}" for host, value in row["cpu_beyond_physics_us"].items())
        failure = f"  FAILED: {row['failure']}" if row["failure"] else ""
        print(f"  {label:14s} RTF {rtf:.4f}   CPU beyond physics p50 (us): {cpu}{failure}")
    vcan, udp = (figures[k]["rtf"] or 0.0 for k in ("vcan0", "udp_multicast"))
    print(f"  vcan0 / udp_multicast RTF: {vcan / udp:.2f}" if udp else "  no udp_multicast figure")


if __name__ == "__main__":
    main()
