"""Zenoh ↔ CAN gateway with real parts: Zenoh sessions on tcp/127.0.0.1 (multicast scouting off),
python-can ``virtual`` buses in this process, and ``udp_multicast`` only inside a network namespace
the test creates. The end-to-end tests compare the drive's plant trajectory with the in-process
closed loop (an independent path: no transport, no gateway) to 1e-12.
"""

from __future__ import annotations

import json
import random
import subprocess
import sys
import threading
import time
import uuid
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from netns_util import netns_command

from bridge.cycle.loop import run_closed_loop
from bridge.hosts.drive_host import run_drive_host
from bridge.hosts.gateway import (
    CAN_TO_ZENOH,
    ZENOH_TO_CAN,
    Gateway,
    GatewayError,
    LivelinessStandIn,
    gateway_ids,
    main,
    run_gateway,
)
from bridge.hosts.options import HostOptions
from bridge.hosts.wiring import ROLE_CONTROLLER, ROLE_DRIVE, open_for_role
from bridge.profiles.fjr.keys import DriveKeyMap, receive_ids
from bridge.protocol import layout
from bridge.results.records import read_csv
from bridge.run import run_scenario
from bridge.scenario import SCENARIO_DIR, Scenario, load_scenario
from bridge.transport import Frame, Transport, free_tcp_port, open_transport

ROBOT = "gw"
NODES = [1, 2]
STATE_COLUMNS = ("q[1]", "q[2]", "qd[1]", "qd[2]", "qm[1]", "qm[2]", "qmd[1]", "qmd[2]",
                 "tau_applied[1]", "tau_applied[2]")  # fmt: skip
# The controller's messages (Zenoh → CAN) and the drives' messages (CAN → Zenoh) for nodes 1, 2,
# written out from the DBC's id scheme (function code << 7 | node) rather than taken from wiring.
TO_CAN_IDS = {0x101, 0x102, 0x401, 0x402}
SYNC_ID = 0x080


def _endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def _drain(transport: Transport, count: int, timeout: float) -> list[Frame]:
    """Up to ``count`` frames, waiting at most ``timeout`` s in total."""
    frames: list[Frame] = []
    deadline = time.monotonic() + timeout
    while len(frames) < count and (remaining := deadline - time.monotonic()) > 0:
        frame = transport.recv(min(remaining, 0.2))
        if frame is not None:
            frames.append(frame)
    return frames


def _by_id(frames: list[Frame]) -> dict[int, list[bytes]]:
    grouped: dict[int, list[bytes]] = defaultdict(list)
    for frame in frames:
        grouped[frame.arbitration_id].append(frame.data)
    return dict(grouped)


@pytest.fixture
def bench() -> Iterator[tuple[Transport, Transport, Transport, Transport]]:
    """controller (Zenoh) ⇄ [gateway Zenoh side | gateway CAN side] ⇄ drives (virtual bus).

    The gateway's sides subscribe to everything, so the Gateway's own id sets decide.
    """
    port = free_tcp_port()
    channel = f"gw-{uuid.uuid4().hex[:8]}"
    key_map = DriveKeyMap(ROBOT)
    with (
        open_transport("zenoh", ROBOT, role="gateway", key_map=key_map, listen=[_endpoint(port)]) as gw_zenoh,
        open_transport("zenoh", ROBOT, role="controller", key_map=key_map, connect=[_endpoint(port)]) as ctrl,
        open_transport("virtual", channel) as gw_can,
        open_transport("virtual", channel) as drives,
    ):
        assert ctrl.wait_for_peer("gateway", 10.0)
        assert gw_zenoh.wait_for_peer("controller", 10.0)
        yield ctrl, gw_zenoh, gw_can, drives


def _to_zenoh_ids() -> set[int]:
    # Sync, compact feedback (0x500), status (0x300), counters (0x380), limit ack (0x480) for nodes 1, 2.
    return {SYNC_ID} | {base + node for base in (0x500, 0x300, 0x380, 0x480) for node in NODES}


def test_id_sets_match_the_dbc_id_scheme() -> None:
    scenario = load_scenario(SCENARIO_DIR / "paper.toml")
    to_can, to_zenoh = gateway_ids(scenario)
    assert set(to_can) == TO_CAN_IDS
    expected = {SYNC_ID}
    feedback = {"compact": (0x500,), "split": (0x180, 0x200), "fd": (0x280,)}[scenario.drive.feedback_layout]
    for base in (*feedback, 0x300, 0x380, 0x480):
        expected |= {base + node for node in NODES}
    assert set(to_zenoh) == expected


