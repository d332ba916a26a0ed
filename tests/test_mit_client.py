"""Proof against an MIT-mode client nobody here wrote: PyPI ``mini-cheetah-motor-driver-socketcan``
(``motor_driver.canmotorlib.CanMotorController``, MIT licence), the classic Katz-firmware client,
drives ``fjr drive --profile mit --mode realtime`` alone, with the paper plant behind the motors.

The client speaks raw SocketCAN (``AF_CAN``). Where vcan0 exists — inside the vcan VM
(tests/test_vcan_vm.py) — it runs unchanged on vcan0 against ``--transport socketcan``. This host's
kernel has no AF_CAN, so here its one socket is replaced by a stand-in that carries the same
``struct can_frame`` bytes over python-can ``udp_multicast`` inside a network namespace the test
makes: the client's own packing, scaling, sign convention and call sequence are unchanged.

What it checks, each against the client's own reading or the drive's record: the zero it sets
(FE, then 1.5 s), motor mode (FC), a torque-mode command arriving as that torque (with the client's
AXIS_DIRECTION −1 for the AK80-6 V1.1), the firmware's PD law pulling the position to a target, exit
(FD), and the drive process still up for the next master.
"""

from __future__ import annotations

import json
import signal
import socket
import struct
import sys
import time
import types
from pathlib import Path

import pytest

pytest.importorskip("motor_driver.canmotorlib")

from bridge_util import plant_columns
from netns_util import NetnsUnavailableError, netns_popen, network_namespace

from bridge.scenario import load_scenario, scenario_path

#: The client's table for "AK80_6_V1p1" (±12.5 rad, ±22.5 rad/s, ±12 N·m): the drive must use the
#: same ranges, or the values read wrong (our table's AK80-6 velocity is most clients' ±76).
CLIENT_RANGES = {"drive.profile": "mit", "drive.mit.model": "AK80-6", "drive.mit.velocity_rad_s": 22.5}
GROUP = "239.74.163.13"


class UdpCanSocket:
    """Stands in for ``socket.socket(AF_CAN, SOCK_RAW, CAN_RAW)`` where the kernel has no AF_CAN:
    the client's ``struct can_frame`` bytes (``=IB3x8s``) over python-can's udp_multicast."""

    def __init__(self, channel: str) -> None:
        import can

        self._can = can
        self.bus = can.Bus(interface="udp_multicast", channel=channel)
        self.timeout: float | None = None

    def setsockopt(self, *args: object) -> None:  # CAN_RAW_LOOPBACK: udp_multicast never loops back
        pass

    def bind(self, address: object) -> None:
        pass

    def settimeout(self, timeout: float) -> None:
        self.timeout = timeout

    def send(self, frame: bytes) -> int:
        can_id, dlc, data = struct.unpack("=IB3x8s", frame)
        self.bus.send(self._can.Message(arbitration_id=can_id, data=data[:dlc], is_extended_id=False))
        return len(frame)

    def recvfrom(self, size: int) -> tuple[bytes, object]:
        message = self.bus.recv(self.timeout)
        if message is None:
            raise TimeoutError("timed out")
        frame = struct.pack(
            "=IB3x8s", message.arbitration_id, message.dlc, bytes(message.data).ljust(8, b"\0")
        )
        return frame[:size], None  # a raw CAN socket truncates to the buffer, as here


def run_client(channel: str, shim: bool) -> dict:
    """The client's session (in its own process): zero, enable, torque, PD hold, disable."""
    from motor_driver import canmotorlib

    if shim:
        # The client's module sees a socket module whose socket() is the stand-in (the real module
        # stays as it is: python-can's udp_multicast opens real sockets through it).
        names = ("AF_CAN", "SOCK_RAW", "CAN_RAW", "SOL_CAN_RAW", "CAN_RAW_LOOPBACK", "timeout")
        fake = types.SimpleNamespace(**{name: getattr(socket, name) for name in names})
        fake.socket = lambda *args: UdpCanSocket(channel)
        canmotorlib.socket = fake  # type: ignore[assignment]
    motor = canmotorlib.CanMotorController(channel, motor_id=1, motor_type="AK80_6_V1p1", socket_timeout=0.5)
    result: dict = {"enabled": list(motor.enable_motor())}  # FE (zero, 1.5 s), then FC

    def hold(seconds: float, *command: float) -> list[list[float]]:
        readings, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            readings.append(list(motor.send_rad_command(*command)))
            time.sleep(0.004)
        return readings

    result["torque"] = hold(0.3, 0.0, 0.0, 0.0, 0.0, 1.0)  # torque mode: kp = kd = 0, 1 N·m
    # The firmware's PD law, target +0.5 rad (longer under the VM's emulated CPU, ~15x slower).
    result["pd"] = hold(1.0 if shim else 4.0, 0.5, 0.0, 20.0, 1.0, 0.0)
    result["disabled"] = list(motor.disable_motor())  # FD: gate driver off
    return result


