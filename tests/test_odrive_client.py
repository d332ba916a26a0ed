"""Proof against a client nobody here wrote: odrive-can's ``ODriveCAN`` (asyncio, python-can) brings
the emulated ODrive axes to closed loop, sets torque and reads the estimates, over a python-can
``virtual`` bus, with the real plant FMU behind the axes.

The 1 kHz loop below (wall clock: ODriveCAN's own timeouts are wall-clock) is this test's harness: it
steps the paper plant with each axis's torque and feeds the motor encoder estimates back, as the drive
host will once the profile is wired into runs.
"""

from __future__ import annotations

import asyncio
import json
import math
import signal
import struct
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import pytest

odrive_can = pytest.importorskip("odrive_can")

from netns_util import NetnsUnavailableError, netns_popen, network_namespace  # noqa: E402

from bridge.cycle.assembly import make_plant, plant_setup  # noqa: E402
from bridge.profiles.odrive.axis import OdriveAxis  # noqa: E402
from bridge.profiles.odrive.codec import OdriveCodec  # noqa: E402
from bridge.scenario import load_scenario, scenario_path  # noqa: E402

DT = 0.001
#: 0.2 N·m as the wire carries it (CANSimple's torque is a float32).
TORQUE_0 = struct.unpack("<f", struct.pack("<f", 0.2))[0]


class EmulatedOdrives:
    """The axes of node ids 0 and 1 in front of the paper plant's two joints, on a bus of their own."""

    def __init__(self, channel: str, watchdog_timeout_s: float, interface: str = "virtual") -> None:
        scenario = load_scenario(scenario_path("paper"))
        self.setup = plant_setup(scenario)
        self.plant = make_plant(scenario, self.setup)
        # Its twin with no torque: what the plant does by itself, to tell the torque's effect apart.
        self.free = make_plant(scenario, self.setup)
        self.torque_share: list[list[float]] = []  # per step: motor angle driven − free (rad)
        self.ratios = list(self.setup.gear_ratio)
        codec = OdriveCodec()
        self.axes = [
            OdriveAxis(node, codec, torque_limit_nm=0.8, watchdog_timeout_s=watchdog_timeout_s)
            for node in (0, 1)
        ]
        self.bus = can.Bus(interface=interface, channel=channel)
        self.stop = threading.Event()
        self.torques: list[list[float]] = []
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        start = time.monotonic()
        k = 0
        while not self.stop.is_set():
            now_s = k * DT
            while (message := self.bus.recv(0)) is not None:
                node = message.arbitration_id >> 5
                if node < len(self.axes):
                    for reply in self.axes[node].on_frame(
                        message.arbitration_id, bytes(message.data), message.is_remote_frame, now_s
                    ):
                        self._send(reply)
            # The FMU's torque input is link-referred (u = r · motor torque); ODrive speaks motor N·m.
            motor = [axis.torque_for_step(now_s) for axis in self.axes]
            self.torques.append(motor)
            self.plant.step(DT, [r * t for r, t in zip(self.ratios, motor, strict=True)])
            self.free.step(DT, [0.0, 0.0])
            values, free = self.plant.output_values(), self.free.output_values()
            self.torque_share.append([values[4 + i] - free[4 + i] for i in (0, 1)])
            for i, axis in enumerate(self.axes):
                # The motor encoder, in motor turns: the plant's motor angle is link-referred.
                axis.measured(
                    values[4 + i] * self.ratios[i] / (2 * math.pi),
                    values[6 + i] * self.ratios[i] / (2 * math.pi),
                )
                for frame in axis.cyclic_frames(now_s + DT):
                    self._send(frame)
            k += 1
            time.sleep(max(0.0, start + k * DT - time.monotonic()))

    def _send(self, frame: tuple[int, bytes]) -> None:
        self.bus.send(can.Message(arbitration_id=frame[0], data=frame[1], is_extended_id=False))

    def __enter__(self) -> EmulatedOdrives:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(5)
        self.bus.shutdown()
        self.plant.close()
        self.free.close()