def test_frames_cross_both_ways_with_exact_bytes_ids_order_and_counts(
    bench: tuple[Transport, Transport, Transport, Transport],
) -> None:
    ctrl, gw_zenoh, gw_can, drives = bench
    rng = random.Random(5)
    to_zenoh_ids = _to_zenoh_ids()
    gateway = Gateway(gw_zenoh, gw_can, to_can_ids=TO_CAN_IDS, to_zenoh_ids=to_zenoh_ids)
    n_each = 300

    def random_frames(ids: set[int]) -> list[Frame]:
        return [Frame(rng.choice(sorted(ids)), rng.randbytes(rng.randint(0, 8))) for _ in range(n_each)]

    downlink, uplink = random_frames(TO_CAN_IDS), random_frames(to_zenoh_ids)
    with gateway:
        # Interleave the two directions so both threads work at the same time.
        for down, up in zip(downlink, uplink, strict=True):
            ctrl.send(down)
            drives.send(up)
        at_drives = _drain(drives, n_each, timeout=20.0)
        at_ctrl = _drain(ctrl, n_each, timeout=20.0)
        assert drives.recv(0.2) is None and ctrl.recv(0.0) is None  # nothing extra
    assert gateway.stop(timeout=1.0)
    # Exact ids and bytes; order kept per id (Zenoh orders per key, not across keys).
    assert _by_id(at_drives) == _by_id(downlink)
    assert _by_id(at_ctrl) == _by_id(uplink)
    assert all(not f.is_fd and not f.is_extended_id for f in at_drives + at_ctrl)
    stats = gateway.stats()
    for direction in (ZENOH_TO_CAN, CAN_TO_ZENOH):
        assert stats[direction]["forwarded"] == n_each
        assert stats[direction]["dropped"] == 0
        assert stats[direction]["errors"] == 0
        residence = stats[direction]["residence_us"]
        assert residence["count"] == n_each and 0 < residence["p50"] <= residence["max"]
    assert stats["failure"] is None
    assert gw_can.counters.sent == n_each and gw_zenoh.counters.sent == n_each


def test_unmapped_ids_are_counted_as_dropped_and_not_forwarded(
    bench: tuple[Transport, Transport, Transport, Transport],
) -> None:
    ctrl, gw_zenoh, gw_can, drives = bench
    gateway = Gateway(gw_zenoh, gw_can, to_can_ids=TO_CAN_IDS, to_zenoh_ids=_to_zenoh_ids())
    with gateway:
        # A controller publishing a drive's message and a node outside the scenario: not forwarded.
        ctrl.send(Frame(0x501, b"\x01"))  # feedback of node 1: CAN → Zenoh only
        ctrl.send(Frame(0x103, b"\x02"))  # torque command of node 3: not in the scenario
        ctrl.send(Frame(0x101, b"\x03"))  # forwarded
        # On the bus: an id outside the drive protocol, a command (wrong direction), a Sync (forwarded).
        drives.send(Frame(0x7FF, b"\x04"))
        drives.send(Frame(0x102, b"\x05"))
        drives.send(Frame(SYNC_ID, b"\x06"))
        assert [(f.arbitration_id, f.data) for f in _drain(drives, 1, 10.0)] == [(0x101, b"\x03")]
        assert [(f.arbitration_id, f.data) for f in _drain(ctrl, 1, 10.0)] == [(SYNC_ID, b"\x06")]
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and (
            gateway.stats()[ZENOH_TO_CAN]["dropped"] < 2 or gateway.stats()[CAN_TO_ZENOH]["dropped"] < 2
        ):
            time.sleep(0.01)
        assert drives.recv(0.2) is None and ctrl.recv(0.0) is None
    stats = gateway.stats()
    for direction in (ZENOH_TO_CAN, CAN_TO_ZENOH):
        assert stats[direction]["forwarded"] == 1
        assert stats[direction]["dropped"] == stats[direction]["dropped_unmapped"] == 2
        assert stats[direction]["errors"] == 0


