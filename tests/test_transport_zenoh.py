"""Zenoh backend: real sessions on 127.0.0.1 (multicast scouting off), in-process and across processes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from test_transport_peer import ECHO_ID_XOR, frame_sequence, read_line

from bridge.transport import Frame, HexKeyMap, Transport, TransportError, free_tcp_port, open_transport
from bridge.transport.zenoh_config import zenoh_config_inserts

PEER = str(Path(__file__).with_name("test_transport_peer.py"))
ROBOT = "arm"


def _endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


@pytest.fixture
def pair() -> Iterator[tuple[Transport, Transport]]:
    """Two sessions in this process: 'drive' listens, 'controller' connects."""
    port = free_tcp_port()
    with (
        open_transport("zenoh", ROBOT, role="drive", listen=[_endpoint(port)]) as drive,
        open_transport("zenoh", ROBOT, role="controller", connect=[_endpoint(port)]) as controller,
    ):
        assert controller.wait_for_peer("drive", 10.0)
        assert drive.wait_for_peer("controller", 10.0)
        yield drive, controller


def _start_peer(mode: str, config: dict) -> subprocess.Popen[str]:
    process = subprocess.Popen(
        [sys.executable, PEER, mode, json.dumps(config)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    ready = read_line(process, timeout=15.0)
    if ready != "READY":
        process.kill()
        _, stderr = process.communicate(timeout=5)
        pytest.fail(f"{mode} peer did not start (got {ready!r}): {stderr[-2000:]}")
    return process


def _finish(process: subprocess.Popen[str], timeout: float = 20.0) -> dict:
    stdout, stderr = process.communicate(timeout=timeout)
    assert process.returncode == 0, f"peer failed ({process.returncode}): {stderr[-2000:]}"
    return json.loads(stdout.strip().splitlines()[-1])


def _expected_echo(frames: list[Frame]) -> list[Frame]:
    return [
        Frame(f.arbitration_id ^ ECHO_ID_XOR, f.data[::-1], is_fd=f.is_fd, is_extended_id=f.is_extended_id)
        for f in frames
    ]


# ---- configuration -----------------------------------------------------------------------
def test_config_always_disables_multicast_scouting_and_listens_on_loopback() -> None:
    inserts = zenoh_config_inserts()
    assert inserts["scouting/multicast/enabled"] is False
    assert inserts["listen/endpoints"] == ["tcp/127.0.0.1:0"]
    assert inserts["mode"] == "peer"
    connecting = zenoh_config_inserts(connect=["tcp/127.0.0.1:7447"])
    assert connecting["listen/endpoints"] == []  # not zenoh's default tcp/[::]:0
    with pytest.raises(TransportError, match="multicast scouting stays disabled"):
        zenoh_config_inserts(extra={"scouting/multicast/enabled": True})
    with pytest.raises(TransportError, match="client mode needs connect"):
        zenoh_config_inserts(mode="client")
    with pytest.raises(TransportError, match="mode must be one of"):
        zenoh_config_inserts(mode="gossip")
    with pytest.raises(TransportError, match="router mode needs listen"):
        zenoh_config_inserts(mode="router")  # (fjr router's: it listens)


def test_hex_key_map_round_trip_and_layout() -> None:
    key_map = HexKeyMap("arm")
    assert key_map.key_for(0x2C) == "fjr/arm/id/02c"
    assert key_map.key_for(0x18FF0001) == "fjr/arm/id/18ff0001"
    for arbitration_id in (0, 0x2C, 0x7FF, 0x800, 0x1FFFFFFF):
        assert key_map.arbitration_id_for(key_map.key_for(arbitration_id)) == arbitration_id
    for foreign in ("fjr/arm/alive/drive", "fjr/other/id/02c", "fjr/arm/id/zz1", "fjr/arm/id/2c"):
        with pytest.raises(KeyError):
            key_map.arbitration_id_for(foreign)
    with pytest.raises(TransportError, match="robot name"):
        HexKeyMap("arm/*")


def test_free_tcp_port_is_bindable_on_loopback() -> None:
    import socket

    port = free_tcp_port()
    assert 1024 <= port <= 65535
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", port))


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"listen": ["tcp/127.0.0.1:0"]}, "needs role"),
        ({"role": "a", "bogus": 1}, "unexpected keyword argument 'bogus'"),
        ({"role": "a", "congestion_control": "maybe"}, "congestion_control must be one of"),
        ({"role": "a", "priority": "urgent"}, "priority must be one of"),
        ({"role": "a/b"}, "role must be"),
        ({"role": "a", "listen": ["127.0.0.1:7447"]}, "endpoint must look like"),
    ],
)
def test_bad_options_raise_transport_error(options: dict, match: str) -> None:
    with pytest.raises(TransportError, match=match):
        open_transport("zenoh", ROBOT, **options)


def test_client_mode_without_router_fails_with_transport_error() -> None:
    port = free_tcp_port()  # nothing listens there
    started = time.monotonic()
    with pytest.raises(TransportError, match=r"zenoh client session .* could not open"):
        open_transport(
            "zenoh", ROBOT, role="controller", mode="client", connect=[_endpoint(port)], connect_timeout=0.5
        )
    assert time.monotonic() - started < 10.0


def test_listen_port_in_use_fails_with_transport_error() -> None:
    port = free_tcp_port()
    with (
        open_transport("zenoh", ROBOT, role="drive", listen=[_endpoint(port)]),
        pytest.raises(TransportError, match="could not open"),
    ):
        open_transport("zenoh", ROBOT, role="drive2", listen=[_endpoint(port)])


# ---- in-process behaviour ----------------------------------------------------------------
def test_both_directions_exact_bytes_and_no_own_frames(pair: tuple[Transport, Transport]) -> None:
    drive, controller = pair
    frames = frame_sequence(40, fd=True)
    for frame in frames:
        controller.send(frame)
    received = [drive.recv(timeout=2.0) for _ in frames]
    assert received == frames
    assert all(f is not None and f.timestamp > 0 for f in received)
    reply = Frame(0x123, b"\x00\xff\x10")
    drive.send(reply)
    assert controller.recv(timeout=2.0) == reply
    assert controller.recv(timeout=0.1) is None  # own 40 frames did not come back
    assert drive.recv(timeout=0) is None
    assert controller.counters.sent == 40 and controller.counters.received == 1
    assert drive.counters.sent == 1 and drive.counters.received == 40


def test_receive_ids_subscribe_only_to_those_keys() -> None:
    port = free_tcp_port()
    with (
        open_transport(
            "zenoh", ROBOT, role="drive", listen=[_endpoint(port)], receive_ids=[0x2C, 0x18FF0001]
        ) as rx,
        open_transport("zenoh", ROBOT, role="controller", connect=[_endpoint(port)]) as tx,
    ):
        assert tx.wait_for_peer("drive", 10.0)
        wanted = [Frame(0x2C, b"\x01"), Frame(0x18FF0001, b"\x02", is_extended_id=True), Frame(0x2C, b"\x03")]
        for frame in [Frame(0x2D, b"\x09"), wanted[0], Frame(0x100, b""), wanted[1], wanted[2]]:
            tx.send(frame)
        assert [rx.recv(timeout=2.0) for _ in wanted] == wanted
        assert rx.recv(timeout=0.2) is None


def test_queue_overflow_drops_oldest_and_counts() -> None:
    port = free_tcp_port()
    with (
        open_transport("zenoh", ROBOT, role="drive", listen=[_endpoint(port)], queue_capacity=8) as rx,
        open_transport("zenoh", ROBOT, role="controller", connect=[_endpoint(port)]) as tx,
    ):
        assert tx.wait_for_peer("drive", 10.0)
        frames = [Frame(0x10, index.to_bytes(2, "little")) for index in range(50)]
        for frame in frames:
            tx.send(frame)
        deadline = time.monotonic() + 5.0
        while rx.counters.dropped < 42 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert rx.counters.dropped == 42
        assert [rx.recv(timeout=1.0) for _ in range(8)] == frames[42:]
        assert rx.recv(timeout=0.1) is None


def test_queue_overflow_of_bundles_counts_every_frame_of_a_dropped_bundle() -> None:
    # The queue holds samples (a bundle is one); a dropped bundle loses all its frames, counted each.
    port = free_tcp_port()
    with (
        open_transport("zenoh", ROBOT, role="drive", listen=[_endpoint(port)], queue_capacity=2) as rx,
        open_transport("zenoh", ROBOT, role="controller", connect=[_endpoint(port)]) as tx,
    ):
        assert tx.wait_for_peer("drive", 10.0)
        bundles = [[Frame(0x10 + j, bytes([i, j])) for j in range(3)] for i in range(10)]
        for bundle in bundles:
            tx.send_many(bundle)
        deadline = time.monotonic() + 5.0
        while rx.counters.dropped < 24 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert rx.counters.dropped == 8 * 3
        assert [rx.recv(timeout=1.0) for _ in range(6)] == bundles[8] + bundles[9]
        assert rx.recv(timeout=0.1) is None


def test_frames_handed_over_in_the_receiving_thread_keep_their_order_and_counts(
    pair: tuple[Transport, Transport],
) -> None:
    drive, controller = pair
    assert drive.has_receive_thread
    frames = frame_sequence(30, fd=True)
    for frame in frames[:10]:  # queued before the switch: handed over first, in order
        controller.send(frame)
    deadline = time.monotonic() + 5.0
    while len(drive._samples) < 10 and time.monotonic() < deadline:  # white box: all 10 queued
        time.sleep(0.01)
    got: list[Frame] = []
    threads: set[int] = set()
    all_in = threading.Event()

    def handler(delivered: list[Frame]) -> None:
        got.extend(delivered)
        threads.add(threading.get_ident())
        if len(got) >= 30:
            all_in.set()

    assert drive.deliver_in_receive_thread(handler)
    assert got == frames[:10]  # the queued ones, synchronously, in this thread
    controller.send_many(frames[10:20])  # one bundle
    for frame in frames[20:]:
        controller.send(frame)
    assert all_in.wait(5.0)
    assert got == frames
    assert len(threads - {threading.get_ident()}) == 1  # zenoh's callback thread, not this one
    assert drive.counters.received == 30
    assert drive.recv(timeout=0.1) is None  # nothing left behind in the queue
    drive.deliver_in_receive_thread(None)  # back to recv
    controller.send(Frame(0x321, b"\x07"))
    assert drive.recv(timeout=2.0) == Frame(0x321, b"\x07")
    assert len(got) == 30


def test_what_a_receive_thread_handler_raises_is_kept_and_it_is_not_called_again(
    pair: tuple[Transport, Transport],
) -> None:
    drive, controller = pair
    calls: list[int] = []

    def handler(delivered: list[Frame]) -> None:
        calls.append(len(delivered))
        raise RuntimeError("cycle failed")

    drive.deliver_in_receive_thread(handler)
    controller.send(Frame(0x101, b"\x01"))
    deadline = time.monotonic() + 5.0
    while drive.handler_error is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert isinstance(drive.handler_error, RuntimeError)
    controller.send(Frame(0x102, b"\x02"))
    time.sleep(0.2)
    assert calls == [1]


def test_a_can_bus_has_no_receiving_thread_to_hand_frames_over_in() -> None:
    with open_transport("virtual", "no-push") as bus:
        assert not bus.has_receive_thread
        assert bus.deliver_in_receive_thread(lambda frames: None) is False


def test_recv_timeout_returns_none_within_bounds(pair: tuple[Transport, Transport]) -> None:
    drive, _ = pair
    started = time.monotonic()
    assert drive.recv(timeout=0.2) is None
    elapsed = time.monotonic() - started
    assert 0.19 <= elapsed < 1.0


def test_close_wakes_blocked_recv_and_is_idempotent() -> None:
    transport = open_transport("zenoh", ROBOT, role="solo")
    results: list[object] = []
    waiter = threading.Thread(target=lambda: results.append(transport.recv(None)))
    waiter.start()
    time.sleep(0.1)
    transport.close()
    waiter.join(timeout=2.0)
    assert not waiter.is_alive() and results == [None]
    transport.close()
    with pytest.raises(TransportError, match="closed"):
        transport.send(Frame(1, b""))


def test_liveliness_in_process_close_is_seen(pair: tuple[Transport, Transport]) -> None:
    drive, controller = pair
    assert drive.peer_alive("controller") and controller.peer_alive("drive")
    assert not controller.peer_alive("nobody")
    changes: list[tuple[str, bool]] = []
    controller.on_peer_change(lambda role, alive: changes.append((role, alive)))
    drive.close()
    assert controller.wait_for_peer_gone("drive", 3.0)
    assert ("drive", False) in changes


# ---- across processes --------------------------------------------------------------------
@pytest.mark.parametrize("window", [1, 32], ids=["pingpong", "window32"])
@pytest.mark.slow
def test_two_processes_connecting_side_starts_first(window: int) -> None:
    port = free_tcp_port()
    count = 150
    echo = _start_peer(
        "echo",
        {
            "kind": "zenoh",
            "channel": ROBOT,
            "options": {"role": "echo", "connect": [_endpoint(port)]},
            "count": count,
        },
    )
    try:
        time.sleep(0.3)  # the connecting peer is up and retrying before anyone listens
        with open_transport("zenoh", ROBOT, role="drive", listen=[_endpoint(port)]) as drive:
            assert drive.wait_for_peer("echo", 10.0), "echo peer never became alive"
            frames = frame_sequence(count, fd=True)
            replies = []
            for start in range(0, count, window):
                chunk = frames[start : start + window]
                for frame in chunk:
                    drive.send(frame)
                replies.extend(drive.recv(timeout=3.0) for _ in chunk)
            assert replies == _expected_echo(frames)
            assert drive.counters.sent == count and drive.counters.received == count
            result = _finish(echo)
    finally:
        if echo.poll() is None:
            echo.kill()
            echo.communicate(timeout=5)
    assert result == {"echoed": count, "sent": count, "received": count}


def test_two_processes_child_listens_parent_connects() -> None:
    port = free_tcp_port()
    count = 60
    echo = _start_peer(
        "echo",
        {
            "kind": "zenoh",
            "channel": ROBOT,
            "options": {"role": "echo", "listen": [_endpoint(port)]},
            "count": count,
        },
    )
    try:
        with open_transport("zenoh", ROBOT, role="drive", connect=[_endpoint(port)]) as drive:
            assert drive.wait_for_peer("echo", 10.0)
            frames = frame_sequence(count)
            for frame in frames:
                drive.send(frame)
            replies = [drive.recv(timeout=3.0) for _ in frames]
            assert replies == _expected_echo(frames)
            result = _finish(echo)
    finally:
        if echo.poll() is None:
            echo.kill()
            echo.communicate(timeout=5)
    assert result["echoed"] == count


def _hold_peer(port: int, **options: object) -> subprocess.Popen[str]:
    config = {
        "kind": "zenoh",
        "channel": ROBOT,
        "options": {"role": "drive", "connect": [_endpoint(port)], **options},
        "deadline_s": 30.0,
    }
    return _start_peer("hold", config)


def test_killed_peer_is_noticed_quickly() -> None:
    port = free_tcp_port()
    with open_transport("zenoh", ROBOT, role="controller", listen=[_endpoint(port)]) as controller:
        peer = _hold_peer(port)
        try:
            assert controller.wait_for_peer("drive", 10.0)
            peer.send_signal(signal.SIGKILL)
            killed_at = time.monotonic()
            assert controller.wait_for_peer_gone("drive", 5.0)
            noticed_after = time.monotonic() - killed_at
        finally:
            peer.kill()
            peer.communicate(timeout=5)
        assert noticed_after < 2.0, f"killed peer noticed only after {noticed_after:.2f} s"
        assert controller.peer_alive("drive") is False


def test_frozen_peer_is_noticed_after_its_lease() -> None:
    port = free_tcp_port()
    with open_transport("zenoh", ROBOT, role="controller", listen=[_endpoint(port)]) as controller:
        peer = _hold_peer(port, lease_ms=1000)
        try:
            assert controller.wait_for_peer("drive", 10.0)
            os.kill(peer.pid, signal.SIGSTOP)  # TCP stays open, keep-alives stop
            frozen_at = time.monotonic()
            assert controller.wait_for_peer_gone("drive", 6.0)
            noticed_after = time.monotonic() - frozen_at
        finally:
            os.kill(peer.pid, signal.SIGCONT)
            peer.kill()
            peer.communicate(timeout=5)
        assert 0.5 < noticed_after < 4.0, f"frozen peer noticed after {noticed_after:.2f} s (lease 1 s)"


# ---- receive waits end on time (CPython 3.11/3.12 SimpleQueue.get(timeout) could block for ever) ----
_RECV_STRESS = r"""
import signal, sys, threading, time
from bridge.transport import free_tcp_port, open_transport

