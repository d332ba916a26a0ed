"""Zenoh benchmark (issue 5): lockstep over Zenoh beside CAN and in-process, and how close it is to 1/RTT.

Prints, in one run (no asserts):

* lockstep real-time factor and command round trip (Sync sent → commands received, p50/p99) of the
  paper scenario over Zenoh between two processes on 127.0.0.1 (peer mode, explicit
  ``tcp/127.0.0.1:PORT`` endpoints, multicast scouting off — the transport enforces it);
* the same over python-can ``udp_multicast`` between two processes in a network namespace (needs
  root; skipped with the reason otherwise), and in-process without a transport;
* a bare ping-pong of one 8-byte frame over the same Zenoh transport between two processes, and the
  bound it puts on lockstep: one cycle needs at least one round trip, so RTF ≤ 1 ms / RTT
  (= 1 / (RTT·1000) with RTT in seconds). The ratio RTF / bound says how much of each cycle is spent
  on something other than the round trip (codec, controller, FMU, and the frames of a cycle beyond
  the first).

Run: ``.venv/bin/python bench/bench_zenoh.py [--duration 3] [--pings 3000] [--repeat 1]``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_bridge  # sibling script: the shared run helpers

from bridge.transport import Frame, Transport, free_tcp_port, open_transport
from bridge.transport.zenoh_config import apply_runtime_default

# Every process these benchmarks start runs zenoh as the product does: the children inherit the
# runtime the bridge sets (a child started before this process's first session would not).
apply_runtime_default()

ROBOT = "bench"
PING_ID, PONG_ID = 0x101, 0x181
PAYLOAD = bytes(range(8))


def percentiles_us(samples_s: list[float]) -> dict[str, float]:
    ordered = sorted(samples_s)

    def pick(q: float) -> float:
        return ordered[min(len(ordered) - 1, int(q * len(ordered)))] * 1e6

    return {"n": len(ordered), "p50": pick(0.50), "p99": pick(0.99), "max": ordered[-1] * 1e6}


def echo_child(port: int, count: int, in_receive_thread: bool = False) -> None:
    """The pong side (child process): answer ``count`` pings, then leave; ``in_receive_thread``:
    answer each in zenoh's thread (Transport.deliver_in_receive_thread), as the callback policy does."""
    endpoint = [f"tcp/127.0.0.1:{port}"]
    with open_transport("zenoh", ROBOT, role="echo", connect=endpoint, receive_ids=[PING_ID]) as transport:
        if not transport.wait_for_peer("ping", 10.0):
            sys.exit("ping peer did not come up")
        if in_receive_thread:
            answered = [0]
            done = threading.Event()

            def answer(frames: list[Frame]) -> None:
                for frame in frames:
                    transport.send(Frame(PONG_ID, frame.data))
                answered[0] += len(frames)
                if answered[0] >= count:
                    done.set()

            transport.deliver_in_receive_thread(answer)
            done.wait(60.0)
            time.sleep(0.2)
            return
        for _ in range(count):
            frame = transport.recv(timeout=5.0)
            if frame is None:
                return
            transport.send(Frame(PONG_ID, frame.data))
        time.sleep(0.2)  # let the last pong leave before the session closes


def zenoh_ping_in_receive_thread(count: int, warmup: int = 300) -> dict[str, float]:
    """Round trip of one frame over two ZenohTransport sessions in two processes, each side
    answering in zenoh's receiving thread (the ``callback`` wait policy's floor)."""
    with _echo_peer(count + warmup, in_receive_thread=True) as transport:
        samples: list[float] = []
        started = [0.0]
        done = threading.Event()

        def pong(frames: list[Frame]) -> None:
            samples.append(time.perf_counter() - started[0])
            if len(samples) >= count + warmup:
                done.set()
                return
            started[0] = time.perf_counter()
            transport.send(Frame(PING_ID, PAYLOAD))

        transport.deliver_in_receive_thread(pong)
        started[0] = time.perf_counter()
        transport.send(Frame(PING_ID, PAYLOAD))
        if not done.wait(60.0):
            raise RuntimeError(f"pongs stopped after {len(samples)}")
    return percentiles_us(samples[warmup:])


@contextlib.contextmanager
def _echo_peer(pings: int, in_receive_thread: bool = False) -> Iterator[Transport]:
    """This side's ZenohTransport, with the echo child (a process of its own) connected to it."""
    port = free_tcp_port()
    extra = ["1"] if in_receive_thread else []
    child = subprocess.Popen(
        [sys.executable, str(Path(__file__).resolve()), "--echo-child", str(port), str(pings), *extra]
    )
    try:
        endpoint = [f"tcp/127.0.0.1:{port}"]
        with open_transport("zenoh", ROBOT, role="ping", listen=endpoint, receive_ids=[PONG_ID]) as transport:
            if not transport.wait_for_peer("echo", 10.0):
                raise RuntimeError("zenoh echo peer did not come up")
            time.sleep(0.2)  # subscriptions propagate after liveliness
            yield transport
    finally:
        child.wait(timeout=30)


