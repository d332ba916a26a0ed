"""The kernel's own fault injector (netem) under the bridge, where this machine has it.

This host's kernel is built without ``sch_netem``; Debian's kernel in the throw-away VM
(tools/vcan_vm.py, tests/test_vcan_vm.py) has it, so these tests run there, in the same boot as
the vcan tests. The judges are the kernel's own counters (``tc -s qdisc``), never our injector:

* vcan0: netem on a vcan device acts on what local receivers see only when the device echoes
  (``modprobe vcan echo=1``): without echo the CAN core loops every frame back to local sockets
  before the qdisc, and netem drops only the copy vcan would have discarded anyway.
* python-can ``udp_multicast`` in a network namespace with netem on its ``lo``: every frame netem
  drops is a frame one host sent and the other never received, counted exactly by the hosts.
* Zenoh between two namespaces over a veth pair with netem delay: lockstep does not depend on the
  wire's delay (the run equals the in-process loop bit for bit), and the command round trip the
  drive measures includes the delay both ways.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from bridge_util import STATE_COLUMNS, paper, plant_columns
from netns_util import NetnsUnavailableError, network_namespace

from bridge.run import run_scenario

FJR = [sys.executable, "-m", "bridge.cli"]
REPO = Path(__file__).resolve().parents[1]
IN_VM = bool(os.environ.get("FJR_HIL_IN_VCAN_VM"))


def _sh(*argv: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    done = subprocess.run(argv, capture_output=True, text=True, timeout=30, check=False)
    if check and done.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)}: {done.stderr.strip() or done.returncode}")
    return done


def _in(namespace: str) -> list[str]:
    return ["ip", "netns", "exec", namespace]


def _netem_missing() -> str | None:
    """Why netem cannot be used here (None: it can), found out in a namespace of its own."""
    if shutil.which("tc") is None:
        return "iproute2 'tc' not found"
    try:
        with network_namespace(multicast_route=False) as ns:
            if shutil.which("modprobe") is not None:  # (no kmod on a fresh machine: then tc says)
                _sh("modprobe", "sch_netem", check=False)
            added = _sh(*_in(ns), "tc", "qdisc", "add", "dev", "lo", "root", "netem", check=False)
            if added.returncode != 0:
                return f"this kernel has no netem qdisc ({added.stderr.strip()})"
    except NetnsUnavailableError as error:
        return str(error)
    return None


NETEM_MISSING = _netem_missing()
needs_netem = pytest.mark.skipif(NETEM_MISSING is not None, reason=f"netem: {NETEM_MISSING}")


def qdisc_counts(device: str, namespace: str | None = None) -> dict[str, int]:
    """``Sent N pkt (dropped M ...`` of the device's netem qdisc, as the kernel counts them."""
    prefix = _in(namespace) if namespace else []
    text = _sh(*prefix, "tc", "-s", "qdisc", "show", "dev", device).stdout
    match = re.search(r"qdisc netem .*?\n\s*Sent \d+ bytes (\d+) pkt \(dropped (\d+)", text)
    assert match is not None, text
    return {"sent": int(match.group(1)), "dropped": int(match.group(2))}


# ---- vcan0 ---------------------------------------------------------------------------------------
def _count_received(send_count: int) -> int:
    """Send ``send_count`` frames on vcan0 from one socket; how many another socket receives."""
    import can

    sender = can.Bus(interface="socketcan", channel="vcan0")
    receiver = can.Bus(interface="socketcan", channel="vcan0")
    received = 0
    stop = threading.Event()

    def receive() -> None:  # concurrently: a socket buffer holds only a few hundred frames
        nonlocal received
        while not stop.is_set():
            if receiver.recv(0.05) is not None:
                received += 1

    thread = threading.Thread(target=receive)
    thread.start()
    try:
        for index in range(send_count):
            frame = can.Message(arbitration_id=0x123, data=index.to_bytes(2, "little"), is_extended_id=False)
            sender.send(frame)
            time.sleep(0.0005)
        time.sleep(0.5)
    finally:
        stop.set()
        thread.join()
        sender.shutdown()
        receiver.shutdown()
    return received


@pytest.fixture
def vcan0_with_netem_loss() -> Iterator[None]:
    if not Path("/sys/class/net/vcan0").exists():
        pytest.skip("vcan0 not present (this kernel has no CAN support; tests/test_vcan_vm.py runs it)")
    _sh("tc", "qdisc", "add", "dev", "vcan0", "root", "netem", "loss", "30%")
    try:
        yield
    finally:
        _sh("tc", "qdisc", "del", "dev", "vcan0", "root", check=False)


@pytest.mark.netem
@pytest.mark.vcan
@needs_netem
def test_netem_on_vcan0_without_echo_drops_nothing_local_receivers_see(vcan0_with_netem_loss: None) -> None:
    flags = Path("/sys/class/net/vcan0/flags").read_text()
    if int(flags, 16) & 0x40000:  # IFF_ECHO
        pytest.skip("vcan0 echoes here (vcan loaded with echo=1): the other test covers it")
    received = _count_received(400)
    counts = qdisc_counts("vcan0")
    assert counts["dropped"] > 60  # netem did drop (30 % of 400)...
    assert received == 400  # ...only the copy vcan discards: the CAN core looped every frame back first


@pytest.mark.netem
@pytest.mark.vcan
@needs_netem
@pytest.mark.skipif(not IN_VM, reason="reloads the vcan module with echo=1: only inside the throw-away VM")
def test_netem_on_an_echoing_vcan0_loses_what_it_drops(tmp_path: Path) -> None:
    # echo is a read-only module parameter: vcan0 is made again by a vcan loaded with echo=1.
    _sh("ip", "link", "del", "vcan0", check=False)
    _sh("rmmod", "vcan")
    _sh("modprobe", "vcan", "echo=1")
    _sh("ip", "link", "add", "dev", "vcan0", "type", "vcan")
    _sh("ip", "link", "set", "vcan0", "mtu", "72", "up")
    assert int(Path("/sys/class/net/vcan0/flags").read_text(), 16) & 0x40000  # IFF_ECHO
    _sh("tc", "qdisc", "add", "dev", "vcan0", "root", "netem", "loss", "30%")
    try:
        received = _count_received(400)
        counts = qdisc_counts("vcan0")
    finally:
        _sh("tc", "qdisc", "del", "dev", "vcan0", "root", check=False)
    assert counts["sent"] + counts["dropped"] == 400
    assert 60 < counts["dropped"] < 180  # 30 % of 400, within ±5 sigma
    assert received == counts["sent"]  # the kernel's count of what passed is what arrived


# ---- python-can udp_multicast in a namespace, netem on its lo ------------------------------------
@pytest.mark.netem
@pytest.mark.netns
@needs_netem
def test_netem_loss_under_udp_multicast_is_counted_exactly_by_the_hosts(tmp_path: Path) -> None:
    text = (REPO / "scenarios" / "paper.toml").read_text()
    text = text.replace('kind = "zenoh"', 'kind = "udp_multicast"')
    # A lost command costs the lockstep timeout in wall time: keep it short.
    text = text.replace('mode = "lockstep"', 'mode = "lockstep"\nlockstep_timeout_ms = 50.0')
    assert "udp_multicast" in text and "lockstep_timeout_ms" in text
    path = tmp_path / "paper-udp.toml"
    path.write_text(text)
    with network_namespace() as ns:
        # netem on UDP only (the frames' datagrams), so the kernel's count is of frames alone: a
        # prio qdisc whose third band is netem, and u32 filters sending UDP there. Multicast
        # listener reports and the like take the other bands, untouched.
        tc = [*_in(ns), "tc"]
        _sh(*tc, "qdisc", "add", "dev", "lo", "root", "handle", "1:", "prio")
        _sh(*tc, "qdisc", "add", "dev", "lo", "parent", "1:3", "handle", "30:", "netem", "loss", "2%")
        for protocol, match, prio in (("ipv6", "ip6", "1"), ("ip", "ip", "2")):
            _sh(*tc, "filter", "add", "dev", "lo", "parent", "1:", "protocol", protocol, "prio", prio,
                "u32", "match", match, "protocol", "17", "0xff", "flowid", "1:3")  # fmt: skip
        run = subprocess.run(
            [*_in(ns), *FJR, "run", str(path), "--duration", "0.3", "--out", str(tmp_path / "run"),
             "--no-progress"],
            capture_output=True, text=True, timeout=600, check=False,
        )  # fmt: skip
        counts = qdisc_counts("lo", ns)
    assert (tmp_path / "run" / "drive.json").exists(), f"exit {run.returncode}: {run.stderr[-3000:]}"
    drive = json.loads((tmp_path / "run" / "drive.json").read_text())
    controller = json.loads((tmp_path / "run" / "controller.json").read_text())
    assert drive["cycles"] == 300, run.stderr
    # Every datagram netem dropped was one frame one host sent and the other never got.
    missing = 0
    for sender, receiver in ((drive, controller), (controller, drive)):
        for name, sent in sender["streams"].items():
            got = receiver["streams"][name]
            missing += sent["sent"] - (got["received"] - got["duplicated"])
    assert counts["dropped"] > 10  # 2 % of ~1800 frames
    assert missing == counts["dropped"], (run.stderr, drive["streams"], controller["streams"])


# ---- Zenoh between two namespaces over a veth pair, netem delay on both ends --------------------
@pytest.fixture
def veth_pair_with_delay() -> Iterator[tuple[str, str]]:
    with (
        network_namespace(multicast_route=False) as drive_ns,
        network_namespace(multicast_route=False) as ctrl_ns,
    ):
        peer = ["peer", "name", "fjr-veth-c", "netns", ctrl_ns]
        _sh("ip", "-n", drive_ns, "link", "add", "fjr-veth-d", "type", "veth", *peer)
        ends = ((drive_ns, "fjr-veth-d", "10.203.0.1/24"), (ctrl_ns, "fjr-veth-c", "10.203.0.2/24"))
        for ns, device, address in ends:
            _sh("ip", "-n", ns, "addr", "add", address, "dev", device)
            _sh("ip", "-n", ns, "link", "set", device, "up")
            _sh(*_in(ns), "tc", "qdisc", "add", "dev", device, "root", "netem", "delay", "5ms")
        yield drive_ns, ctrl_ns


@pytest.mark.netem
@pytest.mark.netns
@needs_netem
def test_zenoh_lockstep_over_a_delayed_veth_equals_the_in_process_loop(
    veth_pair_with_delay: tuple[str, str], tmp_path: Path
) -> None:
    drive_ns, ctrl_ns = veth_pair_with_delay
    scenario = paper(0.2, **{"outputs.plots": False})
    path = tmp_path / "scenario.json"
    path.write_text(scenario.model_dump_json())
    endpoint = "tcp/10.203.0.1:7447"
    drive = subprocess.Popen(
        [*_in(drive_ns), *FJR, "drive", str(path), "--out", str(tmp_path / "drive"),
         "--listen", endpoint, "--no-bus-log"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    controller = subprocess.run(
        [*_in(ctrl_ns), *FJR, "controller", str(path), "--out", str(tmp_path / "ctrl"),
         "--connect", endpoint],
        capture_output=True, text=True, timeout=600, check=False,
    )  # fmt: skip
    _, drive_err = drive.communicate(timeout=120)
    assert drive.returncode == 0 and controller.returncode == 0, (drive_err, controller.stderr)
    in_process = paper(0.2, **{"transport.kind": "inprocess", "outputs.plots": False})
    reference = run_scenario(in_process, tmp_path / "ip", show_progress=False)
    assert reference.exit_code == 0
    a, b = plant_columns(tmp_path / "ip" / "plant.csv"), plant_columns(tmp_path / "drive" / "plant.csv")
    for name in STATE_COLUMNS:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    # The round trip the drive measured crossed netem's 5 ms twice.
    latency = json.loads((tmp_path / "drive" / "drive.json").read_text())["latency_us"]
    assert latency["p50"] >= 10_000