def test_send_failure_is_counted_and_the_gateway_keeps_forwarding(
    bench: tuple[Transport, Transport, Transport, Transport],
) -> None:
    ctrl, gw_zenoh, gw_can, drives = bench
    # No id filter CAN → Zenoh: an id the drive key map does not know fails in the Zenoh send
    # (frame by frame: a bundle carries any id, so bundling is off here).
    gateway = Gateway(gw_zenoh, gw_can, to_can_ids=TO_CAN_IDS, to_zenoh_ids=None, bundle_window_s=None)
    with gateway:
        drives.send(Frame(0x7FF, b"\x01"))
        drives.send(Frame(0x301, b"\x02"))
        assert [(f.arbitration_id, f.data) for f in _drain(ctrl, 1, 10.0)] == [(0x301, b"\x02")]
    stats = gateway.stats()[CAN_TO_ZENOH]
    counts = (stats["forwarded"], stats["dropped_send_failed"], stats["dropped"], stats["errors"])
    assert counts == (1, 1, 1, 1)
    assert "0x7FF" in stats["last_error"]


def test_a_cycle_on_can_travels_as_one_bundle_up_to_its_sync(
    bench: tuple[Transport, Transport, Transport, Transport],
) -> None:
    ctrl, gw_zenoh, gw_can, drives = bench
    # Count the samples on the wire with a zenoh session of its own (not our transport).
    import zenoh

    config = zenoh.Config()
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("connect/endpoints", json.dumps(gw_zenoh.listen_endpoints))  # type: ignore[attr-defined]
    samples: list[str] = []
    with zenoh.open(config) as spy:
        spy.declare_subscriber(f"fjr/{ROBOT}/**", lambda sample: samples.append(str(sample.key_expr)))
        time.sleep(0.5)
        gateway = Gateway(gw_zenoh, gw_can, to_can_ids=TO_CAN_IDS, closing_ids=[SYNC_ID])
        with gateway:
            cycle = [Frame(0x301, b"\x01" * 8), Frame(0x302, b"\x02" * 8), Frame(SYNC_ID, b"\x07")]
            drives.send_many(cycle)
            received = _drain(ctrl, 3, 10.0)
            time.sleep(0.2)
    assert received == cycle  # in order, every frame
    assert samples == [f"fjr/{ROBOT}/bundle/gateway"]  # one sample for the whole cycle


def test_stop_is_bounded_and_a_closed_side_is_reported_as_failure(
    bench: tuple[Transport, Transport, Transport, Transport],
) -> None:
    _ctrl, gw_zenoh, gw_can, _drives = bench
    gateway = Gateway(gw_zenoh, gw_can, poll_s=0.05).start()
    assert gateway.running
    gw_can.close()  # the CAN side goes away under the gateway
    deadline = time.monotonic() + 5.0
    while gateway.failure is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert gateway.failure is not None and gateway.failure.startswith(CAN_TO_ZENOH)
    started = time.monotonic()
    assert gateway.stop(timeout=2.0)
    assert time.monotonic() - started < 1.0
    assert not gateway.running


def test_bad_arguments_raise_gateway_error() -> None:
    with open_transport("virtual", "gw-bad") as bus:
        with pytest.raises(GatewayError, match=r"must be a bridge\.transport\.Transport"):
            Gateway(object(), bus)  # type: ignore[arg-type]
        with pytest.raises(GatewayError, match="two different transports"):
            Gateway(bus, bus)
        with pytest.raises(GatewayError, match="needs a Zenoh transport"):
            LivelinessStandIn(bus)


def test_drive_token_follows_can_traffic(bench: tuple[Transport, Transport, Transport, Transport]) -> None:
    ctrl, gw_zenoh, gw_can, drives = bench
    stand_in = LivelinessStandIn(gw_zenoh)
    stand_in.declare()
    assert ctrl.wait_for_peer("drive", 5.0)
    gateway = Gateway(gw_zenoh, gw_can, stand_in=stand_in, drive_silence_s=0.3)
    with gateway:
        time.sleep(0.5)
        assert ctrl.peer_alive("drive")  # no CAN traffic yet: the token stays (start-up)
        drives.send(Frame(SYNC_ID, b"\x00"))
        assert _drain(ctrl, 1, 5.0)
        silent_from = time.monotonic()
        assert ctrl.wait_for_peer_gone("drive", 5.0)
        assert 0.25 < time.monotonic() - silent_from < 3.0
        assert ctrl.peer_alive("gateway")
        drives.send(Frame(SYNC_ID, b"\x01"))
        assert ctrl.wait_for_peer("drive", 5.0)
    assert gateway.stats()["drive_token"] == {"declared": True, "declarations": 2, "withdrawals": 1}
    stand_in.withdraw()
    assert ctrl.wait_for_peer_gone("drive", 5.0)


