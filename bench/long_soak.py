"""Soak (issue 9): a long realtime run at 1 kHz, memory sampled every second, Ctrl-C at the end.

Starts ``fjr run scenarios/paper.toml --mode realtime`` in its own process group for longer than
``--minutes``, samples the resident memory (VmRSS) of the orchestrator and of both hosts once a
second, sends SIGINT to the group after ``--minutes`` (as a terminal's Ctrl-C does) and checks that
every file is complete. Prints the growth of each process after the first minute (goal: flat
within 5 MB, issue 21) beside its RSS at one minute, the baseline measured in the same run.

Run: ``.venv/bin/python bench/long_soak.py [--minutes 10]``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
GOAL_MB = 5.0  # issue 21: a host grows at most 5 MB in 10 min (19 MB before the histograms)


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def children(parent: int) -> dict[str, int]:
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == parent:
            for role in ("drive", "controller"):
                if f"bridge.hosts.{role}_process" in cmdline:
                    found[role] = int(entry.name)
    return found


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--step", type=float, default=0.001, help="control period (s); 0.001 = 1 kHz")
    args = parser.parse_args()
    seconds = args.minutes * 60.0
    from bridge.results.records import read_csv

    with tempfile.TemporaryDirectory(prefix="fjr-soak-") as out:
        scenario = Path(out) / "soak.toml"
        text = (ROOT / "scenarios" / "paper.toml").read_text()
        scenario.write_text(text.replace("step_s = 0.001", f"step_s = {args.step!r}"))
        command = [
            sys.executable,
            "-m",
            "bridge.cli",
            "run",
            str(scenario),
            "--mode",
            "realtime",
            "--duration",
            str(seconds + 120),
            "--out",
            out,
            "--no-progress",
        ]
        process = subprocess.Popen(
            command,
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        samples: dict[str, list[tuple[float, float]]] = {"orchestrator": [], "drive": [], "controller": []}
        started = time.monotonic()
        pids: dict[str, int] = {}
        while (elapsed := time.monotonic() - started) < seconds and process.poll() is None:
            pids = {"orchestrator": process.pid, **children(process.pid)} if len(pids) < 3 else pids
            for role, pid in pids.items():
                value = rss_mb(pid)
                if value is not None:
                    samples[role].append((elapsed, value))
            time.sleep(1.0)
        ran_s = time.monotonic() - started
        early = process.poll() is not None
        if not early:
            os.killpg(process.pid, signal.SIGINT)
        _stdout, stderr = process.communicate(timeout=120)
        summary = json.loads((Path(out) / "summary.json").read_text())
        how = "ended by itself" if early else "then SIGINT to the group"
        print(
            f"soak: realtime at {1 / args.step:g} Hz for {ran_s:.0f} s of {seconds:.0f} s, {how}: "
            f"exit {process.returncode}"
        )
        print(f"  last line: {stderr.strip().splitlines()[-1] if stderr.strip() else ''}")
        for role, series in samples.items():
            at_minute = next((v for t, v in series if t >= 60.0), series[0][1] if series else float("nan"))
            after = [v for t, v in series if t >= 60.0] or [at_minute]
            end = series[-1][1] if series else float("nan")
            if not series:
                continue
            print(
                f"  {role:<12} RSS at 1 min {at_minute:7.1f} MB, max after {max(after):7.1f} MB, "
                f"end {end:7.1f} MB: growth {max(after) - at_minute:+.1f} MB (goal ≤ {GOAL_MB:g} MB)"
            )
        cycles = summary["cycles_completed"]
        plant_rows = len(read_csv(Path(out) / "plant.csv")[1])
        ctrl_rows = len(read_csv(Path(out) / "controller.csv")[1])
        print(
            f"  files: cycles {cycles}, plant.csv rows {plant_rows}, controller.csv rows {ctrl_rows}, "
            f"bus.log {os.path.getsize(Path(out) / 'bus.log') / 1e6:.1f} MB, "
            f"processes {summary['processes']}"
        )
        print(
            f"  frames: {summary['frames']['command']}, deadline misses {summary['deadline_misses']}, "
            f"drive problems {summary['drive_problems'][:2]}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
