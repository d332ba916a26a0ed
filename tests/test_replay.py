"""``fjr replay`` (issue 26): a run's controller fed its own record of the bus again, offline.

Every run here is real: the hosts are separate processes over Zenoh on 127.0.0.1 or python-can's
``udp_multicast`` inside a network namespace the test made (vcan0: tests/test_bridge_processes.py,
inside the VM). The judges are independent of the replay's code: the host's own count of cycles
(controller.json) and rows (controller.csv); the frames' layout read by cantools from the DBCs
(fjr's, and ODrive's own from odrive-can) to pick, and count, the frames a test edits; a fuzzy
controller stepped by hand on measurements decoded by cantools.

A hidden input (the wall clock, an unseeded random source) is injected into the controller by a
``sitecustomize`` module put on PYTHONPATH for that test only: no test hook in the product.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import textwrap
from pathlib import Path

import cantools
import numpy as np
import pytest
from bridge_util import FJR

from bridge.profiles.odrive.codec import dbc_path as odrive_dbc_path
from bridge.protocol.dbc import dbc_path
from bridge.replay import EXIT_CANNOT_REPLAY, EXIT_DIFFERS
from bridge.scenario import SCENARIO_DIR
from controller import ControllerParams, Measurement, make_controller

PROFILE_SETS = {
    "fjr": [],
    "odrive": ["--set", "drive.profile=odrive"],
    "cia402": ["--set", "drive.profile=cia402"],
    # The paper plant's motor angle needs more than the model's ±12.5 rad (docs/profiles.md#mit).
    "mit": ["--set", "drive.profile=mit", "--set", "drive.mit.position_rad=25.0"],
}
QUIET = ["--set", "outputs.plots=false", "--set", "outputs.mcap=false", "--no-progress"]


def _run(out: Path, *options: str, env: dict[str, str] | None = None, prefix: tuple[str, ...] = ()) -> None:
    command = [*prefix, *FJR, "run", str(SCENARIO_DIR / "paper.toml"), "--out", str(out), *QUIET, *options]
    result = subprocess.run(command, capture_output=True, text=True, timeout=240, env=env, check=False)
    assert result.returncode == 0, result.stderr


def _replay(*args: str, env: dict[str, str] | None = None) -> tuple[subprocess.CompletedProcess, dict]:
    result = subprocess.run(
        [*FJR, "replay", *args], capture_output=True, text=True, timeout=240, env=env, check=False
    )
    out = Path(args[args.index("--out") + 1]) if "--out" in args else None
    report_path = (out or Path(args[0]) / "replay") / "replay.json"
    report = json.loads(report_path.read_text()) if report_path.exists() else {}
    return result, report


def _assert_reproduced(run_dir: Path, report: dict, result: subprocess.CompletedProcess) -> None:
    host = json.loads((run_dir / "controller.json").read_text())
    rows = (run_dir / "controller.csv").read_text().count("\n") - 1
    assert result.returncode == 0, result.stderr + result.stdout
    assert report["cycles"] == host["cycles"] == rows > 0
    assert report["commands_compared"] == report["commands_equal"] >= rows * 2  # ≥ a frame a joint a cycle
    assert report["first_difference"] is None
    assert result.stdout.strip().endswith("commands equal bit for bit")


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
@pytest.mark.parametrize("profile", sorted(PROFILE_SETS))
def test_replay_of_a_zenoh_run_is_its_commands_bit_for_bit(tmp_path: Path, profile: str, mode: str) -> None:
    _run(tmp_path, "--duration", "0.3", "--set", f"timing.mode={mode}", *PROFILE_SETS[profile])
    result, report = _replay(str(tmp_path))
    _assert_reproduced(tmp_path, report, result)
    assert report["profile"] == profile and report["direction"] == "recorded"


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
@pytest.mark.parametrize("profile", sorted(PROFILE_SETS))
def test_replay_of_a_udp_multicast_run_is_its_commands_bit_for_bit(
    netns: str, tmp_path: Path, profile: str, mode: str
) -> None:
    _run(
        tmp_path, "--duration", "0.3", "--transport", "udp_multicast", "--set", f"timing.mode={mode}",
        *PROFILE_SETS[profile], prefix=("ip", "netns", "exec", netns),
    )  # fmt: skip
    result, report = _replay(str(tmp_path))
    _assert_reproduced(tmp_path, report, result)


@pytest.mark.slow
def test_replay_of_a_run_with_seeded_faults_is_its_commands(tmp_path: Path) -> None:
    # Loss, duplicates and reordering of the frames the controller gets (and loss of its commands):
    # what it handled is what it recorded, so the replay answers as it did, stale cycles and all.
    faults = ["feedback:loss=2", "sync:duplicate=5", "feedback:delay_ms=0.3,reorder=20", "command:loss=1"]
    _run(
        tmp_path, "--duration", "1.0", "--set", "timing.mode=realtime", "--fault-seed", "7",
        *[f"--fault={rule}" for rule in faults],
    )  # fmt: skip
    injected = json.loads((tmp_path / "summary.json").read_text())["faults"]
    assert injected["feedback"]["injected"]["loss"] > 0 and injected["sync"]["injected"]["duplicate"] > 0
    assert injected["feedback"]["injected"]["reorder"] > 0, injected
    host = json.loads((tmp_path / "controller.json").read_text())
    feedback = host["streams"]["feedback"]
    assert feedback["lost"] > 0 and host["stale_feedback_cycles"] > 0, host  # the faults reached it
    assert host["streams"]["sync"]["duplicated"] > 0, host["streams"]["sync"]
    result, report = _replay(str(tmp_path))
    _assert_reproduced(tmp_path, report, result)


HIDDEN_INPUT = textwrap.dedent(
    """
    import os, random, sys, time

    _kind = os.environ.get("FJR_TEST_HIDDEN_INPUT", "")
    _ours = "bridge.hosts.controller_process" in sys.orig_argv or "replay" in sys.orig_argv
    if _kind and _ours:
        from controller.core import Controller

        _step = Controller.step_values

        def step_values(self, t, measurement, dt):
            # Up to 0.01 N·m from outside the frames: ten steps of the wire's 1 mN·m.
            extra = (time.time() % 1e-3) * 10.0 if _kind == "clock" else random.random() * 0.01
            return [u + extra for u in _step(self, t, measurement, dt)]

        Controller.step_values = step_values
    """
)


@pytest.mark.slow
@pytest.mark.parametrize("hidden", ["clock", "random"])
def test_a_controller_with_a_hidden_input_does_not_replay(tmp_path: Path, hidden: str) -> None:
    inject = tmp_path / "inject"
    inject.mkdir()
    (inject / "sitecustomize.py").write_text(HIDDEN_INPUT)
    env = {**os.environ, "FJR_TEST_HIDDEN_INPUT": hidden}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(inject), env.get("PYTHONPATH", "")]))
    run_dir = tmp_path / "run"
    _run(run_dir, "--duration", "0.3", env=env)
    # The replay runs the same injected code: what it cannot reproduce is the input itself.
    result, report = _replay(str(run_dir), env=env)
    assert result.returncode == EXIT_DIFFERS, result.stderr + result.stdout
    first = report["first_difference"]
    assert first["cycle"] is not None and first["recorded"]["frame"] != first["replayed"]["frame"]
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith(f"differs: first at cycle {first['cycle']} (t = ")
    assert report["commands_equal"] < report["commands_compared"]
    # Without the injection the same code replays its own run exactly (the control of the experiment).
    clean = tmp_path / "clean"
    _run(clean, "--duration", "0.3")
    result, report = _replay(str(clean))
    _assert_reproduced(clean, report, result)


def _edit_one_bit(log: Path, out: Path, is_feedback, is_command, n_joint: int, cycle: int) -> int:
    """Flip bit 6 of data byte 2 of the first feedback frame of ``cycle`` (feedback of cycle k
    follows the commands of cycle k-1): fjr's LinkPosition bit 18 (1.05 rad), the float32 position's
    top mantissa bit for ODrive. Returns the line number edited."""
    lines = log.read_text().splitlines(keepends=True)
    commands = 0
    for number, line in enumerate(lines):
        fields = line.split()
        if len(fields) < 3:
            continue
        ident, _, data = fields[2].partition("#")
        frame_id, payload = int(ident, 16), bytes.fromhex(data)
        if fields[-1] == "T" and is_command(frame_id):
            commands += 1
        elif fields[-1] == "R" and is_feedback(frame_id) and commands == cycle * n_joint:
            edited = payload[:2] + bytes([payload[2] ^ 0x40]) + payload[3:]
            lines[number] = line.replace(f"#{data}", f"#{edited.hex().upper()}")
            out.write_text("".join(lines))
            return number
    raise AssertionError(f"no feedback frame of cycle {cycle} in {log}")


@pytest.mark.slow
@pytest.mark.parametrize("profile", ["fjr", "odrive"])
def test_one_bit_edited_in_one_feedback_frame_is_found_at_its_cycle(tmp_path: Path, profile: str) -> None:
    # Neither frame has a CRC (fjr's compact feedback carries a counter), so the position read
    # changes, and with it cycle 350's command: at t = 0.35 s the paper run's torque is off its
    # limit (inside the ±524 N·m saturation of 0.06–0.27 s a changed input leaves the command be).
    run_dir = tmp_path / "run"
    _run(run_dir, "--duration", "0.5", "--transport", "virtual", *PROFILE_SETS[profile])
    if profile == "fjr":
        database = cantools.database.load_file(str(dbc_path()))
    else:
        database = cantools.database.load_file(str(odrive_dbc_path()))
    names = {message.frame_id: message.name for message in database.messages}

    def name(frame_id: int) -> str:
        return names.get(frame_id if profile == "fjr" else frame_id & 0x1F, "")

    def is_feedback(frame_id: int) -> bool:
        # odrive: the encoder estimates of a motor node (1, 2), not of a link encoder node.
        if profile == "odrive":
            return name(frame_id).endswith("Get_Encoder_Estimates") and frame_id >> 5 in (1, 2)
        return name(frame_id).startswith("Feedback")

    def is_command(frame_id: int) -> bool:
        return name(frame_id).startswith("TorqueCommand") or name(frame_id).endswith("Set_Input_Torque")

    edited = tmp_path / "edited"
    shutil.copytree(run_dir, edited)
    log = edited / "controller_bus.log"
    _edit_one_bit(run_dir / "controller_bus.log", log, is_feedback, is_command, 2, 350)
    result, report = _replay(str(edited))
    assert result.returncode == EXIT_DIFFERS, result.stderr + result.stdout
    assert report["first_difference"]["cycle"] == 350, report["first_difference"]
    assert "first at cycle 350 (t = 0.350 s)" in result.stderr.strip().splitlines()[-1]
    assert report["commands_equal"] >= 350 * 2  # every command before it was equal
    # The unedited record replays exactly.
    result, report = _replay(str(run_dir))
    _assert_reproduced(run_dir, report, result)
    assert report["resent_frames_not_compared"] == 0
    # A configuration frame sent again of the host's own accord (its 0.5 s resend) is counted, not
    # compared: the record with one more copy of its first line, 30 lines on, still replays.
    resent = tmp_path / "resent"
    shutil.copytree(run_dir, resent, ignore=shutil.ignore_patterns("replay"))
    lines = (run_dir / "controller_bus.log").read_text().splitlines(keepends=True)
    assert lines[0].rstrip().endswith(" T")
    (resent / "controller_bus.log").write_text("".join(lines[:30] + lines[:1] + lines[30:]))
    result, report = _replay(str(resent))
    _assert_reproduced(resent, report, result)
    assert report["resent_frames_not_compared"] == 1


@pytest.mark.slow
def test_a_bus_log_of_another_tool_replays_given_the_scenario(tmp_path: Path) -> None:
    # The drive's bus.log and bus.blf (python-can's writers, from the drive's side: its R is the
    # controller's T) of a run on one CAN bus, where bus order is the controller's order; and a
    # candump -L of it (no direction marks at all).
    run_dir = tmp_path / "run"
    _run(run_dir, "--duration", "0.3", "--transport", "virtual")
    candump = tmp_path / "candump.log"
    candump.write_text(
        "".join(
            line.rsplit(" ", 1)[0] + "\n"
            for line in (run_dir / "bus.log").read_text().splitlines()
            if line.strip()
        )
    )
    rows = (run_dir / "controller.csv").read_text().count("\n") - 1
    for log in (run_dir / "bus.log", run_dir / "bus.blf", candump):
        out = tmp_path / f"replay-{log.name}"
        result, report = _replay(str(log), "--scenario", str(run_dir / "scenario.json"), "--out", str(out))
        assert result.returncode == 0, (log, result.stderr)
        assert report["direction"] == "by id" and report["cycles"] == rows
        assert report["commands_compared"] == report["commands_equal"] == 2 * rows
    # Without the scenario a lone log cannot be replayed, and says so.
    result, _ = _replay(str(candump))
    assert result.returncode == EXIT_CANNOT_REPLAY
    assert result.stderr.strip() == (
        f"fjr replay: error: {candump}: a bus log on its own needs the run's scenario (--scenario FILE)"
        " (exit 2)"
    )


@pytest.mark.slow
def test_what_if_fuzzy_equals_a_fuzzy_controller_stepped_by_hand(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    _run(run_dir, "--duration", "0.5", "--transport", "virtual")
    out = tmp_path / "what-if"
    result, report = _replay(str(run_dir), "--set", "controller.approximator=fuzzy", "--out", str(out))
    assert result.returncode == EXIT_DIFFERS, result.stderr  # another controller: other commands
    assert result.stderr.strip().splitlines()[-1].startswith("what-if (open loop): the commands differ")
    assert (out / "replay.png").stat().st_size > 10_000
    assert "open loop" in report["note"]
    # The measurements, decoded from the recorded frames by cantools (docs/protocol.md: the wire
    # carries r·q_m and r·q̇_m), into a fuzzy controller stepped here.
    scenario = json.loads((run_dir / "scenario.json").read_text())
    ratios = [float(r) for r in scenario["drive"]["gear_ratio"]]  # the paper scenario states them
    database = cantools.database.load_file(str(dbc_path()))
    feedback: dict[int, list[float]] = {}  # node → (q, qd, r·qm, r·qmd), the latest
    measurements: list[list[float]] = []
    for line in (run_dir / "controller_bus.log").read_text().splitlines():
        fields = line.split()
        if len(fields) < 4 or fields[3] != "R":
            continue
        ident, _, data = fields[2].partition("#")
        message = database.get_message_by_frame_id(int(ident, 16))
        if message.name.startswith("FeedbackCompact"):
            values = message.decode(bytes.fromhex(data))
            node = int(message.name.rsplit("N", 1)[1])
            feedback[node] = [values["LinkPosition"], values["LinkVelocity"], values["MotorPositionLink"],
                              values["MotorVelocityLink"]]  # fmt: skip
        elif message.name == "Sync":
            one, two = feedback[1], feedback[2]
            measurements.append(
                [one[0], two[0], one[1], two[1], one[2] / ratios[0], two[2] / ratios[1],
                 one[3] / ratios[0], two[3] / ratios[1]]
            )  # fmt: skip
    params = ControllerParams.model_validate({**scenario["controller"], "approximator": "fuzzy"})
    by_hand = make_controller(params)
    table = np.genfromtxt(out / "replay.csv", delimiter=",", names=True)
    assert len(table) == len(measurements) == 500
    dt = scenario["timing"]["step_s"]
    worst = 0.0
    for k, m in enumerate(measurements):
        given = Measurement(np.array(m[0:2]), np.array(m[2:4]), np.array(m[4:6]), np.array(m[6:8]))
        u = np.clip(by_hand.step_values(k * dt, given, dt), -524.286, 524.286)
        replayed = [table["u_replayed1"][k], table["u_replayed2"][k]]
        # cantools scales in float64 as the compiled decoder does, to the last bit or one ulp;
        # the adaptive laws integrate it, so the bound is relative and tight.
        worst = max(worst, *(abs(a - b) / max(1.0, abs(a)) for a, b in zip(u, replayed, strict=True)))
    assert worst < 1e-9, worst
    # And the replay was given those measurements.
    np.testing.assert_allclose(table["q1"], [m[0] for m in measurements], rtol=0, atol=1e-12)
    recorded_u = table["u_recorded1"]
    assert not np.allclose(recorded_u, table["u_replayed1"])  # the BSS controller commanded otherwise
    assert math.isfinite(float(recorded_u[-1]))


@pytest.mark.parametrize(
    ("remove", "words"),
    [
        ("controller_bus.log", "no controller_bus.log, the controller's record of the frames it handled"),
        ("scenario.json", "no scenario.json (the scenario the controller ran"),
    ],
)
def test_a_folder_that_cannot_be_replayed_says_what_is_missing(
    tmp_path: Path, remove: str, words: str
) -> None:
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "scenario.json").write_text(
        json.dumps({"name": "paper", "source": str(SCENARIO_DIR / "paper.toml")})
    )
    (folder / "controller_bus.log").write_text("(1.000000) fjr0 080#00 R\n")
    (folder / remove).unlink()
    result, _ = _replay(str(folder))
    assert result.returncode == EXIT_CANNOT_REPLAY
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0] and lines[0].endswith("(exit 2)"), lines


def test_a_malformed_line_is_named(tmp_path: Path) -> None:
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "scenario.json").write_text(json.dumps({"name": "paper"}))
    (folder / "controller_bus.log").write_text(
        "(1.000000) fjr0 080#00 R\n(1.000100) fjr0 this is not a frame\n"
    )
    result, _ = _replay(str(folder))
    assert result.returncode == EXIT_CANNOT_REPLAY
    assert f"{folder / 'controller_bus.log'}:2: not a candump -L line" in result.stderr


# The compiled reader against the Python one, and both against frames written out by hand.
CANDUMP_LINES = [
    (b"(1798083976.672603) fjr0 401#5C006A18 T", (0x401, "5C006A18", False, False, False), False),
    (b"(0.000001) can0 080#00 R", (0x080, "00", False, False, False), True),
    (b"(12.5) vcan0 1F334455#1122334455667788", (0x1F334455, "1122334455667788", False, True, False), None),
    (b"(3.250000) can1 029#R", (0x029, "", False, False, True), None),
    (b"(3.250000) can1 029#R8 T", (0x029, "", False, False, True), False),
    (b"(4.000000) can0 123##1" + b"AB" * 12, (0x123, "AB" * 12, True, False, False), None),
    (b"(5.000000) can0 7FF# R", (0x7FF, "", False, False, False), True),
    (b"(6.000000) can0 101#F9300080 R\r", (0x101, "F9300080", False, False, False), True),
]


def _as_tuple(frame) -> tuple:
    if type(frame) is tuple:
        return (frame[0], frame[1].hex().upper(), frame[2], frame[3], frame[4])
    return (
        frame.arbitration_id,
        frame.data.hex().upper(),
        frame.is_fd,
        frame.is_extended_id,
        frame.is_remote,
    )


def test_the_compiled_candump_reader_equals_the_python_one_and_the_frames_written_by_hand(
    tmp_path: Path,
) -> None:
    from bridge import replay

    compiled = replay._compiled_candump()
    if compiled is None:
        pytest.skip("bridge.transport._native not built here: the Python reader runs (tested below)")
    text = b"\n  \n".join(line for line, _, _ in CANDUMP_LINES) + b"\n"
    stamps, frames, marks = compiled(text, replay.Frame)
    py_stamps, py_frames, py_marks = replay.read_candump_python(text, tmp_path / "x.log")
    assert stamps == py_stamps == [float(line[1 : line.index(b")")]) for line, _, _ in CANDUMP_LINES]
    assert (
        [_as_tuple(f) for f in frames]
        == [_as_tuple(f) for f in py_frames]
        == [row for _, row, _ in CANDUMP_LINES]
    )
    assert marks == py_marks == [mark for _, _, mark in CANDUMP_LINES]
    # A sent frame is a tuple, any other a Frame, in both.
    assert (
        [type(f) is tuple for f in frames]
        == [type(f) is tuple for f in py_frames]
        == [m is False for m in marks]
    )


@pytest.mark.parametrize(
    "line",
    [b"(1.0) can0 800#00 R", b"(1.0) can0 123#123 R", b"(1.0) can0 123#00112233445566778899 R",
     b"1.0 can0 123#00 R", b"(1.0) can0 123#00 X", b"(1.0) can0 123##1" + b"00" * 9, b"(1.0)can0 123#00"],
)  # fmt: skip
def test_a_line_either_reader_refuses_is_named_by_the_python_one(tmp_path: Path, line: bytes) -> None:
    from bridge import replay

    compiled = replay._compiled_candump()
    text = b"(0.5) can0 080#00 R\n" + line + b"\n"
    if compiled is not None:
        assert compiled(text, replay.Frame) is None
    with pytest.raises(replay.ReplayError, match=r"x\.log:2: "):
        replay.read_candump(text, tmp_path / "x.log")
