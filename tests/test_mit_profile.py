"""The ``mit`` profile (MIT mode): its frames byte for byte, the emulated firmware's rules, and runs.

The expected bytes are worked out by hand from the frame layout and ``float_to_uint`` of the notes
(../shared/notes/mit-mode.md, Katz's firmware), not produced by the codec under test.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from bridge_util import STATE_COLUMNS, paper, plant_columns

from bridge.profiles.mit.codec import (
    ENTER_MOTOR_MODE,
    EXIT_MOTOR_MODE,
    SET_ZERO,
    Command,
    Limits,
    Reply,
    pack_command,
    pack_reply,
    torque_command,
    unpack_command,
    unpack_reply,
)
from bridge.profiles.mit.motor import MENU, MOTOR, MitMotor
from bridge.protocol.busload import classic_frame_bits
from bridge.protocol.errors import FrameError, WrongDlcError
from bridge.run import run_scenario
from bridge.scenario import ScenarioError

AK80_6 = Limits(12.5, 76.0, 12.0)
#: The paper plant's motor angle starts at 12.55 rad: beyond the ±12.5 rad of every model's table.
MIT = {"drive.profile": "mit", "drive.mit.position_rad": 25.0}

# (command, limits, bytes). Row 4: p = int(13.5·65535/25) = 35388 = 0x8A3C; v = int(74·4095/152)
# = 1993 = 0x7C9; kp = int(10·4095/500) = 81 = 0x051; kd = int(0.5·4095/5) = 409 = 0x199;
# t = int(15·4095/24) = 2559 = 0x9FF → 8A 3C | 7C | 9‖0 | 51 | 19 | 9‖9 | FF.
COMMANDS = [
    (Command(0.0, 0.0, 0.0, 0.0, 0.0), AK80_6, "7fff7ff0000007ff"),  # zero: 32767, 2047, 0, 0, 2047
    (Command(12.5, 76.0, 500.0, 5.0, 12.0), AK80_6, "ffffffffffffffff"),  # every field at its top
    (Command(-12.5, -76.0, 0.0, 0.0, -12.0), AK80_6, "0000000000000000"),  # and at its bottom
    (Command(1.0, -2.0, 10.0, 0.5, 3.0), AK80_6, "8a3c7c90511999ff"),
    (Command(99.0, -1e9, 900.0, -1.0, 1e9), AK80_6, "ffff000fff000fff"),  # clamped into range
]
# (reply, limits, bytes): id 1 at rest is 01 | 7F FF | 7F | F‖7 | FF.
REPLIES = [
    (Reply(1, 0.0, 0.0, 0.0), AK80_6, "017fff7ff7ff"),
    (Reply(17, 12.5, -76.0, 12.0), AK80_6, "11ffff000fff"),
]


@pytest.mark.parametrize(("command", "limits", "wire"), COMMANDS)
def test_command_frames_are_the_firmware_layout(command: Command, limits: Limits, wire: str) -> None:
    assert pack_command(command, limits).hex() == wire


@pytest.mark.parametrize(("reply", "limits", "wire"), REPLIES)
def test_reply_frames_are_the_firmware_layout(reply: Reply, limits: Limits, wire: str) -> None:
    assert pack_reply(reply, limits).hex() == wire


def test_decoding_reads_back_within_one_step_of_each_field() -> None:
    # One step of each field: 25/65535 rad, 152/4095 rad/s, 500/4095, 5/4095, 24/4095 N·m.
    command = unpack_command(bytes.fromhex("8a3c7c90511999ff"), AK80_6)
    assert command.position_rad == pytest.approx(1.0, abs=25 / 65535)
    assert command.velocity_rad_s == pytest.approx(-2.0, abs=152 / 4095)
    assert command.kp == pytest.approx(10.0, abs=500 / 4095)
    assert command.kd == pytest.approx(0.5, abs=5 / 4095)
    assert command.torque_nm == pytest.approx(3.0, abs=24 / 4095)
    reply = unpack_reply(bytes.fromhex("11ffff000fff") + b"\x2a\x00", AK80_6)  # 8 bytes: CubeMars
    assert (reply.motor_id, reply.position_rad, reply.velocity_rad_s, reply.torque_nm) == (
        17,
        12.5,
        -76.0,
        12.0,
    )


def test_special_and_malformed_frames_are_refused_by_the_command_decoder() -> None:
    for special in (ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, SET_ZERO):
        with pytest.raises(FrameError, match="special frame"):
            unpack_command(special, AK80_6)
    with pytest.raises(WrongDlcError):
        unpack_command(b"\x00" * 7, AK80_6)
    with pytest.raises(WrongDlcError):
        unpack_reply(b"\x01" * 5, AK80_6)


def test_the_firmware_enters_exits_zeroes_and_times_out_in_simulated_time() -> None:
    motor = MitMotor(1, AK80_6, timeout_s=0.025, torque_limit_nm=50.0)
    assert (motor.mode, motor.spoke, motor.torque_limit_nm) == (MENU, False, 12.0)  # the model's
    assert motor.on_frame(torque_command(5.0, AK80_6), 0.0) == "ignored"  # menu mode takes none
    assert motor.spoke and motor.torque_for_step(0.0, 0.0, 0.0) == 0.0
    assert motor.on_frame(SET_ZERO, 0.0) == "zero"  # only in menu mode
    motor.set_zero(2.0)
    assert motor.position(2.5) == pytest.approx(0.5)
    assert motor.on_frame(ENTER_MOTOR_MODE, 0.0) == "enter" and motor.mode == MOTOR
    assert motor.on_frame(SET_ZERO, 0.0) == "ignored"
    # τ = kp·(p_des − p) + kd·(v_des − v) + τ_ff on the decoded command, clamped to ±12 N·m.
    motor.on_frame(pack_command(Command(0.0, 0.0, 10.0, 0.5, 1.0), AK80_6), 0.001)
    c = motor.command
    wanted = c.kp * (c.position_rad - 0.5) + c.kd * (c.velocity_rad_s - 0.2) + c.torque_nm
    assert motor.torque_for_step(0.002, 2.5, 0.2) == pytest.approx(wanted, abs=1e-12)
    motor.on_frame(torque_command(11.0, AK80_6), 0.003)
    assert motor.torque_for_step(0.003, 2.5, 0.0) == pytest.approx(11.0, abs=24 / 4095)
    motor.on_frame(pack_command(Command(0.0, 0.0, 500.0, 0.0, 0.0), AK80_6), 0.004)
    assert motor.torque_for_step(0.004, 12.0, 0.0) == -12.0 and motor.saturated  # silent clamp
    # No command for more than 25 ms: zero torque in motor mode, once counted; the next resumes.
    assert motor.torque_for_step(0.029, 2.0, 0.0) != 0.0
    assert motor.torque_for_step(0.0291, 2.0, 0.0) == 0.0 and motor.timed_out and motor.timeouts == 1
    assert motor.torque_for_step(0.05, 2.0, 0.0) == 0.0 and motor.timeouts == 1
    assert motor.mode == MOTOR
    motor.on_frame(torque_command(4.0, AK80_6), 0.06)
    assert not motor.timed_out and motor.torque_for_step(0.06, 2.0, 0.0) == pytest.approx(4.0, abs=0.01)
    assert motor.on_frame(EXIT_MOTOR_MODE, 0.07) == "exit" and motor.torque_for_step(0.07, 2.0, 0.0) == 0.0


def test_mit_runs_in_process_and_its_bus_load_is_its_frames(tmp_path: Path) -> None:
    outcome = run_scenario(
        paper(0.5, **MIT, **{"transport.kind": "inprocess"}), tmp_path, show_progress=False
    )
    assert outcome.exit_code == 0, outcome.message
    frames = outcome.summary["frames"]
    assert frames["command"]["sent"] == frames["command"]["received"] == 1000
    assert frames["feedback"]["sent"] == frames["feedback"]["received"] == 2000  # motor + link per joint
    # Per joint and cycle: a torque command and a link poll (8 bytes) and two replies (6 bytes).
    bits = 2 * (2 * classic_frame_bits(8) + 2 * classic_frame_bits(6))
    assert bits == 2 * (2 * 135 + 2 * 115)
    assert outcome.summary["bus_load_percent"] == pytest.approx(100.0 * bits / 1e6 * 1000, rel=1e-12)
    assert outcome.summary["bus_load"]["profile"] == "mit"
    plant = plant_columns(tmp_path / "plant.csv")
    # The torque travels as 12 bits over ±65 N·m (AK10-9): every applied torque the scenario's
    # ±50 N·m limit did not clamp is one of those steps.
    free = (plant["saturated[1]"] == 0) & (plant["k"] > 0)
    steps = (plant["tau_applied[1]"][free] + 65.0) * 4095 / 130.0
    assert free.sum() > 10 and np.max(np.abs(steps - np.round(steps))) < 1e-6


def test_a_position_the_reply_cannot_carry_trips_the_drive_in_one_line(tmp_path: Path) -> None:
    outcome = run_scenario(
        paper(0.1, **{"drive.profile": "mit", "transport.kind": "inprocess"}), tmp_path, show_progress=False
    )
    assert outcome.exit_code == 7, outcome.message
    assert "joint 1 motor position 12.55 rad beyond the 12.5 rad the reply frame carries" in outcome.message


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"drive.mit.link_encoder_ids": [2, 18]}, "mit.link_encoder_ids: expected distinct ids"),
        ({"drive.mit.link_encoder_ids": [17]}, "expected one per joint"),
        ({"drive.mit.master_id": 1}, "apart from node_ids and master_id 1"),
        ({"drive.mit.model": "AK99"}, "drive.mit.model"),
    ],
)
def test_bad_mit_options_are_one_line(overrides: dict, match: str) -> None:
    with pytest.raises(ScenarioError, match=match):
        paper(0.1, **{"drive.profile": "mit", **overrides})
    with pytest.raises(
        ScenarioError, match=re.escape("the options of profile 'mit'; found drive.profile 'fjr'")
    ):
        paper(0.1, **{"drive.mit.model": "AK80-6"})


@pytest.mark.parametrize("transport", ["zenoh", "virtual"])
@pytest.mark.slow
def test_mit_lockstep_over_a_transport_equals_the_in_process_run_bit_for_bit(
    tmp_path: Path, transport: str
) -> None:
    one = run_scenario(
        paper(0.5, **MIT, **{"transport.kind": "inprocess"}), tmp_path / "one", show_progress=False
    )
    two = run_scenario(
        paper(0.5, **MIT, **{"transport.kind": transport}), tmp_path / "two", show_progress=False
    )
    assert one.exit_code == two.exit_code == 0, (one.message, two.message)
    a, b = plant_columns(tmp_path / "one" / "plant.csv"), plant_columns(tmp_path / "two" / "plant.csv")
    for name in (*STATE_COLUMNS, "tau_cmd[1]", "tau_cmd[2]"):
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert two.summary["frames"]["feedback"]["received"] == 2000


def test_fjr_profiles_lists_mit_with_its_source() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "bridge.cli", "profiles"],
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    ).stdout
    names = [line.split("\t")[0] for line in out.splitlines() if not line.startswith("\t")]
    assert names == ["fjr", "odrive", "cia402", "mit"]
    assert "bridge/profiles/mit/codec.py" in out


def test_frames_a_bus_cannot_carry_are_refused_at_load_and_a_heavy_load_warns(tmp_path: Path) -> None:
    # 1111 Hz: 1000 bits a cycle need 111.1 % of 1 Mbit/s, refused on a CAN interface (exit 2) ...
    args = [
        "run",
        "paper",
        "--profile",
        "mit",
        "--set",
        "drive.mit.position_rad=25",
        "--set",
        "timing.step_s=0.0009",
    ]
    refused = subprocess.run(
        [sys.executable, "-m", "bridge.cli", *args, "--transport", "virtual", "--out", str(tmp_path / "a")],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert refused.returncode == 2
    assert (
        "transport.bitrate: the mit profile's frames: 2 joints at 1111.11 Hz need 111.1 % of a classic CAN "
        "1 Mbit/s bus, which cannot carry them (per cycle: command 8 B × 2, link poll 8 B × 2, "
        "reply 6 B × 4); at most 1000 Hz fits (timing.step_s >= 0.001), or a faster bus"
    ) in refused.stderr
    assert not (tmp_path / "a").exists()
    # ... and over 70 % a warning on stderr and in summary.json (in process: what a bus would carry).
    warned = subprocess.run(
        [sys.executable, "-m", "bridge.cli", *args, "--transport", "inprocess", "--duration", "0.05",
         "--out", str(tmp_path / "b")],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert warned.returncode == 0, warned.stderr
    assert "fjr run: warning: CAN bus load 111.1 % exceeds 70 %" in warned.stderr
    assert "WARNING" not in warned.stdout
    summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert summary["bus_load"]["warning"].startswith("CAN bus load 111.1 %")
