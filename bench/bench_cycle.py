"""Issue 10's figures, each beside its goal and the floors of this machine, measured in one run.

Floors (no bridge code on the path):

* UDP ping-pong of 8 bytes between two Python processes on 127.0.0.1, both blocking in ``recv``
  and both spinning on a non-blocking socket (plain ``socket``, no python-can);
* Zenoh ping-pong of one frame through two ``ZenohTransport`` sessions (bench_zenoh.zenoh_ping);
* the physics-only loop: FMU fast-path step + BSS controller step, nothing else (RTF bound);
* a Python 1 kHz wake-up loop: absolute-time ``sleep`` to each millisecond, lateness p50/p99.

Figures: ``--transport inprocess`` RTF; two-process lockstep RTF over udp_multicast (network
namespace, needs root) and Zenoh; realtime at 1 kHz over both (misses, late, latency p99, lost);
CPU per cycle beyond physics per host (summary.json's ``cycle_budget``); BSS step median and
BSS / fuzzy. Prints; no asserts (timing on shared machines is noisy: see docs/performance.md).

Run: ``.venv/bin/python bench/bench_cycle.py [--duration 3] [--realtime-seconds 60]``.
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_bridge  # sibling scripts: the shared run helpers
import bench_controller
import bench_zenoh

PAYLOAD = bytes(range(8))


# ---- floors ----------------------------------------------------------------------------------------
def _udp_echo(port: int, count: int, spin: bool) -> None:
    """The echo side (child): answer ``count`` datagrams on 127.0.0.1:port."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.setblocking(not spin)
    sock.settimeout(None if not spin else 0.0)
    for _ in range(count):
        while True:
            try:
                data, peer = sock.recvfrom(64)
                break
            except BlockingIOError:
                continue
        sock.sendto(data, peer)


def can_frame_costs(count: int = 3000) -> None:
    """(child, in a netns) python-can udp_multicast: the library's own CPU per frame sent and per
    frame received when it is already there; prints one JSON line."""
    import json

    import can

    bus_a = can.Bus(interface="udp_multicast", channel="239.74.163.2", port=43113, receive_own_messages=False)
    bus_b = can.Bus(interface="udp_multicast", channel="239.74.163.2", port=43113, receive_own_messages=False)
    message = can.Message(arbitration_id=0x101, data=PAYLOAD, is_extended_id=False)
    sends, receives = [], []
    try:
        for _ in range(count):
            start = time.perf_counter()
            bus_a.send(message)
            sends.append(time.perf_counter() - start)
            # Loopback delivers inside send(): the frame is there, recv(0) measures the library alone
            # (no sleep between: a sleeping vCPU wakes cold and would be measured too).
            start = time.perf_counter()
            received = bus_b.recv(0.0)
            receives.append(time.perf_counter() - start)
            if received is None and bus_b.recv(1.0) is None:
                raise RuntimeError("udp_multicast frame did not arrive")
    finally:
        bus_a.shutdown()
        bus_b.shutdown()
    costs = {"send_us": statistics.median(sends) * 1e6, "recv_us": statistics.median(receives) * 1e6}
    print(json.dumps(costs))


