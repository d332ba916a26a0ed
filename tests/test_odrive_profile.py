"""The ODrive CANSimple profile: the codec against bytes written out by hand from ODrive's CANSimple
documentation (little endian, ``id = node << 5 | command``), and the emulated axis's rules in
simulated time. The proof against a real client (odrive-can's ODriveCAN) is in
tests/test_odrive_client.py.
"""

from __future__ import annotations

import struct

import pytest

from bridge.profiles.odrive.axis import OdriveAxis
from bridge.profiles.odrive.codec import OdriveCodec, dbc_path
from bridge.protocol import FrameError, OutOfRangeError, UnknownFrameError, WrongDlcError

CODEC = OdriveCodec()

# (node, command, values, id, exact bytes): the bytes from struct, not from the codec or cantools.
TABLE = [
    (3, "Set_Input_Torque", {"Input_Torque": 0.5}, 3 << 5 | 0x0E, struct.pack("<f", 0.5) + bytes(4)),
    (0, "Set_Axis_State", {"Axis_Requested_State": 8}, 0x007, struct.pack("<I", 8) + bytes(4)),
    (1, "Set_Axis_State", {"Axis_Requested_State": 1}, 0x027, struct.pack("<I", 1) + bytes(4)),
    (9, "Set_Controller_Mode", {"Control_Mode": 1, "Input_Mode": 1}, 9 << 5 | 0x0B, struct.pack("<II", 1, 1)),
    (2, "Set_Limits", {"Velocity_Limit": 20.0, "Current_Limit": 12.5}, 0x04F, struct.pack("<ff", 20.0, 12.5)),
    (
        62,
        "Get_Encoder_Estimates",
        {"Pos_Estimate": -1.25, "Vel_Estimate": 3.0},
        62 << 5 | 0x09,
        struct.pack("<ff", -1.25, 3.0),
    ),
    (
        1,
        "Heartbeat",
        {"Axis_Error": 0x01000000, "Axis_State": 1, "Procedure_Result": 0, "Trajectory_Done_Flag": 1},
        0x021,
        struct.pack("<IBBB", 0x01000000, 1, 0, 1) + bytes(1),
    ),
    (
        4,
        "Get_Torques",
        {"Torque_Target": 0.75, "Torque_Estimate": 0.5},
        4 << 5 | 0x1C,
        struct.pack("<ff", 0.75, 0.5),
    ),
    (5, "Clear_Errors", {"Identify": 0}, 5 << 5 | 0x18, b"\x00"),
    (6, "Estop", {}, 6 << 5 | 0x02, b""),
]


@pytest.mark.parametrize(("node", "name", "values", "arbitration_id", "data"), TABLE)
def test_frames_are_the_bytes_cansimple_specifies(
    node: int, name: str, values: dict, arbitration_id: int, data: bytes
) -> None:
    assert CODEC.encode(node, name, values) == (arbitration_id, data)
    decoded = CODEC.decode(arbitration_id, data)
    assert (decoded.node_id, decoded.name, decoded.values) == (node, name, values)


def test_the_codes_come_from_odrives_dbc() -> None:
    assert dbc_path().is_file() and dbc_path().name == "odrive-cansimple-0.6.10.dbc"
    assert CODEC.state_codes["IDLE"] == 1 and CODEC.state_codes["CLOSED_LOOP_CONTROL"] == 8
    assert CODEC.error_bits["WATCHDOG_TIMER_EXPIRED"] == 0x01000000
    assert CODEC.control_modes["TORQUE_CONTROL"] == 1 and CODEC.input_modes["PASSTHROUGH"] == 1


@pytest.mark.parametrize(
    ("call", "error", "match"),
    [
        (lambda: CODEC.decode(0x06E, b"\x00" * 4), WrongDlcError, "expected DLC 8, found 4"),
        (lambda: CODEC.decode(0x010 | 3 << 5, bytes(8)), UnknownFrameError, "no command 0x10"),
        (lambda: CODEC.decode(0x800, bytes(8)), UnknownFrameError, "11-bit"),
        (lambda: CODEC.encode(64, "Estop"), OutOfRangeError, "expected 0..63, found 64"),
        (lambda: CODEC.encode(1, "Set_Limits", {"Velocity_Limit": 1.0}), OutOfRangeError, "Current_Limit"),
        (
            lambda: CODEC.encode(1, "Set_Axis_State", {"Axis_Requested_State": -1}),
            OutOfRangeError,
            "Set_Axis",
        ),
        (lambda: CODEC.encode(1, "Set_Warp_Drive", {}), UnknownFrameError, "not in odrive-cansimple"),
    ],
)
def test_bad_frames_and_values_are_refused_in_one_line(call, error: type[FrameError], match: str) -> None:
    with pytest.raises(error, match=match) as raised:
        call()
    assert "\n" not in str(raised.value)


def _axis(**options: float) -> OdriveAxis:
    return OdriveAxis(1, CODEC, torque_limit_nm=0.6, **options)


def _send(axis: OdriveAxis, name: str, values: dict | None, now_s: float) -> list:
    return axis.on_frame(*CODEC.encode(1, name, values), False, now_s)


def _closed_loop_in_torque_mode(axis: OdriveAxis, now_s: float = 0.0) -> None:
    _send(axis, "Set_Controller_Mode", {"Control_Mode": 1, "Input_Mode": 1}, now_s)
    _send(axis, "Set_Axis_State", {"Axis_Requested_State": 8}, now_s)


