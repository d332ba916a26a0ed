"""Realtime reliability (issue 9): the README's realtime command N times in a row per transport.

``fjr run scenarios/paper.toml --mode realtime`` (20 s at 1 kHz) is run ``--runs`` times on each
transport — Zenoh on loopback (the default) and python-can ``udp_multicast`` between two processes
in a network namespace this script creates (needs root; skipped with the reason otherwise). Each
run is classified by its own verdict: clean = exit 0; otherwise the exit code and the one line the
run printed. Printed beside the figures, measured in the same run: the machine's load average and
the wake-up floor of this machine (p50/p99 lateness of 1 ms sleeps of a lone Python process), the
floor any 1 kHz loop here stands on.

Run: ``.venv/bin/python bench/long_realtime_repeat.py [--runs 20] [--duration 20]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
from bench_bridge import SkippedError, network_namespace  # noqa: E402

FJR = [sys.executable, "-m", "bridge.cli"]


def wake_floor(samples: int = 2000) -> tuple[float, float]:
    """p50 and p99 lateness (µs) of ``time.sleep(0.001)`` in this process: the machine's floor."""
    late = []
    for _ in range(samples):
        start = time.perf_counter()
        time.sleep(0.001)
        late.append((time.perf_counter() - start - 0.001) * 1e6)
    late.sort()
    return late[len(late) // 2], late[int(0.99 * len(late)) - 1]


def one_run(transport: str, duration_s: float, netns: str | None) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="fjr-rt-") as out:
        command = [
            *FJR,
            "run",
            str(ROOT / "scenarios" / "paper.toml"),
            "--mode",
            "realtime",
            "--duration",
            str(duration_s),
            "--transport",
            transport,
            "--out",
            out,
            "--no-progress",
        ]
        if netns is not None:
            command = ["ip", "netns", "exec", netns, *command]
        result = subprocess.run(
            command, capture_output=True, text=True, timeout=duration_s + 180, check=False, cwd=ROOT
        )
        lines = result.stderr.strip().splitlines()
        record: dict[str, Any] = {"exit": result.returncode, "line": lines[-1] if lines else ""}
        summary_path = Path(out) / "summary.json"
        if summary_path.is_file():
            summary = json.loads(summary_path.read_text())
            commands = summary["frames"]["command"]
            record.update(
                late_pct=100.0 * commands["late"] / max(1, commands["received"]),
                stale=commands["stale"],
                lost=commands["lost"],
                misses=summary["deadline_misses"],
                p99_us=(summary["latency_us"] or {}).get("p99"),
                trips=summary["watchdog_trips"],
            )
        return record


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--transports", nargs="+", default=["zenoh", "udp_multicast"])
    args = parser.parse_args()
    p50, p99 = wake_floor()
    print(
        f"floor: 1 ms sleep wakes late by p50 {p50:.0f} µs, p99 {p99:.0f} µs; load average {os.getloadavg()}"
    )
    for transport in args.transports:
        try:
            if transport == "udp_multicast":
                with network_namespace() as netns:
                    records = [one_run(transport, args.duration, netns) for _ in range(args.runs)]
            else:
                records = [one_run(transport, args.duration, None) for _ in range(args.runs)]
        except SkippedError as exc:
            print(f"{transport}: skipped ({exc})")
            continue
        clean = sum(1 for r in records if r["exit"] == 0)
        codes = dict(Counter(r["exit"] for r in records))
        print(f"\n{transport}: {clean} / {len(records)} runs clean (exit 0); exit codes {codes}")
        print("  run exit  late%  stale  lost  misses  p99 µs  trips  line")
        for i, r in enumerate(records, 1):
            p99_text = f"{r['p99_us']:.0f}" if r.get("p99_us") is not None else "–"
            print(
                f"  {i:3d} {r['exit']:4d} {r.get('late_pct', float('nan')):6.2f} {r.get('stale', 0):6d} "
                f"{r.get('lost', 0):5d} {r.get('misses', 0):7d} {p99_text:>7} {r.get('trips', 0):6d}  "
                f"{r['line'][:90]}"
            )
        print(f"  load average after: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