def can_costs_in(netns: str) -> dict[str, float]:
    import json

    result = subprocess.run(
        ["ip", "netns", "exec", netns, sys.executable, __file__, "--can-costs"],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    return json.loads(result.stdout.strip().splitlines()[-1])


def udp_ping(spin: bool, count: int = 3000, warmup: int = 300) -> dict[str, float]:
    """Round trip of 8 bytes between this process and an echo child on 127.0.0.1."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    child = subprocess.Popen(
        [sys.executable, __file__, "--udp-echo", str(port), str(count + warmup), "spin" if spin else "block"]
    )
    try:
        time.sleep(2.0)  # the child imports this module first (~1 s)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.connect(("127.0.0.1", port))
        sock.setblocking(not spin)
        samples = []
        for _ in range(count + warmup):
            start = time.perf_counter()
            sock.send(PAYLOAD)
            while True:
                try:
                    sock.recv(64)
                    break
                except BlockingIOError:
                    continue
            samples.append(time.perf_counter() - start)
        return bench_zenoh.percentiles_us(samples[warmup:])
    finally:
        child.wait(timeout=10)


def physics_only(duration_s: float) -> dict[str, float]:
    """FMU fast-path step + BSS controller step per cycle, nothing else: the RTF no bridge can beat."""
    from bridge.cycle.assembly import make_plant, plant_setup
    from bridge.scenario import load_scenario
    from controller import Measurement, make_controller

    scenario = load_scenario(bench_bridge.PAPER)
    setup = plant_setup(scenario)
    plant = make_plant(scenario, setup)
    controller = make_controller(scenario.controller)
    try:
        n = scenario.n_joint
        values = plant.output_values()
        steps = round(duration_s / scenario.timing.step_s)
        dt = scenario.timing.step_s
        start = time.perf_counter()
        for k in range(steps):
            u = controller.step(
                k * dt,
                Measurement(values[0:n], values[n : 2 * n], values[2 * n : 3 * n], values[3 * n : 4 * n]),
                dt,
            )
            torques = [max(-50.0, min(50.0, float(x))) for x in u]
            plant.step(dt, torques, None, None)
            values = plant.output_values()
        wall = time.perf_counter() - start
    finally:
        plant.close()
    return {"us_per_cycle": wall / steps * 1e6, "real_time_factor": duration_s / wall}


def wake_loop(seconds: float = 2.0, period_s: float = 0.001) -> dict[str, float]:
    """A lone Python loop sleeping to each absolute millisecond: how late it wakes (µs)."""
    late = []
    t0 = time.monotonic() + period_s
    for k in range(round(seconds / period_s)):
        release = t0 + k * period_s
        remaining = release - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)
        late.append((time.monotonic() - release) * 1e6)
    late.sort()
    return {"p50": late[len(late) // 2], "p99": late[int(0.99 * len(late))]}


# ---- figures -------------------------------------------------------------------------------------
def cpu_beyond_physics(summary: dict[str, Any]) -> str:
    parts = []
    for host, budget in (summary.get("cycle_budget") or {}).items():
        if budget:
            parts.append(f"{host} {budget['cpu_beyond_physics_us']['p50']:.0f}")
    return ", ".join(parts) or "n/a"


def controller_steps() -> tuple[float, float, float]:
    """Median step (µs) of BSS as run (compiled where built), BSS in Python, and fuzzy, measured back
    to back here (bench_controller's method)."""
    from controller import ControllerParams, make_controller

    dt = 1e-3
    sequence = bench_controller.measurements(20000, dt)
    medians = []
    for kind, native in (("bss", None), ("bss", False), ("fuzzy", None)):
        controller = make_controller(ControllerParams(approximator=kind), native=native)
        out: list[int] = []
        bench_controller.time_steps(controller, sequence, dt, 0, out)
        medians.append(statistics.median(out[1000:]) / 1e3)
    return medians[0], medians[1], medians[2]


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--udp-echo":
        _udp_echo(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "spin")
        return
    if len(sys.argv) > 1 and sys.argv[1] == "--child-run":
        bench_bridge.child_run(sys.argv[2], sys.argv[3])
        return
    if len(sys.argv) > 1 and sys.argv[1] == "--can-costs":
        can_frame_costs()
        return
    if len(sys.argv) > 1 and sys.argv[1] == "--echo-child":
        bench_zenoh.echo_child(int(sys.argv[2]), int(sys.argv[3]), len(sys.argv) > 4)
        return
    if len(sys.argv) > 1 and sys.argv[1] == "--skeleton-child":
        bench_zenoh.skeleton_controller_child(int(sys.argv[2]), int(sys.argv[3]))
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=3.0, help="simulated s of each lockstep run")
    parser.add_argument("--realtime-seconds", type=float, default=60.0)
    args = parser.parse_args()
    load = os.getloadavg()
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs, load {load[0]:.2f}; paper scenario")

    print("floors:")
    block, spin = udp_ping(spin=False), udp_ping(spin=True)
    for label, rtt in (("blocking", block), ("spinning", spin)):
        figures = f"RTT p50 {rtt['p50']:.1f}, p99 {rtt['p99']:.1f} us"
        print(f"  UDP ping-pong 127.0.0.1, 2 processes, {label}: {figures}")
    zenoh_rtt = bench_zenoh.zenoh_ping(3000)
    print(
        f"  Zenoh ping-pong (ZenohTransport, 2 processes) : RTT p50 {zenoh_rtt['p50']:.0f} us, p99 "
        f"{zenoh_rtt['p99']:.0f} -> lockstep bound RTF {1e3 / zenoh_rtt['p50']:.2f}; per side: send "
        f"{zenoh_rtt['send_p50']:.1f} us, recv CPU {zenoh_rtt['recv_cpu_p50']:.1f} us"
    )
    pushed_rtt = bench_zenoh.zenoh_ping_in_receive_thread(3000)
    print(
        f"  Zenoh ping-pong, answered in zenoh's thread    : RTT p50 {pushed_rtt['p50']:.0f} us, p99 "
        f"{pushed_rtt['p99']:.0f} -> lockstep bound RTF {1e3 / pushed_rtt['p50']:.2f} (the callback "
        f"policy's floor; goal <= 1.2 x this RTT + physics: RTF >= "
        f"{1e3 / (1.2 * pushed_rtt['p50']):.2f} before physics)"
    )
    try:
        with bench_bridge.network_namespace() as netns:
            can_costs = can_costs_in(netns)
        # per cycle: the drive sends 2 feedback + Sync and receives 2 commands; the controller the reverse
        drive_can = 3 * can_costs["send_us"] + 2 * can_costs["recv_us"]
        ctrl_can = 2 * can_costs["send_us"] + 3 * can_costs["recv_us"]
        print(
            f"  python-can udp_multicast per frame: send {can_costs['send_us']:.1f} us, recv (frame there) "
            f"{can_costs['recv_us']:.1f} us -> per cycle drive {drive_can:.0f}, controller "
            f"{ctrl_can:.0f} us; lockstep RTF bound (python-can alone) {1e3 / (drive_can + ctrl_can):.1f}"
        )
    except bench_bridge.SkippedError as exc:
        print(f"  python-can udp_multicast per frame: skipped ({exc})")
    physics = physics_only(args.duration)
    print(
        f"  physics only (FMU step + BSS step)           : {physics['us_per_cycle']:.1f} us/cycle, "
        f"RTF bound {physics['real_time_factor']:.1f}"
    )
    wake = wake_loop()
    print(f"  Python 1 kHz sleep loop wake-up lateness: p50 {wake['p50']:.0f} us, p99 {wake['p99']:.0f} us")

    rows: list[tuple[str, str, str]] = []
    inprocess_rtf = sorted(  # the paper scenario as it is (20 s): the figure the goal names
        bench_bridge.run_transported({"transport.kind": "inprocess"})["real_time_factor"] for _ in range(3)
    )
    rows.append(
        (
            "--transport inprocess, RTF (median of 3)",
            ">= 30",
            f"{inprocess_rtf[1]:.2f} (runs {inprocess_rtf[0]:.1f}-{inprocess_rtf[2]:.1f})",
        )
    )
    # The product and the skeleton (transport + physics, no protocol) alternated: same machine phase.
    zenoh_runs, skeletons = [], []
    for _ in range(3):
        zenoh_runs.append(
            bench_bridge.run_transported({"transport.kind": "zenoh", "timing.duration_s": args.duration})
        )
        skeletons.append(bench_zenoh.zenoh_lockstep_skeleton(round(args.duration * 1000)))
    zenoh = sorted(zenoh_runs, key=lambda run: run["real_time_factor"])[1]
    skeleton_rtf = sorted(run["real_time_factor"] for run in skeletons)
    rows.append(
        (
            "lockstep Zenoh, RTF (median of 3)",
            ">= 4",
            f"{zenoh['real_time_factor']:.2f} (runs "
            + "/".join(f"{run['real_time_factor']:.2f}" for run in zenoh_runs)
            + ")",
        )
    )
    rows.append(
        (
            "  skeleton beside it: transport + physics only",
            "(ceiling)",
            f"{skeleton_rtf[1]:.2f} (runs "
            + "/".join(f"{run['real_time_factor']:.2f}" for run in skeletons)
            + ")",
        )
    )
    rows.append(("  CPU beyond physics p50 (us)", "<= 25 each", cpu_beyond_physics(zenoh)))
    # The skeleton's own figure is bimodal between runs here (~25 or ~50 µs): the least of its runs.
    rows.append(
        (
            "    the skeleton's, no protocol (floor, least of 3)",
            "(floor)",
            f"drive {min(run['drive_beyond_physics_p50_us'] for run in skeletons):.0f}, "
            f"controller {min(run['controller_beyond_physics_p50_us'] for run in skeletons):.0f}",
        )
    )
    try:
        with bench_bridge.network_namespace() as netns:
            udp = bench_bridge.run_transported(
                {"transport.kind": "udp_multicast", "timing.duration_s": args.duration}, netns
            )
            rows.append(("lockstep udp_multicast (netns), RTF", ">= 15", f"{udp['real_time_factor']:.2f}"))
            rows.append(("  CPU beyond physics p50 (us)", "<= 25 each", cpu_beyond_physics(udp)))
            realtime = {
                "udp_multicast": bench_bridge.run_transported(
                    {
                        "transport.kind": "udp_multicast",
                        "timing.mode": "realtime",
                        "timing.duration_s": args.realtime_seconds,
                    },
                    netns,
                    timeout=args.realtime_seconds * 3 + 120,
                )
            }
    except bench_bridge.SkippedError as exc:
        realtime = {}
        rows.append(("udp_multicast", "", f"skipped: {exc}"))
    realtime["zenoh"] = bench_bridge.run_transported(
        {"transport.kind": "zenoh", "timing.mode": "realtime", "timing.duration_s": args.realtime_seconds},
        timeout=args.realtime_seconds * 3 + 120,
    )
    for kind, summary in realtime.items():
        command, cycles = summary["frames"]["command"], max(1, summary["cycles_completed"])
        p99_goal = "300" if kind == "udp_multicast" else "500"
        misses = 100 * summary["deadline_misses"] / cycles
        late = 100 * command["late"] / max(1, command["sent"])
        p99 = summary["latency_us"]["p99"]
        measured = f"{misses:.3f} % / {late:.3f} % / {p99:.0f} us / {command['lost']}"
        if summary["bench_failure"]:
            measured += f"  ({summary['bench_failure']})"
        rows.append(
            (
                f"realtime {args.realtime_seconds:g} s {kind}: misses / late / p99 / lost",
                f"<= 0.1 % / <= 0.1 % / <= {p99_goal} us / 0",
                measured,
            )
        )
    bss, bss_python, fuzzy = controller_steps()
    rows.append(("BSS step median; BSS / fuzzy", "<= 10 us; <= 0.3", f"{bss:.1f} us; {bss / fuzzy:.2f}"))
    rows.append(
        ("  same, both in Python", "(like for like)", f"{bss_python:.1f} us; {bss_python / fuzzy:.2f}")
    )
    print("figures (goal | measured):")
    width = max(len(r[0]) for r in rows)
    for name, goal, measured in rows:
        print(f"  {name:<{width}}  {goal:<34} {measured}")


if __name__ == "__main__":
    main()