def test_torque_is_applied_only_in_closed_loop_torque_passthrough() -> None:
    axis = _axis(watchdog_timeout_s=0.0)
    _send(axis, "Set_Input_Torque", {"Input_Torque": 0.25}, 0.0)
    assert axis.torque_for_step(0.0) == 0.0  # IDLE
    _send(axis, "Set_Axis_State", {"Axis_Requested_State": 8}, 0.0)
    assert axis.state == 8 and axis.torque_for_step(0.0) == 0.0  # closed loop, but position control
    _send(axis, "Set_Controller_Mode", {"Control_Mode": 1, "Input_Mode": 6}, 0.0)
    assert axis.torque_for_step(0.0) == 0.0  # TORQUE_RAMP is not modelled: no torque rather than a guess
    _send(axis, "Set_Controller_Mode", {"Control_Mode": 1, "Input_Mode": 1}, 0.0)
    assert axis.torque_for_step(0.0) == 0.25


def test_the_torque_limit_is_the_smaller_of_the_scenarios_and_current_limit_times_kt() -> None:
    axis = _axis(watchdog_timeout_s=0.0, torque_constant_nm_per_a=0.1, current_limit_a=10.0)
    _closed_loop_in_torque_mode(axis)
    _send(axis, "Set_Input_Torque", {"Input_Torque": -2.0}, 0.0)
    assert axis.torque_for_step(0.0) == -0.6  # the scenario's 0.6 N·m, below 10 A × 0.1 N·m/A
    _send(axis, "Set_Limits", {"Velocity_Limit": 10.0, "Current_Limit": 4.0}, 0.0)
    assert axis.torque_for_step(0.0) == pytest.approx(-0.4)  # 4 A × 0.1 N·m/A
    (answer,) = axis.on_frame(CODEC.arbitration_id(1, "Get_Torques"), b"", True, 0.0)
    assert CODEC.decode(*answer).values == {"Torque_Target": -2.0, "Torque_Estimate": pytest.approx(-0.4)}


def test_the_watchdog_drops_the_axis_to_idle_with_its_error_in_simulated_time() -> None:
    axis = _axis(watchdog_timeout_s=0.02)
    _closed_loop_in_torque_mode(axis, 0.0)
    _send(axis, "Set_Input_Torque", {"Input_Torque": 0.3}, 0.0)
    assert axis.torque_for_step(0.019) == pytest.approx(0.3)  # 19 ms: not yet
    assert axis.torque_for_step(0.020) == 0.0  # 20 ms without a frame: the timeout has elapsed
    assert axis.state == 1 and axis.axis_error == 0x01000000 and axis.watchdog_trips == 1
    heartbeat = CODEC.decode(*axis.cyclic_frames(0.020)[-1])
    assert heartbeat.values["Axis_State"] == 1 and heartbeat.values["Axis_Error"] == 0x01000000
    _send(axis, "Set_Axis_State", {"Axis_Requested_State": 8}, 0.03)
    assert axis.state == 1  # refused while the error is active
    _send(axis, "Clear_Errors", {"Identify": 0}, 0.03)
    _send(axis, "Set_Axis_State", {"Axis_Requested_State": 8}, 0.03)
    assert axis.state == 8 and axis.torque_for_step(0.03) == pytest.approx(0.3)


def test_estop_disarms_and_sets_its_error() -> None:
    axis = _axis(watchdog_timeout_s=0.0)
    _closed_loop_in_torque_mode(axis)
    _send(axis, "Set_Input_Torque", {"Input_Torque": 0.3}, 0.0)
    _send(axis, "Estop", None, 0.001)
    assert axis.torque_for_step(0.001) == 0.0 and axis.state == 1 and axis.axis_error == 0x02000000


def test_cyclic_frames_come_at_their_rates() -> None:
    axis = _axis(heartbeat_period_s=0.1, encoder_period_s=0.001)
    axis.measured(0.5, -0.25)
    names = [[CODEC.decode(*frame).name for frame in axis.cyclic_frames(k * 0.001)] for k in range(201)]
    assert sum(n.count("Get_Encoder_Estimates") for n in names) == 201
    assert [k for k, n in enumerate(names) if "Heartbeat" in n] == [0, 100, 200]
    assert CODEC.decode(*axis.cyclic_frames(0.5)[0]).values == {"Pos_Estimate": 0.5, "Vel_Estimate": -0.25}


def test_fjr_profiles_lists_each_profile_with_its_source_file(capsys: pytest.CaptureFixture) -> None:
    from bridge.cli import main

    assert main(["profiles"]) == 0
    out = capsys.readouterr().out
    sources = [line.split("source: ", 1)[1] for line in out.splitlines() if "source: " in line]
    names = [line.split("\t")[0] for line in out.splitlines() if line and not line.startswith("\t")]
    assert names == ["fjr", "odrive", "cia402", "mit"]
    assert sources[0].endswith("fjr_drive.dbc") and sources[1].endswith("odrive-cansimple-0.6.10.dbc")
    assert sources[2].endswith("cia402_cst.eds")
    import canopen
    import cantools

    for source in sources[:2]:  # each one a DBC that cantools, not our code, reads
        assert cantools.database.load_file(source).messages
    assert 0x6071 in canopen.import_od(sources[2], 1)  # an EDS that canopen reads
