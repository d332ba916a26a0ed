"""python-can udp_multicast between two processes, entirely inside a test-made network namespace.

Nothing here opens a udp_multicast bus in the pytest process itself: every bus lives in a
child started with ``ip netns exec``, so no multicast ever leaves on a host interface.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest
from netns_util import namespace_exists, netns_popen
from test_transport_peer import ECHO_ID_XOR, frame_from_json, frame_sequence, read_line

from bridge.transport import Frame

PEER = str(Path(__file__).with_name("test_transport_peer.py"))
GROUP_V4 = "239.74.163.2"

pytestmark = pytest.mark.netns


def _finish(process: subprocess.Popen[str], timeout: float = 20.0) -> dict:
    stdout, stderr = process.communicate(timeout=timeout)
    assert process.returncode == 0, f"peer failed ({process.returncode}): {stderr[-2000:]}"
    return json.loads(stdout.strip().splitlines()[-1])


def _start(netns: str, mode: str, config: dict) -> subprocess.Popen[str]:
    process = netns_popen(netns, [PEER, mode, json.dumps(config)])
    ready = read_line(process, timeout=15.0)
    if ready != "READY":
        process.kill()
        _, stderr = process.communicate(timeout=5)
        pytest.fail(f"{mode} peer did not start (got {ready!r}): {stderr[-2000:]}")
    return process


def test_namespace_fixture_has_lo_and_multicast_route(netns: str) -> None:
    assert namespace_exists(netns)
    routes = subprocess.run(
        ["ip", "-n", netns, "route", "show", "table", "all"], capture_output=True, text=True, check=True
    ).stdout
    assert "224.0.0.0/4 dev lo" in routes
    links = subprocess.run(
        ["ip", "-n", netns, "-o", "link"], capture_output=True, text=True, check=True
    ).stdout
    assert [line.split(":")[1].strip() for line in links.splitlines()] == ["lo"]


def test_python_can_udp_multicast_receives_own_frames_but_transport_does_not(netns: str) -> None:
    # Documents the python-can 4.6 behaviour the backend's echo suppression exists for.
    process = netns_popen(netns, [PEER, "probe_udp_echo", json.dumps({"channel": GROUP_V4})])
    result = _finish(process)
    assert result["raw_receives_own"] is True
    assert result["transport_receives_own"] is False


@pytest.mark.parametrize(
    ("channel", "fd", "window"),
    [(GROUP_V4, False, 1), (GROUP_V4, True, 16), (None, False, 8)],
    ids=["ipv4-pingpong", "ipv4-fd-window16", "default-group-window8"],
)
def test_two_processes_exchange_exact_frames(netns: str, channel: str | None, fd: bool, window: int) -> None:
    count = 120
    options = {"fd": fd}
    echo = _start(
        netns, "echo", {"kind": "udp_multicast", "channel": channel, "options": options, "count": count}
    )
    drive = _start(
        netns,
        "drive",
        {
            "kind": "udp_multicast",
            "channel": channel,
            "options": options,
            "count": count,
            "window": window,
            "fd": fd,
        },
    )
    drive_result = _finish(drive)
    echo_result = _finish(echo)

    sent = frame_sequence(count, fd)
    expected = [
        Frame(f.arbitration_id ^ ECHO_ID_XOR, f.data[::-1], is_fd=f.is_fd, is_extended_id=f.is_extended_id)
        for f in sent
    ]
    replies = [frame_from_json(item) for item in drive_result["replies"]]
    assert replies == expected  # exact bytes, ids, flags, order and count
    assert echo_result == {"echoed": count, "sent": count, "received": count}
    assert drive_result["sent"] == count and drive_result["received"] == count


def test_bus_and_namespace_are_gone_afterwards() -> None:
    # Namespaces made by earlier tests in this process must have been deleted.
    listing = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=False).stdout
    assert f"fjr-test-{os.getpid()}-" not in listing
