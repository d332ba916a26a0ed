"""Proof against an MIT-mode client nobody here wrote: PyPI ``mini-cheetah-motor-driver-socketcan``
(``motor_driver.canmotorlib.CanMotorController``, MIT licence), the classic Katz-firmware client,
drives ``fjr drive --profile mit --mode realtime`` alone, with the paper plant behind the motors.

The client speaks raw SocketCAN (``AF_CAN``). Where vcan0 exists — inside the vcan VM
(tests/test_vcan_vm.py) — it runs on vcan0 against ``--transport socketcan`` with a real raw CAN
socket; only its switching off of local loopback is ignored (on vcan the motor is a local socket,
which would never see the client's frames otherwise; on a real bus the motor is another node). This host's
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
        self._token = f"mit-client-{id(self):x}"  # marks its own frames, which come back

    def setsockopt(self, *args: object) -> None:  # CAN_RAW_LOOPBACK: udp_multicast never loops back
        pass

    def bind(self, address: object) -> None:
        pass

    def settimeout(self, timeout: float) -> None:
        self.timeout = timeout

    def send(self, frame: bytes) -> int:
        can_id, dlc, data = struct.unpack("=IB3x8s", frame)
        message = self._can.Message(arbitration_id=can_id, data=data[:dlc], is_extended_id=False)
        message.channel = self._token
        self.bus.send(message)
        return len(frame)

    def recvfrom(self, size: int) -> tuple[bytes, object]:
        # udp_multicast delivers a sender's own frames back to it; a raw CAN socket does not
        # (CAN_RAW_RECV_OWN_MSGS is off by default), so they are dropped here.
        deadline = None if self.timeout is None else time.monotonic() + self.timeout
        while True:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            message = self.bus.recv(remaining)
            if message is None:
                raise TimeoutError("timed out")
            if message.channel != self._token:
                break
        frame = struct.pack(
            "=IB3x8s", message.arbitration_id, message.dlc, bytes(message.data).ljust(8, b"\0")
        )
        return frame[:size], None  # a raw CAN socket truncates to the buffer, as here


class LoopbackKeptSocket(socket.socket):
    """A real socket that ignores the one option that would hide its frames from local peers."""

    def setsockopt(self, level: int, option: int, value: object, *rest: object) -> None:  # type: ignore[override]
        if (level, option) == (socket.SOL_CAN_RAW, socket.CAN_RAW_LOOPBACK):
            return
        super().setsockopt(level, option, value, *rest)  # type: ignore[arg-type]


def run_client(channel: str, shim: bool) -> dict:
    """The client's session (in its own process): zero, enable, torque, PD hold, disable."""
    from motor_driver import canmotorlib

    # The client's module sees a socket module of its own (the real one stays as it is: python-can
    # opens real sockets through it). With the stand-in: its socket() is UdpCanSocket. On vcan0: a
    # real raw CAN socket, but local loopback stays on — the client turns it off (meant for a real
    # bus, where the motor is another node), and on vcan every peer is a local socket, which would
    # then never see its frames. Nothing else of the client changes.
    names = ("AF_CAN", "SOCK_RAW", "CAN_RAW", "SOL_CAN_RAW", "CAN_RAW_LOOPBACK", "timeout")
    module = types.SimpleNamespace(**{name: getattr(socket, name) for name in names})
    module.socket = (lambda *args: UdpCanSocket(channel)) if shim else LoopbackKeptSocket
    canmotorlib.socket = module  # type: ignore[assignment]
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
    # Its zero took: the paper plant's motor angle (12.55 rad) is beyond the AK80-6's ±12.5 rad, so
    # without it the first reply would have tripped the drive. (The arm falls, torque-free, during
    # the 1.5 s the client waits after FE, so the reading on entering motor mode is not 0.)
    assert abs(result["enabled"][0]) < 12.5, result["enabled"]
    # Torque mode: 1 N·m as the client asks, -1 N·m on the motor (its AXIS_DIRECTION is -1), within
    # one step of the 12-bit torque (24/4095 N·m).
    plant = plant_columns(out / "plant.csv")
    applied = plant["tau_applied[1]"]
    assert (abs(applied + 1.0) < 24 / 4095).sum() >= 5

    # The firmware's PD law, seen in the client's own readings (its sign convention cancels):
    # torque = kp·(p_des − p) + kd·(v_des − v), clamped to ±12 N·m. A reply carries the torque of the
    # step before its state, so they agree within kp·Δp + kd·Δv of one step (0.6 N·m here). The first
    # replies still answer the torque-mode command.
    def law(position: float, velocity: float) -> float:
        return max(-12.0, min(12.0, 20.0 * (0.5 - position) + 1.0 * (0.0 - velocity)))

    checked = [(law(p, v), torque) for p, v, torque in result["pd"][5:]]
    assert len(checked) >= 5
    worst = max(abs(expected - torque) for expected, torque in checked)
    assert worst < 0.6, checked[:10]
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
        if client.returncode != 0:
            state = "ended" if drive.poll() is not None else "running"
            drive.kill()
            drive_out, drive_err = drive.communicate(timeout=60)
            raise AssertionError(
                f"client: {client_out[-3000:]}{client_err[-2000:]}\n"
                f"drive ({state}, exit {drive.returncode}): {drive_out[-1500:]}{drive_err[-3000:]}"
            )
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
def test_the_mini_cheetah_client_drives_fjr_drive_mit_on_vcan0(tmp_path: Path) -> None:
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