def _drive_command(scenario_file: Path, out: Path, transport: str, channel: str) -> list[str]:
    return [
        "-m", "bridge.cli", "drive", str(scenario_file), "--profile", "mit", "--transport", transport,
        "--channel", channel, "--mode", "realtime", "--duration", "60", "--out", str(out),
    ]  # fmt: skip


def _check(result: dict, out: Path, drive_code: int, drive_err: str) -> None:
    assert abs(result["enabled"][0]) < 0.01, result["enabled"]  # the position its zero made
    # Torque mode: 1 N·m as the client asks, -1 N·m on the motor (its AXIS_DIRECTION is -1), within
    # one step of the 12-bit torque (24/4095 N·m).
    plant = plant_columns(out / "plant.csv")
    applied = plant["tau_applied[1]"]
    assert (abs(applied + 1.0) < 24 / 4095).sum() >= 5
    # The PD law pulls the client's position towards its target of +0.5 rad.
    start, end = result["pd"][0][0], result["pd"][-1][0]
    assert abs(end - 0.5) < 0.5 * abs(start - 0.5), (start, end)
    assert drive_code == 143, drive_err[-2000:]  # up until told to stop; files written
    report = json.loads((out / "drive.json").read_text())
    assert report["profile"] == "mit"
    assert report["mit"]["mode"]["1"] == "menu"  # after FD
    assert report["commands_applied"] >= 20


def _session(transport: str, channel: str, tmp_path: Path, run: object) -> None:
    scenario = load_scenario(scenario_path("paper")).with_overrides(**CLIENT_RANGES)
    scenario_file = tmp_path / "scenario.json"
    scenario_file.write_text(scenario.model_dump_json())
    out = tmp_path / "drive"
    drive, client = run(_drive_command(scenario_file, out, transport, channel)), None  # type: ignore[operator]
    try:
        # Up once its record exists (the transport is open by then): seconds here, far longer
        # under the VM's emulated CPU.
        deadline = time.monotonic() + 180
        while not (out / "plant.csv").exists() and drive.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)
        client = run([__file__, "mit-client", channel, "shim" if transport != "socketcan" else "raw"])  # type: ignore[operator]
        client_out, client_err = client.communicate(timeout=120)
        assert client.returncode == 0, client_out[-3000:] + client_err[-3000:]
        assert drive.poll() is None, "the drive process ended on its own"
        drive.send_signal(signal.SIGTERM)
    finally:
        if drive.poll() is None and client is None:
            drive.kill()
        _drive_out, drive_err = drive.communicate(timeout=60)
    _check(json.loads(client_out.strip().splitlines()[-1]), out, drive.returncode, drive_err)


@pytest.mark.slow
def test_the_mini_cheetah_client_drives_fjr_drive_mit_over_udp_multicast_in_a_netns(tmp_path: Path) -> None:
    try:
        namespace = network_namespace()
        name = namespace.__enter__()
    except NetnsUnavailableError as exc:
        pytest.skip(str(exc))
    try:
        _session("udp_multicast", GROUP, tmp_path, lambda args: netns_popen(name, args))
    finally:
        namespace.__exit__(None, None, None)


@pytest.mark.vcan
@pytest.mark.slow
def test_the_mini_cheetah_client_drives_fjr_drive_mit_on_vcan0_unchanged(tmp_path: Path) -> None:
    if not Path("/sys/class/net/vcan0").exists():
        pytest.skip("needs vcan0 (tests/test_vcan_vm.py runs this inside the vcan VM)")
    import subprocess

    def run(args: list[str]) -> subprocess.Popen[str]:
        return subprocess.Popen(
            [sys.executable, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )

    _session("socketcan", "vcan0", tmp_path, run)


if __name__ == "__main__":
    role, channel, how = sys.argv[1], sys.argv[2], sys.argv[3]
    assert role == "mit-client"
    socket.setdefaulttimeout(None)
    print(json.dumps(run_client(channel, shim=how == "shim")), flush=True)