def drive_with_odrive_can(interface: str, channel: str) -> dict:
    """What ODriveCAN does with two axes (start, closed loop, torque, Get_Torques, silence)."""
    estimates: dict[int, list[dict]] = {0: [], 1: []}

    async def client() -> dict:
        clients = [
            odrive_can.ODriveCAN(axis, can.Bus(interface=interface, channel=channel)) for axis in (0, 1)
        ]
        setpoints = [0.0, 0.0]
        feeding = True

        async def feed() -> None:
            # A torque stream every 10 ms keeps the 50 ms watchdog fed, as a real client's loop does
            # (ODriveCAN's set_axis_state waits for a Heartbeat and sends nothing meanwhile).
            while feeding:
                for odrv, torque in zip(clients, setpoints, strict=True):
                    odrv.set_input_torque(torque)
                await asyncio.sleep(0.01)

        for odrv in clients:
            odrv.feedback_callback = lambda msg, o: estimates[o.axis_id].append(msg.data)
            await odrv.start()  # waits for the first Heartbeat
            odrv.check_alive()
            odrv.check_errors()
        feeder = asyncio.create_task(feed())
        for odrv in clients:
            odrv.set_controller_mode("TORQUE_CONTROL", "PASSTHROUGH")
            odrv.set_limits(velocity_limit=40.0, current_limit=20.0)
            await odrv.set_axis_state("CLOSED_LOOP_CONTROL")  # waits for the Heartbeat to say so
        estimates_before = [len(estimates[a]) for a in (0, 1)]
        setpoints[:] = [0.2, -0.5]  # 0.3 s of +0.2 N·m on axis 0 and -0.5 on axis 1
        await asyncio.sleep(0.3)
        torques = await clients[1]._request("Get_Torques")  # odrive-can has no public getter for it
        result = {
            "estimates_during": [len(estimates[a]) - estimates_before[a] for a in (0, 1)],
            "torques_1": torques,
        }
        feeding = False
        await feeder
        # Silence: the watchdog (50 ms) must drop both axes to IDLE with its error.
        await asyncio.sleep(0.3)
        result["state"] = [str(odrv.axis_state) for odrv in clients]  # (cantools' named values)
        result["errors"] = [str(odrv._last_heartbeat.data["Axis_Error"]) for odrv in clients]
        for odrv in clients:
            odrv.stop()
        return result

    result = asyncio.run(asyncio.wait_for(client(), 30))
    return result


def test_odrive_can_client_runs_the_emulated_axes_in_closed_loop_torque_control() -> None:
    channel = f"odrive-{uuid.uuid4().hex[:8]}"
    with EmulatedOdrives(channel, watchdog_timeout_s=0.05) as drives:
        result = drive_with_odrive_can("virtual", channel)
    check_client_result(
        result, drives.torques, drives.torque_share, [axis.watchdog_trips for axis in drives.axes]
    )


def check_client_result(
    result: dict, torques: list[list[float]], torque_share: list[list[float]], watchdog_trips: list[int]
) -> None:
    assert result["torques_1"] == {"Torque_Target": -0.5, "Torque_Estimate": -0.5}
    applied = [t for t in torques if t != [0.0, 0.0]]
    assert applied and {tuple(t) for t in applied} <= {(TORQUE_0, -0.5), (TORQUE_0, 0.0), (0.0, -0.5)}
    assert sum(t == [TORQUE_0, -0.5] for t in torques) > 200  # most of the 0.3 s at 1 kHz
    assert min(result["estimates_during"]) > 100  # the encoder estimates kept coming (1 kHz)
    # The plant answered: the torque's share of each motor's motion (driven minus the free twin)
    # went the way its torque pushed, over the steps it was applied.
    steps = [k for k, t in enumerate(torques) if t == [TORQUE_0, -0.5]]
    share = [torque_share[steps[-1]][i] - torque_share[steps[0]][i] for i in (0, 1)]
    assert share[0] > 0 > share[1]
    assert result["state"] == ["IDLE", "IDLE"]
    assert result["errors"] == ["WATCHDOG_TIMER_EXPIRED", "WATCHDOG_TIMER_EXPIRED"]
    assert watchdog_trips == [1, 1]


