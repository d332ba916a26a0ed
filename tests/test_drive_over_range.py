"""A measured value beyond what the drive's frame carries is a drive fault, never a plant error
(issue 21 §3).

``[drive] node_ids = [1, 2]`` alone, on the built-in plant, ran into the compact feedback's motor
velocity range at 22 ms and ended as "exit 4 (plant error)", though the plant had not failed. A real
drive trips instead (overspeed → safe torque off) and says so in its own frame. Each profile here:

* ``fjr``: FaultCode FEEDBACK_RANGE in a DriveStatus (State FAULT) sent at once;
* ``odrive``: the axis disarms with VELOCITY_LIMIT_VIOLATION (its speed beyond vel_limit ×
  vel_limit_tolerance, ODrive's overspeed error) in its Heartbeat;
* ``cia402``: FAULT with EMCY 0x8400 (velocity speed controller) when velocity actual (0x606C)
  passes what its INTEGER32 holds.

The judges of the wire are libraries nobody here wrote: cantools with each protocol's DBC decodes
the DriveStatus and the Heartbeat, canopen's EMCY consumer the EMCY. The run ends with exit 7 and one
line naming the joint, the value, the bound and the frame; summary.json counts the trip.
"""

from __future__ import annotations

import json
import math
import re
import struct
from pathlib import Path

import can
import cantools
import pytest
from bridge_util import run_fjr

from bridge.cycle.assembly import make_drive_side, make_plant, plant_setup
from bridge.cycle.drive_side import DriveTripError
from bridge.profiles.odrive.axis import OdriveAxis
from bridge.profiles.odrive.codec import OdriveCodec
from bridge.profiles.odrive.codec import dbc_path as odrive_dbc_path
from bridge.protocol import DriveCodec, dbc_path
from bridge.run import run_scenario
from bridge.scenario import SCENARIO_DIR, bundled_scenarios, load_scenario, unworkable_defaults

#: The issue's scenario: every field default but the drives' node ids.
DEFAULTS_ONLY = "[drive]\nnode_ids = [1, 2]\n"
#: Its verdict, as the issue asks for it: the joint, the value, the bound, which frame, the fault.
DEFAULTS_VERDICT = (
    "drive emulator exited with 7 (drive fault): joint 2 motor velocity -10.25 rad/s beyond the "
    "-10.24 rad/s the feedback frame carries (FeedbackCompact_N2.MotorVelocityLink, -10.24 … 10.22 "
    "rad/s): node 2 tripped to safe torque off at t=0.022 s, DriveStatus State FAULT, FaultCode "
    "FEEDBACK_RANGE"
)
DEFAULTS_WARNING = (
    "fjr run: warning: plant.preset and controller.input_gain_scaling are left at their defaults, "
    "which do not make a working controller together"
)


def _scenario_file(tmp_path: Path, text: str, name: str = "defaults") -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def _run_inprocess(path: Path, out: Path, **overrides: object) -> tuple[int, str, dict, dict, dict]:
    scenario = load_scenario(path).with_overrides(
        **{"transport.kind": "inprocess", "outputs.plots": False, **overrides}
    )
    outcome = run_scenario(scenario, out, show_progress=False)
    drive = json.loads((out / "drive.json").read_text())
    controller = json.loads((out / "controller.json").read_text())
    return outcome.exit_code, outcome.message, outcome.summary, drive, controller


def _wire(frame: str) -> tuple[int, bytes]:
    """A candump ``ID#DATA`` as (id, data)."""
    can_id, _, data = frame.partition("#")
    return int(can_id, 16), bytes.fromhex(data)


