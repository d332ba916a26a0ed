"""Transport latency figures (prints; no asserts).

* in-process ``virtual``: per-frame send+recv cost (one thread), raw python-can vs our Transport,
  and round trip to an echo thread;
* Zenoh: round trip between two processes over tcp/127.0.0.1 (peer mode, multicast scouting off);
* ``udp_multicast``: round trip between two processes inside a throw-away network namespace
  (needs root; skipped otherwise).

Run: ``.venv/bin/python bench/bench_transport.py [--count N]``.
The echo/ping children are this script re-invoked with ``--child``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
import uuid

from bridge.transport import Frame, free_tcp_port, open_transport

ROBOT = "bench"
PING_ID, PONG_ID = 0x101, 0x181
PAYLOAD = bytes(range(8))


def percentiles(samples_s: list[float]) -> dict[str, float]:
    ordered = sorted(samples_s)
    pick = lambda q: ordered[min(len(ordered) - 1, int(q * len(ordered)))] * 1e6  # noqa: E731
    return {"n": len(ordered), "p50_us": pick(0.50), "p99_us": pick(0.99), "max_us": ordered[-1] * 1e6}


def ping(transport, count: int, warmup: int = 200) -> list[float]:
    """Round trips of an 8-byte frame; first ``warmup`` discarded."""
    samples = []
    for index in range(count + warmup):
        started = time.perf_counter()
        transport.send(Frame(PING_ID, PAYLOAD))
        reply = transport.recv(timeout=2.0)
        elapsed = time.perf_counter() - started
        if reply is None:
            raise RuntimeError(f"no reply to ping {index}")
        if index >= warmup:
            samples.append(elapsed)
    return samples


def echo_loop(transport, count: int) -> None:
    for _ in range(count):
        frame = transport.recv(timeout=5.0)
        if frame is None:
            return
        transport.send(Frame(PONG_ID, frame.data))


# ---- in-process virtual --------------------------------------------------------------------
def bench_virtual(count: int) -> dict[str, object]:
    import can

    channel = f"bench-{uuid.uuid4().hex[:8]}"
    with can.Bus(channel, interface="virtual") as raw_a, can.Bus(channel, interface="virtual") as raw_b:
        message = can.Message(arbitration_id=PING_ID, data=PAYLOAD, is_extended_id=False)
        started = time.perf_counter()
        for _ in range(count):
            raw_a.send(message)
            raw_b.recv(1.0)
        raw_cost = (time.perf_counter() - started) / count
    with open_transport("virtual", channel) as a, open_transport("virtual", channel) as b:
        frame = Frame(PING_ID, PAYLOAD)
        started = time.perf_counter()
        for _ in range(count):
            a.send(frame)
            b.recv(1.0)
        ours_cost = (time.perf_counter() - started) / count
        rtt_count = min(count, 5000)
        echo = threading.Thread(target=echo_loop, args=(b, rtt_count + 200))
        echo.start()
        rtt = percentiles(ping(a, rtt_count))
        echo.join()
    return {
        "raw_python_can_send_recv_us": raw_cost * 1e6,
        "transport_send_recv_us": ours_cost * 1e6,
        "rtt_echo_thread": rtt,
    }


# ---- Zenoh two processes -------------------------------------------------------------------
def bench_zenoh(count: int) -> dict[str, object]:
    port = free_tcp_port()
    child = subprocess.Popen(
        [sys.executable, __file__, "--child", "zenoh-echo", str(port), str(count + 200)],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        with open_transport("zenoh", ROBOT, role="ping", listen=[f"tcp/127.0.0.1:{port}"]) as transport:
            if not transport.wait_for_peer("echo", 10.0):
                raise RuntimeError("zenoh echo peer did not come up")
            time.sleep(0.2)
            return {"rtt_two_processes": percentiles(ping(transport, count))}
    finally:
        child.wait(timeout=20)


# ---- udp_multicast two processes inside a namespace ------------------------------------------
def bench_udp_multicast(count: int) -> dict[str, object]:
    if os.geteuid() != 0:
        return {"skipped": "needs root for a network namespace"}
    name = f"fjr-bench-{os.getpid()}"
    created = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True, check=False)
    if created.returncode != 0:
        return {"skipped": f"ip netns add failed: {created.stderr.strip()}"}
    try:
        for args in (["link", "set", "lo", "up"], ["route", "add", "224.0.0.0/4", "dev", "lo"]):
            subprocess.run(["ip", "-n", name, *args], check=True, capture_output=True)
        inside = ["ip", "netns", "exec", name, sys.executable, __file__, "--child"]
        echo = subprocess.Popen([*inside, "udp-echo", str(count + 200)], stdout=subprocess.PIPE, text=True)
        assert echo.stdout is not None
        if echo.stdout.readline().strip() != "READY":
            raise RuntimeError("udp echo child did not start")
        pinger = subprocess.run(
            [*inside, "udp-ping", str(count)], capture_output=True, text=True, timeout=120
        )
        echo.wait(timeout=20)
        if pinger.returncode != 0:
            raise RuntimeError(pinger.stderr[-1000:])
        return {"rtt_two_processes_in_netns": json.loads(pinger.stdout.strip().splitlines()[-1])}
    finally:
        subprocess.run(["ip", "netns", "delete", name], check=False, capture_output=True)


def child(argv: list[str]) -> None:
    role = argv[0]
    if role == "zenoh-echo":
        port, count = int(argv[1]), int(argv[2])
        with open_transport("zenoh", ROBOT, role="echo", connect=[f"tcp/127.0.0.1:{port}"]) as transport:
            transport.wait_for_peer("ping", 10.0)
            echo_loop(transport, count)
            time.sleep(0.2)
    elif role == "udp-echo":
        with open_transport("udp_multicast", None) as transport:
            print("READY", flush=True)
            echo_loop(transport, int(argv[1]))
    elif role == "udp-ping":
        with open_transport("udp_multicast", None) as transport:
            print(json.dumps(percentiles(ping(transport, int(argv[1])))), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=5000, help="round trips per measurement")
    parser.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.child)
        return
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs, count={args.count}")
    for name, bench in (
        ("virtual", bench_virtual),
        ("zenoh", bench_zenoh),
        ("udp_multicast", bench_udp_multicast),
    ):
        result = bench(args.count if name != "virtual" else max(args.count, 20000))
        print(f"{name}:")
        for key, value in result.items():
            if isinstance(value, dict):
                print(
                    f"  {key}: "
                    + ", ".join(
                        f"{k}={v:.1f}" if isinstance(v, float) else f"{k}={v}" for k, v in value.items()
                    )
                )
            elif isinstance(value, float):
                print(f"  {key}: {value:.2f}")


if __name__ == "__main__":
    main()