@pytest.mark.slow
def test_odrive_can_client_over_udp_multicast_between_two_processes_in_a_netns() -> None:
    # Each side in a process of its own inside a namespace made here (python-can's udp_multicast
    # loops frames back: the axes ignore their own, ODriveCAN filters by command).
    try:
        namespace = network_namespace()
        name = namespace.__enter__()
    except NetnsUnavailableError as exc:
        pytest.skip(str(exc))
    try:
        group = "239.74.163.9"
        drives = netns_popen(name, [__file__, "drives", group])
        try:
            assert drives.stdout is not None and drives.stdout.readline().strip() == "ready"
            client = netns_popen(name, [__file__, "client", group])
            out, err = client.communicate(timeout=60)
            assert client.returncode == 0, err
        finally:
            drives.terminate()
            drives_out, _drives_err = drives.communicate(timeout=20)
        result = json.loads(out.strip().splitlines()[-1])
        torques, share, trips = json.loads(drives_out.strip().splitlines()[-1])
        check_client_result(result, torques, share, trips)
    finally:
        namespace.__exit__(None, None, None)


def drive_fjr_drive_with_odrive_can(group: str) -> dict:
    """What ODriveCAN does against ``fjr drive --profile odrive``: start, closed loop, torque, its
    queries by remote frame (``_request``: Get_Torques, Get_Encoder_Estimates, Get_Error), silence."""
    estimates: dict[int, list[dict]] = {1: [], 2: []}

    async def client() -> dict:
        clients = [
            odrive_can.ODriveCAN(axis, can.Bus(interface="udp_multicast", channel=group)) for axis in (1, 2)
        ]
        setpoints, feeding = [0.0, 0.0], [True]

        async def feed() -> None:
            while feeding[0]:
                for odrv, torque in zip(clients, setpoints, strict=True):
                    odrv.set_input_torque(torque)
                await asyncio.sleep(0.01)

        for odrv in clients:
            odrv.feedback_callback = lambda msg, o: estimates[o.axis_id].append(msg.data)
            await odrv.start()  # the drive host's start-up Heartbeat
            odrv.check_errors()
        feeder = asyncio.create_task(feed())
        for odrv in clients:
            odrv.set_controller_mode("TORQUE_CONTROL", "PASSTHROUGH")
            await odrv.set_axis_state("CLOSED_LOOP_CONTROL")
        await asyncio.sleep(0.2)  # the drive host starts cycling: estimates at 1 kHz
        before = [len(estimates[a]) for a in (1, 2)]
        setpoints[:] = [0.2, -0.5]
        await asyncio.sleep(0.3)
        result = {"estimates_during": [len(estimates[a]) - before[a - 1] for a in (1, 2)]}

        async def ask(name: str) -> list[dict]:
            answers = [await odrv._request(name, timeout=1.0) for odrv in clients]
            return [{k: v if isinstance(v, int | float) else str(v) for k, v in a.items()} for a in answers]

        result["torques"] = await ask("Get_Torques")
        result["errors_queried"] = await ask("Get_Error")
        feeding[0] = False
        await feeder
        await asyncio.sleep(0.4)  # silence: the 20 ms watchdog trips; a Heartbeat every 100 ms says so
        result["errors_after"] = await ask("Get_Error")
        # Last: the estimates stream on the id this query shares, and odrive-can's one-slot response
        # queue can then keep a streamed frame for the next request (its race, not the drive's).
        result["estimates"] = await ask("Get_Encoder_Estimates")
        result["state"] = [str(odrv.axis_state) for odrv in clients]
        result["errors"] = [str(odrv._last_heartbeat.data["Axis_Error"]) for odrv in clients]
        for odrv in clients:
            odrv._running = False  # (stop() would send IDLE; the axes are IDLE already)
        return result

    return asyncio.run(asyncio.wait_for(client(), 60))