def test_the_defaults_scenario_ends_as_a_drive_fault_with_the_drives_status_on_the_wire(
    tmp_path: Path,
) -> None:
    path = _scenario_file(tmp_path, DEFAULTS_ONLY + "[timing]\nduration_s = 0.1\n")
    code, message, summary, drive, controller = _run_inprocess(path, tmp_path / "run")
    assert code == 7, message  # was 4, "plant error"
    assert message.startswith(DEFAULTS_VERDICT), message
    assert summary["verdict"]["exit_code"] == 7
    assert summary["cycles_completed"] == 22  # the state at 22 ms is what the frame cannot carry
    assert summary["over_range_trips"] == 1
    (fault,) = summary["over_range_faults"]
    assert (fault["node"], fault["joint"], fault["cycle"], fault["quantity"]) == (2, 2, 22, "motor velocity")
    assert fault["value"] == pytest.approx(-10.2518, abs=1e-4) and fault["bound"] == -10.24
    assert summary["drive_problems"] == [fault["reason"]]
    assert drive["fault_code"] == ["NONE", "FEEDBACK_RANGE"] and drive["final_state"] == ["ENABLED", "FAULT"]
    # The DriveStatus the drive sent at once, decoded by cantools from the DBC (not by our codec).
    (frame,) = fault["wire"]
    can_id, data = _wire(frame)
    status = cantools.database.load_file(str(dbc_path())).decode_message(can_id, data, decode_choices=False)
    assert can_id == 0x302 and status["State"] == 2 and status["FaultCode"] == 4  # FAULT, FEEDBACK_RANGE
    assert status["TorqueApplied"] == 0.0  # safe torque off
    # ... and it reached the controller, as on a wire.
    assert controller["drive_state"]["2"] == "FAULT" and controller["drive_fault"]["2"] == "FEEDBACK_RANGE"


def test_an_odrive_axis_faster_than_its_velocity_limit_disarms_with_velocity_limit_violation(
    tmp_path: Path,
) -> None:
    # Joint 2's motor starts at 8000 rad/s = 1273 turns/s (r = 1): beyond the 1000 turns/s the
    # controller configures (Set_Limits) × ODrive's vel_limit_tolerance 1.2.
    path = _scenario_file(
        tmp_path, DEFAULTS_ONLY + '[plant.parameters]\n"qmd0[2]" = 8000.0\n[timing]\nduration_s = 0.05\n'
    )
    code, message, summary, drive, controller = _run_inprocess(
        path, tmp_path / "run", **{"drive.profile": "odrive"}
    )
    assert code == 7, message
    assert message.startswith(
        "drive emulator exited with 7 (drive fault): joint 2 motor velocity 1273 turns/s beyond the "
        "1200 turns/s the axis allows (Get_Encoder_Estimates.Vel_Estimate of axis 2; vel_limit 1000 "
        "turns/s × vel_limit_tolerance 1.2): node 2 tripped to safe torque off at t=0 s, axis error "
        "VELOCITY_LIMIT_VIOLATION (0x00008000) in its Heartbeat, axis IDLE"
    ), message
    assert summary["over_range_trips"] == 1 and summary["over_range_faults"][0]["node"] == 2
    assert drive["axis_errors"] == {"1": 0, "2": 0x8000}
    (frame,) = summary["over_range_faults"][0]["wire"]
    can_id, data = _wire(frame)
    odrive_dbc = cantools.database.load_file(str(odrive_dbc_path()))
    heartbeat = odrive_dbc.decode_message(can_id, data)  # Axis2_Heartbeat, by ODrive's DBC
    assert can_id == 2 << 5 | 0x01
    assert heartbeat["Axis_Error"] == "VELOCITY_LIMIT_VIOLATION" and heartbeat["Axis_State"] == "IDLE"
    assert controller["drive_state"]["2"] == "FAULT"  # the Heartbeat reached the controller


def test_a_cia402_velocity_beyond_integer32_faults_the_drive_with_emcy_8400(tmp_path: Path) -> None:
    import canopen.emcy

    # 3e5 rad/s at 65 536 increments per turn is 3.13e9 increments/s: beyond 0x606C's INTEGER32.
    path = _scenario_file(
        tmp_path, DEFAULTS_ONLY + '[plant.parameters]\n"qmd0[2]" = 3e5\n[timing]\nduration_s = 0.05\n'
    )
    code, message, summary, drive, controller = _run_inprocess(
        path, tmp_path / "run", **{"drive.profile": "cia402"}
    )
    assert code == 7, message
    assert message.startswith(
        "drive emulator exited with 7 (drive fault): joint 2 motor velocity 3129113505 increments/s "
        "beyond the 2147483647 increments/s the feedback frame carries (0x606C velocity actual value, "
        "INTEGER32, 65536 increments per turn): node 2 tripped to safe torque off at t=0 s, EMCY 0x8400 "
        "(velocity speed controller), statusword FAULT"
    ), message
    assert summary["over_range_trips"] == 1
    assert drive["emcy"] == {"2": [0x8400]} and drive["fault_code"] == ["NONE", "FEEDBACK_RANGE"]
    (frame,) = summary["over_range_faults"][0]["wire"]
    consumer = canopen.emcy.EmcyConsumer()  # canopen's own EMCY decoding
    consumer.on_emcy(*_wire(frame), 0.0)
    (error,) = consumer.log
    assert _wire(frame)[0] == 0x80 + 2 and error.code == 0x8400
    assert error.register == 0x21  # generic + device profile specific
    assert controller["emergencies"] == {"2": [0x8400]}  # the master received it


