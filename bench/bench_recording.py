"""What run.mcap and the live view cost (issue 25's closing figures; no asserts), each beside the
same runs without them, measured in the same session, the settings alternated:

* lockstep real-time factor of the paper scenario in process (``--transport inprocess``) and over
  Zenoh (two host processes), ``outputs.mcap`` on vs off: the ratio is the goal (≥ 90 %);
* the recording's size per simulated second beside bus.log + bus.blf + the CSVs of the same run;
* realtime at 1 kHz over Zenoh for ``--realtime-seconds``: with ``--live`` and a WebSocket client
  subscribed to every channel (reading all the time, in this process), and without ``--live``:
  deadline misses, commands late, command latency p99, commands lost; the live view's sent/dropped.

Every run is a real ``run_scenario`` (bench/bench_bridge.py's harness, or ``fjr run`` itself for the
live runs). Run: ``.venv/bin/python bench/bench_recording.py [--duration 10] [--repeat 3]
[--realtime-seconds 60]``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_bridge

FILES = ("bus.log", "bus.blf", "plant.csv", "controller.csv", "timeseries.csv")


def lockstep(transport: str, duration_s: float, mcap: bool) -> dict[str, Any]:
    bench_bridge.COMMON_OVERRIDES.clear()
    bench_bridge.COMMON_OVERRIDES["outputs.mcap"] = mcap
    summary = bench_bridge.run_transported(
        {"transport.kind": transport, "timing.mode": "lockstep", "timing.duration_s": duration_s}
    )
    files = summary.get("files") or {}
    return {
        "rtf": summary["real_time_factor"] or 0.0,
        "failure": summary["bench_failure"],
        "bytes": {name: (files.get(name) or {}).get("bytes") for name in (*FILES, "run.mcap")},
        "wall_s": summary.get("wall_s"),
    }


async def _client(url: str, stop: asyncio.Event) -> dict[str, int]:
    """Subscribes to every channel the server advertises and reads until the server goes."""
    import websockets

    counts = {"messages": 0, "bytes": 0, "channels": 0}
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None) as socket:
        subscribed: set[int] = set()
        while True:
            try:
                frame = await socket.recv()
            except websockets.ConnectionClosed:
                return counts
            if isinstance(frame, str):
                message = json.loads(frame)
                if message.get("op") == "advertise":
                    new = [c["id"] for c in message["channels"] if c["id"] not in subscribed]
                    subscribed.update(new)
                    counts["channels"] = len(subscribed)
                    if new:
                        subscriptions = [{"id": c, "channelId": c} for c in new]
                        await socket.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
            elif frame[0] == 0x01:
                counts["messages"] += 1
                counts["bytes"] += len(frame)


def realtime(seconds: float, live: bool) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="fjr-bench-live-") as tmp:
        command = [
            sys.executable, "-m", "bridge.cli", "run", str(bench_bridge.PAPER), "--mode", "realtime",
            "--duration", str(seconds), "--out", tmp, "--no-progress", "--set", "outputs.plots=false",
            *(["--live", "127.0.0.1:0"] if live else []),
        ]  # fmt: skip
        process = subprocess.Popen(
            command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=bench_bridge.ROOT
        )
        client: dict[str, int] | None = None
        if live:
            line = process.stdout.readline() if process.stdout else ""
            if " at ws://" not in line:
                process.kill()
                raise RuntimeError(f"no live view: {line}{process.stderr.read() if process.stderr else ''}")
            client = asyncio.run(_client(line.split(" at ")[1].split()[0], asyncio.Event()))
        _out, err = process.communicate(timeout=seconds * 3 + 120)
        summary = json.loads((Path(tmp) / "summary.json").read_text())
    cycles = summary["cycles_completed"]
    command_frames = summary["frames"]["command"]
    return {
        "cycles": cycles,
        "misses_percent": 100.0 * summary["deadline_misses"] / cycles if cycles else None,
        "late_percent": 100.0 * command_frames["late"] / max(1, command_frames["received"]),
        "p99_us": summary["latency_us"]["p99"],
        "lost": command_frames["lost"],
        "live": summary.get("live"),
        "client": client,
        "failure": None if process.returncode == 0 else f"exit {process.returncode}: {err.strip()[-200:]}",
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--duration", type=float, default=10.0, help="simulated seconds per lockstep run")
    parser.add_argument("--repeat", type=int, default=3, help="lockstep runs per setting (alternated)")
    parser.add_argument("--realtime-seconds", type=float, default=60.0, help="each realtime run (0: skip)")
    args = parser.parse_args()
    heading = f"lockstep real-time factor, paper scenario, {args.duration:g} s simulated"
    print(f"{heading}, median of {args.repeat}", flush=True)
    sizes: dict[str, Any] = {}
    for transport in ("inprocess", "zenoh"):
        results: dict[bool, list[float]] = {True: [], False: []}
        for _ in range(args.repeat):
            for mcap in (False, True):
                result = lockstep(transport, args.duration, mcap)
                if result["failure"]:
                    print(f"  {transport} mcap={mcap}: RUN FAILED ({result['failure']})", flush=True)
                results[mcap].append(result["rtf"])
                if mcap:
                    sizes[transport] = result["bytes"]
        off, on = statistics.median(results[False]), statistics.median(results[True])
        print(
            f"  {transport:<10} MCAP off {off:6.2f}  on {on:6.2f}  on/off {100 * on / off:5.1f} %  "
            f"(off {[round(v, 2) for v in results[False]]}, on {[round(v, 2) for v in results[True]]})",
            flush=True,
        )
    print(f"size per simulated second ({args.duration:g} s runs)")
    for transport, sized in sizes.items():
        others = {name: value for name, value in sized.items() if name != "run.mcap" and value}
        print(
            f"  {transport:<10} run.mcap {sized['run.mcap'] / args.duration / 1e6:6.3f} MB/s beside "
            f"{' + '.join(others)} = {sum(others.values()) / args.duration / 1e6:6.3f} MB/s",
            flush=True,
        )
    if args.realtime_seconds > 0:
        print(f"realtime at 1 kHz over Zenoh, {args.realtime_seconds:g} s each: misses / late / p99 / lost")
        for live in (False, True):
            started = time.monotonic()
            result = realtime(args.realtime_seconds, live)
            label = "with --live and a client" if live else "without --live"
            print(
                f"  {label:<26} {result['misses_percent']:.3f} % / {result['late_percent']:.3f} % / "
                f"{result['p99_us']:.0f} us / {result['lost']}  ({result['cycles']} cycles, "
                f"{time.monotonic() - started:.0f} s wall)",
                flush=True,
            )
            if live:
                print(f"  {'':<26} live view {result['live']}; client got {result['client']}", flush=True)
            if result["failure"]:
                print(f"  {'':<26} RUN FAILED ({result['failure']})", flush=True)


if __name__ == "__main__":
    main()
