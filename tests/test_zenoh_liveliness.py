"""Zenoh liveliness between real host processes: a vanished drive or controller is noticed.

Every session uses explicit tcp/127.0.0.1 endpoints with multicast scouting disabled (the transport
enforces it). The processes are the real hosts (``python -m bridge.hosts.drive_process``, ``python -m
controller``); the test's own session is a real Zenoh transport with the drive-protocol key map.
"""

from __future__ import annotations

import json
import queue
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from bridge.hosts.drive_host import run_drive_host
from bridge.hosts.gateway import run_gateway
from bridge.hosts.options import HostOptions
from bridge.hosts.wiring import ROLE_CONTROLLER, ROLE_DRIVE, open_for_role
from bridge.profiles.fjr.keys import DriveKeyMap, receive_ids
from bridge.scenario import SCENARIO_DIR, Scenario, load_scenario
from bridge.transport import Transport, free_tcp_port, open_transport

#: A killed process closes its TCP link at once; zenoh reports the token gone in milliseconds.
NOTICE_KILLED_S = 2.0


def _endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def _scenario(tmp_path: Path, duration_s: float, **overrides: object) -> tuple[Scenario, Path, str]:
    endpoint = _endpoint(free_tcp_port())
    base = load_scenario(SCENARIO_DIR / "paper.toml")
    scenario = base.with_overrides(
        **{"timing.duration_s": duration_s, "transport.zenoh.listen": [endpoint], **overrides}
    )
    path = tmp_path / "scenario.json"
    path.write_text(scenario.model_dump_json())
    return scenario, path, endpoint