@pytest.mark.slow
def test_two_processes_end_with_the_drive_fault_and_its_status_on_the_bus(tmp_path: Path) -> None:
    path = _scenario_file(tmp_path, DEFAULTS_ONLY + "[timing]\nduration_s = 0.1\n[outputs]\nplots = false\n")
    result = run_fjr("run", str(path), "--out", str(tmp_path / "run"), "--no-progress")  # Zenoh, lockstep
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 7, result.stderr
    assert lines[0].startswith(DEFAULTS_WARNING), lines[0]
    assert lines[-1].startswith(f"fjr run: {DEFAULTS_VERDICT}") and lines[-1].endswith("(exit 7)"), lines[-1]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["over_range_trips"] == 1 and summary["cycles_completed"] == 22
    # The bus log, read by python-can, has the drive's fault status last; cantools decodes it.
    statuses = [m for m in can.CanutilsLogReader(tmp_path / "run" / "bus.log") if m.arbitration_id == 0x302]
    last = (statuses[-1].arbitration_id, bytes(statuses[-1].data))
    decoded = cantools.database.load_file(str(dbc_path())).decode_message(*last, decode_choices=False)
    assert decoded["State"] == 2 and decoded["FaultCode"] == 4


@pytest.mark.slow
def test_in_realtime_the_drive_trips_the_same_way(tmp_path: Path) -> None:
    # Paced by the wall clock the cycle of the trip may differ (a command that came late is held: the
    # motor is a few cycles further on, -10.25 or -10.34 rad/s, or past the other end), but it is
    # the same drive fault, named the same way.
    path = _scenario_file(tmp_path, DEFAULTS_ONLY + "[timing]\nduration_s = 0.2\n[outputs]\nplots = false\n")
    result = run_fjr("run", str(path), "--mode", "realtime", "--out", str(tmp_path / "run"), "--no-progress")
    last = result.stderr.strip().splitlines()[-1]
    assert result.returncode == 7, result.stderr
    # Either way out of the range: a fresh clone's realtime run once tripped at +11.02 rad/s
    # (t = 0.038 s), beyond the +10.22 rad/s end.
    found = re.match(
        r"fjr run: drive emulator exited with 7 \(drive fault\): joint 2 motor velocity (-?)1\d\.\d+ rad/s ",
        last,
    )
    assert found, last
    bound = "-10.24" if found.group(1) else "10.22"
    assert f"rad/s beyond the {bound} rad/s the feedback frame carries" in last
    assert "FaultCode FEEDBACK_RANGE" in last
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["over_range_trips"] == 1 and summary["mode"] == "realtime"


def test_the_defaults_say_first_what_to_set_and_that_setting_it_runs(tmp_path: Path) -> None:
    defaults = load_scenario(_scenario_file(tmp_path, DEFAULTS_ONLY))
    warning = unworkable_defaults(defaults)
    assert warning is not None and f"fjr run: warning: {warning}".startswith(DEFAULTS_WARNING)
    assert 'set plant.preset = "paper-normalised"' in warning and "nominal_model" in warning
    # Every shipped scenario states its plant and design: none is warned about.
    assert [name for name in bundled_scenarios() if unworkable_defaults(load_scenario(name))] == []
    # One of the two chosen: the other is named alone.
    arm = load_scenario(_scenario_file(tmp_path, DEFAULTS_ONLY + '[plant]\npreset = "planar-arm"\n', "arm"))
    assert (unworkable_defaults(arm) or "").startswith("controller.input_gain_scaling is left at its default")
    # What it says to set makes the defaults a working scenario: the paper's plant tracks.
    fixed = _scenario_file(
        tmp_path,
        DEFAULTS_ONLY + '[plant]\npreset = "paper-normalised"\n[timing]\nduration_s = 1.0\n',
        "fixed",
    )
    assert unworkable_defaults(load_scenario(fixed)) is None
    code, message, summary, _drive, _controller = _run_inprocess(fixed, tmp_path / "fixed-run")
    assert code == 0, message
    assert summary["over_range_trips"] == 0
    assert max(summary["tracking"]["max_error_0_5s_rad"]) < 0.05