def slow_handler(signum, frame):  # runs past the receive's deadline, as a busy handler may
    end = time.monotonic() + 0.003
    while time.monotonic() < end:
        pass

signal.signal(signal.SIGUSR1, slow_handler)
main = threading.main_thread().ident
with open_transport("zenoh", "arm", role="drive", listen=[f"tcp/127.0.0.1:{free_tcp_port()}"]) as bus:
    for _ in range(30000):  # sub-microsecond timeouts, as the realtime drive loop uses
        assert bus.recv(1e-7) is None
    for _ in range(30):  # a signal handled while recv waits
        threading.Timer(0.0002, lambda: signal.pthread_kill(main, signal.SIGUSR1)).start()
        assert bus.recv(0.001) is None
print("done")
"""


def test_recv_with_tiny_timeouts_and_signals_never_blocks_for_ever() -> None:
    # A child process, so a regression fails this test by its timeout instead of hanging the suite.
    result = subprocess.run([sys.executable, "-c", _RECV_STRESS], capture_output=True, text=True, timeout=120,
                            check=False)  # fmt: skip
    assert result.returncode == 0 and result.stdout.strip() == "done", result.stderr[-2000:]


def test_the_runtime_default_is_one_thread_unless_the_user_set_zenohs_variable() -> None:
    from bridge.transport.zenoh_config import ONE_THREAD_RUNTIME, RUNTIME_ENV, apply_runtime_default

    unset: dict[str, str] = {}
    assert apply_runtime_default(unset) == ONE_THREAD_RUNTIME == unset[RUNTIME_ENV]
    theirs = {RUNTIME_ENV: "(rx: (worker_threads: 2))"}
    assert apply_runtime_default(theirs) == "(rx: (worker_threads: 2))" == theirs[RUNTIME_ENV]
    # Every runtime zenoh has, handed over to app with one worker (zenoh panics on an unknown name).
    for name in ("rx", "tx", "acc", "net"):
        assert f"{name}: (handover: app)" in ONE_THREAD_RUNTIME
    assert "app: (worker_threads: 1)" in ONE_THREAD_RUNTIME


@pytest.mark.parametrize(
    ("runtime", "works"),
    [(None, True), ("()", True), ("(bogus: (worker_threads: 1))", False)],
)
def test_a_session_opens_under_the_runtime_in_force_and_a_bad_one_is_one_clear_error(
    runtime: str | None, works: bool
) -> None:
    # zenoh reads its variable once per process: each case in a fresh interpreter.
    code = (
        "import os, sys\n"
        "from bridge.transport import TransportError, open_transport\n"
        "try:\n"
        "    with open_transport('zenoh', 'rt', role='probe') as t:\n"
        "        print('opened', os.environ['ZENOH_RUNTIME'])\n"
        "except TransportError as exc:\n"
        "    print('error', exc); sys.exit(2)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    if runtime is not None:
        env["ZENOH_RUNTIME"] = runtime
    result = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60, check=False
    )
    if works:
        from bridge.transport.zenoh_config import ONE_THREAD_RUNTIME

        assert result.returncode == 0, result.stderr
        assert result.stdout.strip() == f"opened {runtime or ONE_THREAD_RUNTIME}"
    else:
        assert result.returncode == 2, result.stderr
        line = result.stdout.strip()
        assert "\n" not in line and line.startswith("error zenoh could not start its runtime (ZENOH_RUNTIME=")
        assert "bogus" in line