@pytest.mark.slow
def test_odrive_can_client_drives_fjr_drive_over_udp_multicast_in_a_netns(tmp_path: Path) -> None:
    # The product this time: `fjr drive --profile odrive` in realtime, the plant FMU behind its axes,
    # and ODriveCAN in another process, both inside a namespace made here.
    scenario = load_scenario(scenario_path("paper")).with_overrides(
        **{"timing.abort_after_lost_ms": 1000.0, "drive.watchdog_ms": 20.0}
    )
    scenario_file = tmp_path / "scenario.json"
    scenario_file.write_text(scenario.model_dump_json())
    try:
        namespace = network_namespace()
        name = namespace.__enter__()
    except NetnsUnavailableError as exc:
        pytest.skip(str(exc))
    group = "239.74.163.11"
    try:
        drive = netns_popen(
            name,
            [
                "-m", "bridge.cli", "drive", str(scenario_file), "--profile", "odrive", "--transport",
                "udp_multicast", "--channel", group, "--mode", "realtime", "--duration", "5",
                "--exit-on-controller-lost", "--out", str(tmp_path / "drive"),
            ],
        )  # fmt: skip
        try:
            time.sleep(3.0)  # the drive host is up (imports, the FMU) and sends its Heartbeat
            client = netns_popen(name, [__file__, "fjr-drive-client", group])
            out, err = client.communicate(timeout=90)
            assert client.returncode == 0, err
        finally:
            _drive_out, drive_err = drive.communicate(timeout=60)
    finally:
        namespace.__exit__(None, None, None)
    result = json.loads(out.strip().splitlines()[-1])
    assert min(result["estimates_during"]) > 200  # ~300 ms of 1 kHz encoder estimates per axis
    # The queries by remote frame, answered over udp_multicast by the emulated axes.
    assert [t["Torque_Target"] for t in result["torques"]] == [TORQUE_0, -0.5]
    assert all(set(e) == {"Pos_Estimate", "Vel_Estimate"} for e in result["estimates"])
    # Answered with the axis's error as its DBC names it (NONE, or already the watchdog's when this
    # loaded machine held the client's 10 ms feed past the 20 ms watchdog: seen under load).
    assert {e["Active_Errors"] for e in result["errors_queried"]} <= {"NONE", "WATCHDOG_TIMER_EXPIRED"}
    assert all("WATCHDOG_TIMER_EXPIRED" in str(e["Active_Errors"]) for e in result["errors_after"])
    assert result["state"] == ["IDLE", "IDLE"]
    assert result["errors"] == ["WATCHDOG_TIMER_EXPIRED", "WATCHDOG_TIMER_EXPIRED"]
    report = json.loads((tmp_path / "drive" / "drive.json").read_text())
    assert report["watchdog_trips"] == 2
    # The client vanished: the drive host ends the run as a lost controller, and says so.
    assert drive.returncode == 3 and "controller lost" in drive_err, drive_err[-2000:]
    assert report["profile"] == "odrive" and report["commands_applied"] > 50