def test_the_violation_is_what_cantools_refuses_to_encode() -> None:
    # The codec's diagnosis against the DBC itself: cantools' strict encode refuses the value found
    # and takes the bound.
    codec = DriveCodec(gear_ratio=1.0, feedback_layout="compact")
    (found,) = codec.feedback_range_violations(2, 0.3, 0.0, 0.6, -10.2518)
    assert (found.message, found.signal, found.bound, found.quantity) == (
        "FeedbackCompact_N2",
        "MotorVelocityLink",
        -10.24,
        "motor velocity",
    )
    message = cantools.database.load_file(str(dbc_path())).get_message_by_name(found.message)
    signals = {"Counter": 0, "LinkPosition": 0.3, "LinkVelocity": 0.0, "MotorPositionLink": 0.6}
    with pytest.raises(cantools.database.errors.EncodeError):
        message.encode({**signals, "MotorVelocityLink": found.value}, strict=True)
    message.encode({**signals, "MotorVelocityLink": found.bound}, strict=True)
    assert codec.feedback_range_violations(2, 0.3, 0.0, 0.6, 10.22) == []
    assert codec.feedback_range_violations(2, 0.3, 0.0, 0.6, math.nan) == []  # the plant's, not a range
    split = DriveCodec(gear_ratio=1.0, feedback_layout="split")
    assert split.feedback_range_violations(2, 0.3, 0.0, 0.6, -10.2518) == []  # ±26.2 rad/s there


def test_odrive_overspeed_is_checked_in_closed_loop_only() -> None:
    codec = OdriveCodec()
    axis = OdriveAxis(1, codec, torque_limit_nm=1.0, watchdog_timeout_s=0.0)
    axis.on_frame(*codec.encode(1, "Set_Limits", {"Velocity_Limit": 10.0, "Current_Limit": 4.0}), False, 0.0)
    assert not axis.overspeed(100.0)  # IDLE: the controller (and its overspeed check) does not run
    for name, values in (
        ("Set_Controller_Mode", {"Control_Mode": 1, "Input_Mode": 1}),
        ("Set_Axis_State", {"Axis_Requested_State": 8}),
    ):
        axis.on_frame(*codec.encode(1, name, values), False, 0.0)
    assert not axis.overspeed(-12.0) and axis.state == 8  # 10 turns/s × 1.2: at the bound, not past
    assert axis.overspeed(-12.01)
    assert axis.state == 1 and axis.axis_error == 0x8000 and axis.torque_for_step(0.0) == 0.0
    (_id, data) = axis._heartbeat()
    assert struct.unpack_from("<IB", data) == (0x8000, 1)


def test_an_odrive_estimate_beyond_float32_trips_instead_of_going_out_as_infinity() -> None:
    # cantools packs 1e39 into float32 as +inf without a word: the axis must trip instead.
    scenario = load_scenario(SCENARIO_DIR / "paper.toml").with_overrides(**{"drive.profile": "odrive"})
    setup = plant_setup(scenario)
    plant = make_plant(scenario, setup)
    try:
        side = make_drive_side(scenario, plant, setup)
        n = side.n
        side._values = [0.0] * (4 * n)
        side._values[n + 1] = 2 * math.pi * 1e39  # joint 2's link velocity, 1e39 turns/s
        with pytest.raises(DriveTripError) as raised:
            side.cycle_frames()
    finally:
        plant.close()
    (trip,) = raised.value.trips
    assert (trip.joint, trip.quantity, trip.beyond) == (2, "link velocity", "the feedback frame carries")
    assert side.axes[1].axis_error == 0x8000 and side.axes[0].axis_error == 0
    (frame,) = raised.value.frames
    assert OdriveCodec().decode(frame.arbitration_id, frame.data).values["Axis_Error"] == 0x8000