def zenoh_ping(count: int, warmup: int = 300) -> dict[str, float]:
    """Round trip of one frame over two ZenohTransport sessions in two processes."""
    with _echo_peer(count + warmup) as transport:
        samples, sends, receives = [], [], []
        cpu = time.thread_time
        for index in range(count + warmup):
            started = time.perf_counter()
            transport.send(Frame(PING_ID, PAYLOAD))
            sent = time.perf_counter()
            cpu_before = cpu()
            reply = transport.recv(timeout=2.0)
            received_cpu = cpu() - cpu_before  # this thread's CPU in recv (not its wait)
            elapsed = time.perf_counter() - started
            if reply is None:
                raise RuntimeError(f"no pong for ping {index}")
            if index >= warmup:
                samples.append(elapsed)
                sends.append(sent - started)
                receives.append(received_cpu)
        figures = percentiles_us(samples)
        # The library's own cost on this side of one round trip: what no bridge code can go below.
        figures["send_p50"] = percentiles_us(sends)["p50"]
        figures["recv_cpu_p50"] = percentiles_us(receives)["p50"]
    return figures


SKELETON_FEEDBACK, SKELETON_COMMAND, SKELETON_SYNC = 0x181, 0x101, 0x080


def skeleton_controller_child(port: int, cycles: int) -> None:
    """(child) The controller half of :func:`zenoh_lockstep_skeleton`: the real BSS step on the
    feedback, struct-packed commands back, in zenoh's receiving thread."""
    import struct

    from bridge.cycle.assembly import make_controller_side
    from bridge.scenario import load_scenario, scenario_path
    from controller import Measurement

    controller = make_controller_side(load_scenario(scenario_path("paper"))).controller
    endpoint = [f"tcp/127.0.0.1:{port}"]
    ids = [SKELETON_FEEDBACK, SKELETON_FEEDBACK + 1, SKELETON_SYNC]
    with open_transport("zenoh", ROBOT, role="controller", connect=endpoint, receive_ids=ids) as transport:
        if not transport.wait_for_peer("drive", 10.0):
            sys.exit("skeleton drive did not come up")
        done = threading.Event()
        cycle = [0]
        beyond_physics: list[float] = []  # per cycle: the callback's time but the BSS step's (s)
        clock = time.perf_counter

        def answer(frames: list[Frame]) -> None:
            entered = clock()
            one, two = (struct.unpack("<dddd", frame.data) for frame in frames[:2])  # q, qd, qm, qmd
            measurement = Measurement.of(*([one[i], two[i]] for i in range(4)))
            physics = clock()
            torques = controller.step_values(cycle[0] * 0.001, measurement, 0.001)
            physics = clock() - physics
            cycle[0] += 1
            transport.send_many(
                [Frame(SKELETON_COMMAND + i, struct.pack("<f", torques[i]) + bytes(4)) for i in (0, 1)]
            )
            beyond_physics.append(clock() - entered - physics)
            if cycle[0] >= cycles:
                done.set()

        transport.deliver_in_receive_thread(answer)
        done.wait(120.0)
        time.sleep(0.3)
        print(json.dumps({"beyond_physics_p50_us": percentiles_us(beyond_physics[300:])["p50"]}), flush=True)