def recover_fjr_drive_with_odrive_can(
    group: str, interface: str = "udp_multicast", silent_s: float = 0.5, answer_s: float = 1.0
) -> dict:
    """A master that falls silent, then clears the axes' errors and enables them again (one axis,
    node 1; node 2 is never touched): what powered ODrives let it do."""

    async def client() -> dict:
        odrv = odrive_can.ODriveCAN(1, can.Bus(interface=interface, channel=group))

        async def closed_loop() -> None:
            if answer_s <= 1.0:
                await odrv.set_axis_state("CLOSED_LOOP_CONTROL")  # (its own 1 s timeout)
                return
            # A slow machine (the VM's emulated CPU): the same request, waited for longer.
            odrv.set_axis_state_no_wait("CLOSED_LOOP_CONTROL")
            deadline = time.monotonic() + answer_s
            while odrv.axis_state != "CLOSED_LOOP_CONTROL" and time.monotonic() < deadline:
                await asyncio.sleep(0.05)

        await odrv.start()
        torque, feeding = [0.3], [True]

        async def feed() -> None:
            while feeding[0]:
                odrv.set_input_torque(torque[0])
                await asyncio.sleep(0.01)

        odrv.set_controller_mode("TORQUE_CONTROL", "PASSTHROUGH")
        feeder = asyncio.create_task(feed())
        await closed_loop()
        await asyncio.sleep(0.2)
        result = {"first": (await odrv._request("Get_Torques", timeout=answer_s))["Torque_Target"]}
        feeding[0] = False
        await feeder
        await asyncio.sleep(silent_s)  # silent: the watchdog trips, the drive process stays up
        result["silent"] = [str(odrv.axis_state), str(odrv._last_heartbeat.data["Axis_Error"])]
        odrv.clear_errors()
        torque[0], feeding[0] = -0.4, True
        feeder = asyncio.create_task(feed())
        await closed_loop()
        await asyncio.sleep(0.3)
        result["again"] = [str(odrv.axis_state), str(odrv._last_heartbeat.data["Axis_Error"])]
        result["torque_again"] = (await odrv._request("Get_Torques", timeout=answer_s))["Torque_Target"]
        feeding[0] = False
        await feeder
        odrv._running = False
        return result

    return asyncio.run(asyncio.wait_for(client(), 60))


@pytest.mark.slow
def test_fjr_drive_alone_stays_up_for_a_master_to_clear_and_re_enable_it(tmp_path: Path) -> None:
    # `fjr drive` alone: no start-up wait for every node, no end when the master falls silent — the
    # axis's own watchdog reaction (IDLE + WATCHDOG_TIMER_EXPIRED), then Clear_Errors and closed
    # loop give torque again; the process is still running until it is told to stop.
    # A 100 ms watchdog: the client feeds every 10 ms, and a loaded machine can hold it past 20 ms.
    scenario = load_scenario(scenario_path("paper")).with_overrides(**{"drive.watchdog_ms": 100.0})
    scenario_file = tmp_path / "scenario.json"
    scenario_file.write_text(scenario.model_dump_json())
    try:
        namespace = network_namespace()
        name = namespace.__enter__()
    except NetnsUnavailableError as exc:
        pytest.skip(str(exc))
    group = "239.74.163.12"
    try:
        drive = netns_popen(
            name,
            [
                "-m", "bridge.cli", "drive", str(scenario_file), "--profile", "odrive", "--transport",
                "udp_multicast", "--channel", group, "--mode", "realtime", "--duration", "60",
                "--out", str(tmp_path / "drive"),
            ],
        )  # fmt: skip
        try:
            time.sleep(3.0)
            client = netns_popen(name, [__file__, "fjr-drive-recover", group])
            out, err = client.communicate(timeout=90)
            assert client.returncode == 0, err
            time.sleep(0.5)  # silent again, for longer than the 100 ms a run would allow
            assert drive.poll() is None, "the drive process ended on its own"
            drive.send_signal(signal.SIGTERM)
        finally:
            _drive_out, drive_err = drive.communicate(timeout=60)
    finally:
        namespace.__exit__(None, None, None)
    result = json.loads(out.strip().splitlines()[-1])
    assert result["first"] == pytest.approx(0.3)
    assert result["silent"] == ["IDLE", "WATCHDOG_TIMER_EXPIRED"]
    assert result["again"] == ["CLOSED_LOOP_CONTROL", "NONE"]
    assert result["torque_again"] == pytest.approx(-0.4)
    assert drive.returncode == 143, drive_err[-2000:]  # SIGTERM: files written, as documented
    report = json.loads((tmp_path / "drive" / "drive.json").read_text())
    assert report["watchdog_trips"] >= 1 and report["commands_applied"] > 50