# ---- end to end ---------------------------------------------------------------------------
def _paper(duration_s: float, **overrides: object) -> Scenario:
    base = load_scenario(SCENARIO_DIR / "paper.toml")
    return base.with_overrides(**{"timing.duration_s": duration_s, **overrides})


def _assert_plant_equals_in_process(run_dir: Path, scenario: Scenario) -> None:
    reference = run_closed_loop(scenario, quantize=True)
    header, data = read_csv(run_dir / "plant.csv")
    assert len(data) == round(scenario.timing.duration_s / scenario.timing.step_s)
    for name in STATE_COLUMNS:
        np.testing.assert_allclose(
            data[:, header.index(name)], reference.drive_record.column(name), rtol=0, atol=1e-12, err_msg=name
        )


def _communicate(process: subprocess.Popen[str], timeout: float, name: str) -> tuple[int, str]:
    try:
        _, stderr = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        _, stderr = process.communicate(timeout=10)
        pytest.fail(f"{name} did not finish within {timeout} s: {stderr[-2000:]}")
    return process.returncode, stderr


def _read_ready(process: subprocess.Popen[str], timeout: float) -> dict:
    """The gateway's first stdout line, ``{"ready": true, ...}``, read in a thread (bounded)."""
    assert process.stdout is not None
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.append(process.stdout.readline()), daemon=True)  # type: ignore[union-attr]
    reader.start()
    reader.join(timeout)
    if not lines or not lines[0].strip():
        process.kill()
        _, stderr = process.communicate(timeout=10)
        pytest.fail(f"gateway did not report ready within {timeout} s: {stderr[-2000:]}")
    return json.loads(lines[0])


#: Seeded faults at the drive's side of the CAN bus: the gateway path equals the in-process loop too.
GATEWAY_FAULTS = {
    "seed": 3,
    "rule": [
        {"stream": "command", "loss": 2.0, "duplicate": 1.0},
        {"stream": "feedback", "delay_ms": 1.0, "reorder": 90.0},
    ],
}