def zenoh_lockstep_skeleton(cycles: int = 3000) -> dict[str, float]:
    """Lockstep of the paper plant over two ZenohTransport processes with no protocol at all: each
    cycle the real FMU step and the real BSS step, frames packed with ``struct``, answered in
    zenoh's receiving threads (the callback policy). What is left is the transport and the physics,
    so its RTF is the ceiling of any speed-up of the protocol side (codec, E2E, bookkeeping,
    recording), compiled or not."""
    import struct

    from bridge.cycle.assembly import make_plant, plant_setup
    from bridge.scenario import load_scenario, scenario_path

    scenario = load_scenario(scenario_path("paper"))
    setup = plant_setup(scenario)
    port = free_tcp_port()
    child = subprocess.Popen(
        [sys.executable, str(Path(__file__).resolve()), "--skeleton-child", str(port), str(cycles)],
        stdout=subprocess.PIPE,
        text=True,
    )
    beyond_physics: list[float] = []  # the drive's callback per cycle, but the FMU step (s)
    clock = time.perf_counter
    try:
        with (
            make_plant(scenario, setup) as plant,
            open_transport(
                "zenoh",
                ROBOT,
                role="drive",
                listen=[f"tcp/127.0.0.1:{port}"],
                receive_ids=[SKELETON_COMMAND, SKELETON_COMMAND + 1],
            ) as transport,
        ):
            if not transport.wait_for_peer("controller", 10.0):
                raise RuntimeError("skeleton controller did not come up")
            time.sleep(0.5)  # its subscription propagates after liveliness
            done = threading.Event()
            cycle = [0]
            waiting: list[Frame] = []

            def send_feedback() -> None:
                v = plant.output_values()  # q, qd, qm, qmd of joint 1 and of joint 2: one frame each
                joints = (struct.pack("<dddd", *v[i:8:2]) for i in (0, 1))
                frames = [Frame(SKELETON_FEEDBACK + i, data, is_fd=True) for i, data in enumerate(joints)]
                transport.send_many([*frames, Frame(SKELETON_SYNC, bytes([cycle[0] & 0xFF]))])

            def step(frames: list[Frame]) -> None:
                entered = clock()
                waiting.extend(frames)
                if len(waiting) < 2:
                    return
                torques = [struct.unpack("<f", frame.data[:4])[0] for frame in waiting[:2]]
                physics = clock()
                plant.step(0.001, torques)
                physics = clock() - physics
                del waiting[:]
                cycle[0] += 1
                if cycle[0] >= cycles:
                    done.set()
                    return
                send_feedback()
                beyond_physics.append(clock() - entered - physics)

            transport.deliver_in_receive_thread(step)
            started = time.perf_counter()
            send_feedback()
            if not done.wait(120.0):
                raise RuntimeError(f"skeleton stopped after {cycle[0]} cycles")
            wall = time.perf_counter() - started
    finally:
        out, _ = child.communicate(timeout=30)
    rtf = cycle[0] * 1e-3 / wall
    controller_side = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
    return {
        "cycles": cycle[0],
        "us_per_cycle": wall / cycle[0] * 1e6,
        "real_time_factor": rtf,
        # The floor of the product's "CPU beyond physics": the receiving callback's time but the
        # physics, with no protocol at all (struct packing, Frames, zenoh's put).
        "drive_beyond_physics_p50_us": percentiles_us(beyond_physics[300:])["p50"],
        "controller_beyond_physics_p50_us": controller_side.get("beyond_physics_p50_us", math.nan),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    bench_bridge.add_common_arguments(parser)
    parser.add_argument("--duration", type=float, default=3.0, help="simulated seconds per lockstep run")
    parser.add_argument("--pings", type=int, default=3000, help="round trips of the bare ping-pong")
    parser.add_argument("--repeat", type=int, default=1, help="lockstep runs per figure; the best is shown")
    parser.add_argument("--no-bus-log", action="store_true", help="runs without the bus.log/bus.blf recorder")
    parser.add_argument("--echo-child", nargs="+", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--skeleton-child", nargs=2, type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.skeleton_child:
        skeleton_controller_child(*args.skeleton_child)
        return
    if args.echo_child:
        echo_child(args.echo_child[0], args.echo_child[1], len(args.echo_child) > 2)
        return
    bus_log = not args.no_bus_log
    layout = bench_bridge.apply_common_arguments(args)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs, load {load:.2f}; paper scenario, "
        f"{layout} feedback layout, lockstep {args.duration:g} s simulated,"
        f" bus log {'on' if bus_log else 'off'}"
    )
    print("lockstep real-time factor (simulated s / wall s) and command round trip:")
    result = bench_bridge.best_of(args.repeat, lambda: bench_bridge.in_process(args.duration, True))
    bench_bridge.print_lockstep("in-process, quantize=True", result)
    zenoh = bench_bridge.best_of(
        args.repeat, lambda: bench_bridge.lockstep("zenoh", args.duration, None, bus_log)
    )
    bench_bridge.print_lockstep("zenoh (2 processes, 127.0.0.1)", zenoh)
    try:
        with bench_bridge.network_namespace() as netns:
            result = bench_bridge.best_of(
                args.repeat, lambda: bench_bridge.lockstep("udp_multicast", args.duration, netns, bus_log)
            )
            bench_bridge.print_lockstep("udp_multicast (2 processes, netns)", result)
    except bench_bridge.SkippedError as exc:
        print(f"  udp_multicast (2 processes, netns)  skipped: {exc}")
    rtt = zenoh_ping(args.pings)
    bound = 1e3 / rtt["p50"]  # 1 ms / RTT: at most this many cycles of 1 ms per wall ms
    print(
        f"zenoh bare ping-pong, one 8-byte frame, 2 processes: RTT p50 {rtt['p50']:.0f} us,"
        f" p99 {rtt['p99']:.0f} us, max {rtt['max']:.0f} us (n={rtt['n']})"
    )
    rtf = zenoh["real_time_factor"]
    cycle_us = 1e3 / rtf if rtf else float("inf")
    print(
        f"  bound 1/(RTT*1000) = {bound:.2f}; zenoh lockstep RTF {rtf:.2f} = {100 * rtf / bound:.0f} % of it"
        f" (one cycle = {cycle_us:.0f} us wall = {cycle_us / rtt['p50']:.1f} RTT)"
    )


if __name__ == "__main__":
    main()