@pytest.mark.slow
def test_odrive_can_client_drives_fjr_drive_over_zenoh_through_fjr_gateway(tmp_path: Path) -> None:
    # A master on CAN, the drives on Zenoh: ODriveCAN on udp_multicast, `fjr gateway --drives-on
    # zenoh`, `fjr drive --transport zenoh` — its remote-frame queries cross the gateway and Zenoh
    # and come back answered; its commands give torque; clearing the watchdog error works too.
    scenario = load_scenario(scenario_path("paper")).with_overrides(
        **{"drive.profile": "odrive", "drive.watchdog_ms": 100.0}  # (a loaded machine: see above)
    )
    scenario_file = tmp_path / "scenario.json"
    scenario_file.write_text(scenario.model_dump_json())
    try:
        namespace = network_namespace()
        name = namespace.__enter__()
    except NetnsUnavailableError as exc:
        pytest.skip(str(exc))
    group, endpoint = "239.74.163.14", "tcp/127.0.0.1:7461"  # inside the namespace: its own loopback
    try:
        drive = netns_popen(
            name,
            [
                "-m", "bridge.cli", "drive", str(scenario_file), "--transport", "zenoh", "--listen", endpoint,
                "--mode", "realtime", "--duration", "60", "--out", str(tmp_path / "drive"),
            ],
        )  # fmt: skip
        gateway = netns_popen(
            name,
            [
                "-m", "bridge.cli", "gateway", str(scenario_file), "--can-interface", "udp_multicast",
                "--can-channel", group, "--zenoh-connect", endpoint, "--drives-on", "zenoh",
                "--drive-silence", "0", "--out", str(tmp_path / "gateway"),
            ],
        )  # fmt: skip
        try:
            assert '"ready": true' in gateway.stdout.readline()  # type: ignore[union-attr]
            time.sleep(3.0)  # the drive host is up and its Heartbeat crosses the gateway
            client = netns_popen(name, [__file__, "fjr-drive-recover", group])
            out, err = client.communicate(timeout=90)
            assert client.returncode == 0, err
            assert drive.poll() is None and gateway.poll() is None
        finally:
            for process in (gateway, drive):
                process.send_signal(signal.SIGTERM)
            _gateway_out, gateway_err = gateway.communicate(timeout=60)
            _drive_out, drive_err = drive.communicate(timeout=60)
    finally:
        namespace.__exit__(None, None, None)
    result = json.loads(out.strip().splitlines()[-1])
    assert result["first"] == pytest.approx(0.3)
    assert result["silent"] == ["IDLE", "WATCHDOG_TIMER_EXPIRED"]
    assert result["again"] == ["CLOSED_LOOP_CONTROL", "NONE"]
    assert result["torque_again"] == pytest.approx(-0.4)
    assert drive.returncode == 143, drive_err[-2000:]  # up until told to stop
    assert gateway.returncode == 130, gateway_err[-2000:]  # (SIGTERM: interrupted, documented)
    report = json.loads((tmp_path / "gateway" / "gateway.json").read_text())
    assert report["drives_on"] == "zenoh"
    assert report["can_to_zenoh"]["forwarded"] > 50 and report["zenoh_to_can"]["forwarded"] > 500, report