class _Lines:
    """stdout lines of a child, read by a thread so waits stay bounded."""

    def __init__(self, process: subprocess.Popen[str]) -> None:
        self._lines: queue.Queue[str] = queue.Queue()
        assert process.stdout is not None
        stream = process.stdout
        threading.Thread(target=lambda: [self._lines.put(line) for line in stream], daemon=True).start()

    def wait_for_progress(self, cycles: int, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while (remaining := deadline - time.monotonic()) > 0:
            try:
                line = self._lines.get(timeout=remaining)
            except queue.Empty:
                break
            if json.loads(line).get("progress", 0) >= cycles:
                return
        raise AssertionError(f"drive host did not reach cycle {cycles} within {timeout} s")


@pytest.fixture
def children() -> Iterator[list[subprocess.Popen[str]]]:
    started: list[subprocess.Popen[str]] = []
    yield started
    for process in started:
        if process.poll() is None:
            process.kill()
        process.wait(10)


def _start(children: list[subprocess.Popen[str]], module: str, scenario_file: Path, out: Path,
           *extra: str) -> subprocess.Popen[str]:  # fmt: skip
    process = subprocess.Popen(
        [sys.executable, "-m", module, str(scenario_file), "--out", str(out), *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    children.append(process)
    return process


def _observer(role: str, scenario: Scenario, endpoint: str, listen: bool) -> Transport:
    """The test's own Zenoh session on the drive-protocol keys, announcing ``role``."""
    robot = scenario.transport.zenoh.robot
    where = {"listen": [endpoint]} if listen else {"connect": [endpoint]}
    ids = receive_ids(role, scenario.drive.node_ids, scenario.drive.feedback_layout)
    return open_transport("zenoh", robot, role=role, key_map=DriveKeyMap(robot), receive_ids=ids, **where)


def test_killed_drive_host_is_noticed_by_a_controller_session(
    tmp_path: Path, children: list[subprocess.Popen[str]]
) -> None:
    scenario, scenario_file, endpoint = _scenario(tmp_path, 1.0, **{"timing.startup_timeout_s": 20.0})
    drive = _start(children, "bridge.hosts.drive_process", scenario_file, tmp_path)
    with _observer(ROLE_CONTROLLER, scenario, endpoint, listen=False) as controller:
        assert controller.wait_for_peer(ROLE_DRIVE, 20.0), "drive host never announced itself"
        assert controller.alive_roles() == {ROLE_DRIVE, ROLE_CONTROLLER}
        killed_at = time.monotonic()
        drive.send_signal(signal.SIGKILL)
        assert controller.wait_for_peer_gone(ROLE_DRIVE, 10.0)
        noticed_s = time.monotonic() - killed_at
        assert noticed_s < NOTICE_KILLED_S, f"noticed after {noticed_s:.3f} s"
        assert controller.alive_roles() == {ROLE_CONTROLLER}
    assert drive.wait(10) == -signal.SIGKILL


def test_killed_controller_is_noticed_by_a_drive_session(
    tmp_path: Path, children: list[subprocess.Popen[str]]
) -> None:
    scenario, scenario_file, endpoint = _scenario(tmp_path, 1.0, **{"timing.startup_timeout_s": 20.0})
    # This session plays the drives (listening, as the drive emulator does); the controller connects.
    with _observer(ROLE_DRIVE, scenario, endpoint, listen=True) as drive:
        controller = _start(children, "bridge.hosts.controller_process", scenario_file, tmp_path)
        assert drive.wait_for_peer(ROLE_CONTROLLER, 20.0), "controller never announced itself"
        # The controller is really talking: its torque-limit configuration arrives on our keys.
        frame = drive.recv(10.0)
        assert frame is not None and frame.arbitration_id in (0x401, 0x402)
        killed_at = time.monotonic()
        controller.send_signal(signal.SIGKILL)
        assert drive.wait_for_peer_gone(ROLE_CONTROLLER, 10.0)
        noticed_s = time.monotonic() - killed_at
        assert noticed_s < NOTICE_KILLED_S, f"noticed after {noticed_s:.3f} s"


@pytest.mark.slow
def test_drive_host_that_gives_up_withdraws_its_token(
    tmp_path: Path, children: list[subprocess.Popen[str]]
) -> None:
    # No controller configures the drives: the host ends by itself (exit 3) and closes its session.
    scenario, scenario_file, endpoint = _scenario(tmp_path, 1.0, **{"timing.startup_timeout_s": 1.5})
    drive = _start(children, "bridge.hosts.drive_process", scenario_file, tmp_path)
    with _observer(ROLE_CONTROLLER, scenario, endpoint, listen=False) as controller:
        assert controller.wait_for_peer(ROLE_DRIVE, 20.0)
        assert controller.wait_for_peer_gone(ROLE_DRIVE, 20.0)
        assert drive.wait(10) == 3
    assert "no controller configured" in json.loads((tmp_path / "drive.json").read_text())["reason"]


# ---- hosts using liveliness: a vanished peer ends the wait at once ----------------------


@pytest.mark.slow
def test_controller_host_ends_early_when_the_drive_process_vanishes(
    tmp_path: Path, children: list[subprocess.Popen[str]]
) -> None:
    _, scenario_file, _ = _scenario(tmp_path, 30.0)
    drive = _start(
        children, "bridge.hosts.drive_process", scenario_file, tmp_path, "--progress", "--no-bus-log"
    )
    progress = _Lines(drive)
    controller = _start(children, "bridge.hosts.controller_process", scenario_file, tmp_path)
    progress.wait_for_progress(300, timeout=60)
    killed_at = time.monotonic()
    drive.send_signal(signal.SIGKILL)
    try:
        code = controller.wait(15)
    except subprocess.TimeoutExpired:
        pytest.fail("controller did not end within 15 s of the drive vanishing")
    ended_s = time.monotonic() - killed_at
    report = json.loads((tmp_path / "controller.json").read_text())
    assert code == 3
    assert "drive vanished" in report["reason"]
    assert ended_s < 2.0, f"controller ended {ended_s:.2f} s after the drive was killed"


@pytest.mark.slow
def test_drive_host_ends_early_when_the_controller_process_vanishes(
    tmp_path: Path, children: list[subprocess.Popen[str]]
) -> None:
    _, scenario_file, _ = _scenario(tmp_path, 30.0)  # default lockstep_timeout_ms = 200
    drive = _start(
        children, "bridge.hosts.drive_process", scenario_file, tmp_path, "--progress", "--no-bus-log"
    )
    progress = _Lines(drive)
    controller = _start(children, "bridge.hosts.controller_process", scenario_file, tmp_path)
    progress.wait_for_progress(300, timeout=60)
    killed_at = time.monotonic()
    controller.send_signal(signal.SIGKILL)
    try:
        code = drive.wait(8)
    except subprocess.TimeoutExpired:
        pytest.fail("drive host did not end within 8 s of the controller vanishing")
    ended_s = time.monotonic() - killed_at
    report = json.loads((tmp_path / "drive.json").read_text())
    assert code == 3
    assert report["watchdog_trips"] == 2  # the simulated-time safety rule still trips
    assert "controller vanished" in report["reason"]
    assert ended_s < 3.0, f"drive host ended {ended_s:.2f} s after the controller was killed"


@pytest.mark.slow
def test_controller_behind_a_gateway_ends_early_when_the_drives_go_silent(
    tmp_path: Path, children: list[subprocess.Popen[str]]
) -> None:
    """Drive host and gateway threads on a ``virtual`` bus; the controller a process over Zenoh.

    When the drives stop, the gateway withdraws its ``drive`` token after ``drive_silence_s``.
    """
    scenario, scenario_file, endpoint = _scenario(tmp_path, 30.0)
    channel = f"live-{uuid.uuid4().hex[:8]}"
    drive_scenario = scenario.with_overrides(**{"transport.kind": "virtual", "transport.channel": channel})
    stop_gateway, stop_drive, ready = threading.Event(), threading.Event(), threading.Event()
    cycles: list[int] = []
    gateway_options = {
        "out_dir": tmp_path,
        "can_kind": "virtual",
        "can_channel": channel,
        "zenoh_listen": [endpoint],
        "stop_event": stop_gateway,
        "drive_silence_s": 0.5,
        "ready": lambda _info: ready.set(),
    }
    gateway = threading.Thread(target=run_gateway, args=(scenario,), kwargs=gateway_options)

    def drive_host() -> None:
        options = HostOptions(
            out_dir=tmp_path, stop=stop_drive, bus_log=False, progress=lambda k, _n: cycles.append(k)
        )
        with open_for_role(drive_scenario, ROLE_DRIVE) as transport:
            run_drive_host(drive_scenario, transport, options)

    drive = threading.Thread(target=drive_host)
    gateway.start()
    try:
        assert ready.wait(20.0)
        drive.start()
        controller = _start(children, "bridge.hosts.controller_process", scenario_file, tmp_path)
        deadline = time.monotonic() + 60
        while (not cycles or cycles[-1] < 300) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert cycles and cycles[-1] >= 300, "the run did not get going"
        stopped_at = time.monotonic()
        stop_drive.set()  # the drives stop answering (as if unplugged behind the gateway)
        drive.join(10)
        try:
            code = controller.wait(15)
        except subprocess.TimeoutExpired:
            pytest.fail("controller did not end within 15 s of the drives going silent")
        ended_s = time.monotonic() - stopped_at
        report = json.loads((tmp_path / "controller.json").read_text())
        assert code == 3
        assert "drive vanished" in report["reason"]
        assert ended_s < 0.5 + 2.0, f"controller ended {ended_s:.2f} s after the drives stopped"
    finally:
        stop_drive.set()
        stop_gateway.set()
        if drive.is_alive():
            drive.join(10)
        gateway.join(10)