@pytest.mark.parametrize("case", ["clean", "faults", "odrive", "cia402"])
@pytest.mark.slow
def test_controller_over_zenoh_gateway_virtual_bus_drive_threads_equals_in_process(
    tmp_path: Path, case: str
) -> None:
    """Drive host and gateway as threads sharing a ``virtual`` bus; the controller a separate process.
    Cases: the fjr protocol clean and with seeded faults, and the odrive and cia402 profiles' frames."""
    port = free_tcp_port()
    channel = f"gw-e2e-{uuid.uuid4().hex[:8]}"
    scenario = _paper(1.0, **{"transport.zenoh.listen": [_endpoint(port)]})
    faults = GATEWAY_FAULTS if case == "faults" else None
    if faults is not None:
        scenario = scenario.with_overrides(faults=faults)
    if case in ("odrive", "cia402"):
        scenario = scenario.with_overrides(**{"drive.profile": case})
    drive_scenario = scenario.with_overrides(**{"transport.kind": "virtual", "transport.channel": channel})
    scenario_file = tmp_path / "scenario.json"
    scenario_file.write_text(scenario.model_dump_json())
    stop = threading.Event()
    ready = threading.Event()
    codes: dict[str, int] = {}

    def gateway_thread() -> None:
        codes["gateway"] = run_gateway(
            scenario,
            out_dir=tmp_path,
            can_kind="virtual",
            can_channel=channel,
            zenoh_listen=[_endpoint(port)],
            stop_event=stop,
            duration_s=120.0,
            ready=lambda _info: ready.set(),
        )

    def drive_thread() -> None:
        with open_for_role(drive_scenario, ROLE_DRIVE) as transport:
            options = HostOptions(out_dir=tmp_path, bus_log=False)
            codes["drive"] = run_drive_host(drive_scenario, transport, options)

    threads = [threading.Thread(target=gateway_thread), threading.Thread(target=drive_thread)]
    threads[0].start()
    assert ready.wait(20.0), "gateway did not open both sides"
    threads[1].start()
    controller = subprocess.Popen(
        [sys.executable, "-m", "bridge.hosts.controller_process", str(scenario_file), "--out", str(tmp_path)],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        code, stderr = _communicate(controller, 180, "controller")
        assert code == 0, stderr
        threads[1].join(60)
        assert not threads[1].is_alive() and codes["drive"] == 0
    finally:
        stop.set()
        for thread in threads:
            thread.join(30)
        if controller.poll() is None:
            controller.kill()
    assert codes["gateway"] == 130  # ended by the stop event
    report = json.loads((tmp_path / "gateway.json").read_text())
    drive = json.loads((tmp_path / "drive.json").read_text())
    ctrl = json.loads((tmp_path / "controller.json").read_text())
    # Every frame the controller sent crossed to the drives and vice versa.
    assert report[ZENOH_TO_CAN]["forwarded"] == ctrl["transport_counters"]["sent"]
    assert report[ZENOH_TO_CAN]["forwarded"] == drive["transport_counters"]["received"]
    assert report[CAN_TO_ZENOH]["forwarded"] == drive["transport_counters"]["sent"]
    if case in ("odrive", "cia402"):
        # These drives speak before they are spoken to (ODrive Heartbeats from power-on, CANopen
        # boot-up messages): the ones sent before the controller's session existed reach nobody.
        before_the_controller = report[CAN_TO_ZENOH]["forwarded"] - ctrl["transport_counters"]["received"]
        assert 0 <= before_the_controller <= 60
        assert ctrl["streams"]["feedback"]["received"] == drive["streams"]["feedback"]["sent"]
    else:
        assert report[CAN_TO_ZENOH]["forwarded"] == ctrl["transport_counters"]["received"]
    for direction in (ZENOH_TO_CAN, CAN_TO_ZENOH):
        assert report[direction]["dropped"] == 0 and report[direction]["errors"] == 0
    if faults is None:
        assert drive["streams"]["command"]["lost"] == 0
        _assert_plant_equals_in_process(tmp_path, scenario)
        return
    # The faults' own run in one process: the same plant, the same accounting.
    in_process = scenario.with_overrides(**{"transport.kind": "inprocess", "outputs.plots": False})
    reference = run_scenario(in_process, tmp_path / "ip", show_progress=False)
    assert reference.exit_code == 0, reference.message
    header, data = read_csv(tmp_path / "plant.csv")
    ref_header, ref_data = read_csv(tmp_path / "ip" / "plant.csv")
    for name in STATE_COLUMNS:
        np.testing.assert_array_equal(data[:, header.index(name)], ref_data[:, ref_header.index(name)], name)
    ref_drive = json.loads((tmp_path / "ip" / "drive.json").read_text())
    assert drive["faults"] == ref_drive["faults"]
    assert drive["streams"]["command"] == ref_drive["streams"]["command"]
    assert drive["faults"]["command"]["injected"]["loss"] > 0


@pytest.mark.netns
def test_controller_zenoh_gateway_udp_multicast_drive_in_netns_equals_in_process(
    netns: str, tmp_path: Path
) -> None:
    """The issue's test: three processes in a namespace.

    controller ⇄ Zenoh (tcp/127.0.0.1) ⇄ gateway ⇄ udp_multicast ⇄ drive emulator.
    """
    port = free_tcp_port()  # a fresh namespace has no bound ports; any free number works
    endpoint = _endpoint(port)
    scenario = _paper(1.0, **{"transport.zenoh.listen": [endpoint]})
    scenario_file = tmp_path / "scenario.json"
    scenario_file.write_text(scenario.model_dump_json())
    common = {"stderr": subprocess.PIPE, "text": True}
    gateway_args = ["-m", "bridge.hosts.gateway", str(scenario_file), "--can-interface", "udp_multicast",
                    "--zenoh-listen", endpoint, "--out", str(tmp_path), "--idle-timeout", "3",
                    "--duration", "180"]  # fmt: skip
    gateway = subprocess.Popen(
        netns_command(netns, gateway_args),
        stdout=subprocess.PIPE,
        **common,
    )
    processes = [gateway]
    try:
        info = _read_ready(gateway, 30.0)
        assert info["zenoh_listen"] == [endpoint] and info["can"]["interface"] == "udp_multicast"
        drive_args = ["-m", "bridge.hosts.drive_process", str(scenario_file), "--out", str(tmp_path),
                      "--transport", "udp_multicast"]  # fmt: skip
        drive = subprocess.Popen(
            netns_command(netns, drive_args),
            **common,
        )
        processes.append(drive)
        controller = subprocess.Popen(
            netns_command(
                netns, ["-m", "bridge.hosts.controller_process", str(scenario_file), "--out", str(tmp_path)]
            ),
            **common,
        )
        processes.append(controller)
        for process, name in ((controller, "controller"), (drive, "drive host"), (gateway, "gateway")):
            code, stderr = _communicate(process, 180, name)
            assert code == 0, f"{name}: {stderr[-2000:]}"
    finally:
        for process in processes:
            if process.poll() is None:
                process.kill()
                process.wait(10)
    report = json.loads((tmp_path / "gateway.json").read_text())
    assert report["reason"].startswith("idle for 3 s")
    drive_report = json.loads((tmp_path / "drive.json").read_text())
    ctrl_report = json.loads((tmp_path / "controller.json").read_text())
    assert len({report["pid"], drive_report["pid"], ctrl_report["pid"]}) == 3
    assert report[ZENOH_TO_CAN]["forwarded"] == ctrl_report["transport_counters"]["sent"]
    assert report[CAN_TO_ZENOH]["forwarded"] == drive_report["transport_counters"]["sent"]
    assert drive_report["streams"]["command"]["lost"] == 0
    _assert_plant_equals_in_process(tmp_path, scenario)


def test_cli_rejects_bad_input_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([str(tmp_path / "missing.toml"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.toml" in err[0]
    assert main([str(SCENARIO_DIR / "paper.toml"), "--duration", "-1", "--out", str(tmp_path)]) == 2
    assert "--duration must be >= 0" in capsys.readouterr().err
    code = main([str(SCENARIO_DIR / "paper.toml"), "--can-interface", "no_such_can", "--out", str(tmp_path),
                 "--zenoh-listen", _endpoint(free_tcp_port()), "--duration", "5"])  # fmt: skip
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no_such_can" in err[0]
    report = json.loads((tmp_path / "gateway.json").read_text())
    assert report["exit_code"] == 2 and "no_such_can" in report["reason"]


@pytest.mark.slow
def test_cli_without_traffic_ends_after_idle_timeout_with_exit_3(tmp_path: Path) -> None:
    started = time.monotonic()
    channel = f"gw-idle-{uuid.uuid4().hex[:6]}"
    command = [sys.executable, "-m", "bridge.hosts.gateway", str(SCENARIO_DIR / "paper.toml"),
               "--can-channel", channel, "--zenoh-listen", _endpoint(free_tcp_port()),
               "--idle-timeout", "0.5", "--out", str(tmp_path)]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 3, result.stderr
    assert time.monotonic() - started < 30
    assert json.loads(result.stdout.splitlines()[0])["ready"] is True
    report = json.loads((tmp_path / "gateway.json").read_text())
    assert report["reason"] == "no frame in either direction within 0.5 s"
    assert report[ZENOH_TO_CAN]["forwarded"] == report[CAN_TO_ZENOH]["forwarded"] == 0


def test_keys_the_gateway_subscribes_are_the_controller_messages() -> None:
    # Zenoh → CAN keys for the paper scenario, written out by hand from docs/zenoh.md.
    key_map = DriveKeyMap("fjr")
    keys = sorted(key_map.key_for(i) for i in receive_ids(ROLE_DRIVE, NODES))
    assert keys == ["fjr/fjr/n1/torque_command", "fjr/fjr/n1/torque_limit_config",
                    "fjr/fjr/n2/torque_command", "fjr/fjr/n2/torque_limit_config"]  # fmt: skip
    assert key_map.key_for(layout.SYNC.arbitration_id(0)) == "fjr/fjr/all/sync"
    assert SYNC_ID in receive_ids(ROLE_CONTROLLER, NODES)


def test_register_adds_the_gateway_subcommand() -> None:
    import argparse

    from bridge.hosts.gateway import cmd_gateway, register

    parser = argparse.ArgumentParser(prog="fjr")
    register(parser.add_subparsers(dest="command", required=True))
    argv = ["gateway", "s.toml", "--can-interface", "socketcan", "--can-channel", "can0",
            "--zenoh-connect", "tcp/127.0.0.1:7447", "--zenoh-connect", "tcp/127.0.0.1:7448",
            "--duration", "2.5"]  # fmt: skip
    args = parser.parse_args(argv)
    assert args.handler is cmd_gateway
    assert (args.scenario, args.can_interface, args.can_channel) == ("s.toml", "socketcan", "can0")
    assert args.zenoh_connect == ["tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448"] and args.zenoh_listen is None
    assert (args.duration, args.idle_timeout, args.drive_silence, args.out) == (2.5, None, 2.0, ".")