@pytest.mark.vcan
@pytest.mark.slow
def test_odrive_can_client_drives_fjr_drive_on_vcan0(tmp_path: Path) -> None:
    # The same master on a real SocketCAN bus (vcan0, inside the vcan VM): ODriveCAN on python-can's
    # socketcan interface, `fjr drive --transport socketcan`; its remote-frame query is answered,
    # silence gives IDLE + WATCHDOG_TIMER_EXPIRED, Clear_Errors and closed loop give torque again.
    # Not among the VM's gated tests (tests/test_vcan_vm.py): under its emulated CPU it passed 1 run
    # of 5 (2026-12-23), odrive-can's reader falling seconds behind (set_axis_state's fixed 1 s, a
    # 5 s Get_Torques); it runs wherever vcan0 exists on real hardware speed.
    # The VM's emulated CPU runs Python ~15x slower than this machine: a 500 ms watchdog, and the
    # cycle at 10 ms, a real ODrive's default encoder message rate (at 1 kHz the client's reader
    # thread, one asyncio hand-off per frame, fell seconds behind the Heartbeats there).
    if not Path("/sys/class/net/vcan0").exists():
        pytest.skip("needs vcan0 (tests/test_vcan_vm.py runs this inside the vcan VM)")
    scenario = load_scenario(scenario_path("paper")).with_overrides(
        **{"drive.watchdog_ms": 500.0, "timing.step_s": 0.01}
    )
    scenario_file = tmp_path / "scenario.json"
    scenario_file.write_text(scenario.model_dump_json())
    out_dir = tmp_path / "drive"
    drive = subprocess.Popen(
        [
            sys.executable, "-m", "bridge.cli", "drive", str(scenario_file), "--profile", "odrive",
            "--transport", "socketcan", "--channel", "vcan0", "--mode", "realtime", "--duration", "120",
            "--out", str(out_dir),
        ],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 180  # up once its record exists (the bus is open by then)
        while not (out_dir / "plant.csv").exists() and drive.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)
        client = subprocess.run(
            [sys.executable, __file__, "fjr-drive-recover-vcan0", "vcan0"],
            capture_output=True, text=True, timeout=180,
        )  # fmt: skip
        if client.returncode != 0:
            drive.send_signal(signal.SIGTERM)
            _drive_out, drive_err = drive.communicate(timeout=120)
            raise AssertionError(
                f"client: {client.stderr[-2500:]}\ndrive (exit {drive.returncode}): {drive_err[-4000:]}"
            )
        assert drive.poll() is None, "the drive process ended on its own"
        drive.send_signal(signal.SIGTERM)
    finally:
        if drive.poll() is None:
            drive.send_signal(signal.SIGTERM)
        _drive_out, drive_err = drive.communicate(timeout=120)
    result = json.loads(client.stdout.strip().splitlines()[-1])
    assert result["first"] == pytest.approx(0.3)
    assert result["silent"] == ["IDLE", "WATCHDOG_TIMER_EXPIRED"]
    assert result["again"] == ["CLOSED_LOOP_CONTROL", "NONE"]
    assert result["torque_again"] == pytest.approx(-0.4)
    assert drive.returncode == 143, drive_err[-2000:]
    report = json.loads((out_dir / "drive.json").read_text())
    assert report["watchdog_trips"] >= 1 and report["commands_applied"] > 20


def _child(role: str, group: str) -> None:
    if role == "fjr-drive-client":
        print(json.dumps(drive_fjr_drive_with_odrive_can(group)), flush=True)
        return
    if role == "fjr-drive-recover":
        print(json.dumps(recover_fjr_drive_with_odrive_can(group)), flush=True)
        return
    if role == "fjr-drive-recover-vcan0":
        print(
            json.dumps(recover_fjr_drive_with_odrive_can(group, "socketcan", silent_s=1.5, answer_s=5.0)),
            flush=True,
        )
        return
    if role == "drives":
        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        with EmulatedOdrives(group, watchdog_timeout_s=0.05, interface="udp_multicast") as drives:
            print("ready", flush=True)
            stop.wait(60)
        trips = [axis.watchdog_trips for axis in drives.axes]
        print(json.dumps([drives.torques, drives.torque_share, trips]), flush=True)
    else:
        print(json.dumps(drive_with_odrive_can("udp_multicast", group)), flush=True)


if __name__ == "__main__":
    _child(sys.argv[1], sys.argv[2])
