"""Runs that never lie and refuse what cannot work before they start (issue 9).

* A run in which a drive went torque-off after start-up (watchdog → FAULT) ends non-zero (7), even
  though it ran to its end. The fault is real: the controller's bus loses 30 cycles of commands.
* In realtime a command older than the freshness window (a replay) is never applied.
* SIGTERM to ``fjr run`` is handled like Ctrl-C: forwarded, files flushed, exit 143, no traceback.
* Load-time validation: one line naming the field, never the whole scenario.
* A read-only run folder and a full disk (small tmpfs mounts the test makes) fail before the run.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from bridge_util import FJR, paper, run_fjr, start_long_run

from bridge import run
from bridge.cycle.assembly import make_controller_side, make_drive_side, make_plant, plant_setup
from bridge.cycle.drive_side import to_frames
from bridge.hosts.report import EXIT_CONFIG, EXIT_DRIVE_FAULT, EXIT_TERMINATED
from bridge.hosts.wiring import ROLE_CONTROLLER, open_for_role
from bridge.protocol import TorqueCommand, counter_for_cycle, layout
from bridge.scenario import SCENARIO_DIR, ScenarioError, load_scenario


def _lossy_controller_bus(monkeypatch: pytest.MonkeyPatch, first: int, last: int) -> None:
    """The controller's bus loses its command frames number ``first``..``last`` (counted from 0)."""
    command_ids = {layout.TORQUE_COMMAND.arbitration_id(node) for node in (1, 2)}

    def open_lossy(scenario, role, **extra):
        transport = open_for_role(scenario, role, **extra)
        if role == ROLE_CONTROLLER:
            send, send_many = transport.send, transport.send_many
            count = [0]

            def kept(frame):
                if frame.arbitration_id in command_ids:
                    count[0] += 1
                    if first <= count[0] - 1 <= last:
                        return False
                return True

            def lossy_send(frame):
                return send(frame) if kept(frame) else None

            def lossy_send_many(frames):
                return send_many([frame for frame in frames if kept(frame)])

            transport.send = lossy_send
            transport.send_many = lossy_send_many
        return transport

    monkeypatch.setattr(run, "open_for_role", open_lossy)


@pytest.mark.slow
def test_a_run_whose_drives_faulted_is_not_completed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # Cycles 100..129 get no command: 30 ms > watchdog 20 ms (FAULT, latched: the controller never
    # acknowledges it), < abort 100 ms (the run goes on to its end with the arm unpowered).
    _lossy_controller_bus(monkeypatch, first=200, last=259)
    scenario = paper(0.5, **{"transport.kind": "virtual", "timing.lockstep_timeout_ms": 20.0})
    outcome = run.run_scenario(scenario, tmp_path, show_progress=False)
    assert outcome.exit_code == EXIT_DRIVE_FAULT, outcome.message
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["cycles_completed"] == summary["cycles_planned"] == 500
    assert summary["watchdog_trips"] == 2
    # The 60 commands the bus lost are counted lost on the receiving side; nothing else is missing.
    commands = summary["frames"]["command"]
    assert (commands["sent"], commands["received"], commands["lost"], commands["in_flight"]) == (
        1000,
        940,
        60,
        0,
    )
    assert commands["not_in_time"] >= 60  # + cycles a loaded machine answered after the timeout
    assert json.loads((tmp_path / "drive.json").read_text())["missing_command_cycles"] == {
        "1": [[100, 129]],
        "2": [[100, 129]],
    }
    problems = summary["drive_problems"]
    assert len(problems) == 2
    assert "node 1 was torque-off for" in problems[0] and "FAULT (WATCHDOG_EXPIRED)" in problems[0]
    health = summary["drive_health"]["1"]
    # The watchdog expires 20 ms after the last valid command (cycle 99 at t = 0.099 s).
    assert math.isclose(health["first_torque_off_s"], 0.119, abs_tol=1e-9)
    assert health["torque_off_cycles"] == 500 - 119
    assert "drive fault" in outcome.message and "torque-off" in outcome.message


@pytest.mark.slow
def test_a_clean_run_has_no_drive_problems(tmp_path: Path) -> None:
    outcome = run.run_scenario(paper(0.3, **{"transport.kind": "virtual"}), tmp_path, show_progress=False)
    assert outcome.exit_code == 0, outcome.message
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["drive_problems"] == []
    assert all(h["came_up"] and h["torque_off_cycles"] == 0 for h in summary["drive_health"].values())


@pytest.fixture
def realtime_pair() -> Iterator[tuple]:
    scenario = paper(1.0, **{"timing.mode": "realtime"})
    setup = plant_setup(scenario)
    plant = make_plant(scenario, setup)
    drive = make_drive_side(scenario, plant, setup)
    ctrl = make_controller_side(scenario, setup.gear_ratio)
    for frame in ctrl.startup_frames():
        for reply in drive.on_frame(frame, lockstep=False):
            ctrl.on_frame(reply)
    yield drive, ctrl
    plant.close()


def _command(drive, cycle: int, torque_nm: float):
    encoded = drive.codec.encode_torque_command(TorqueCommand(1, torque_nm, True, counter_for_cycle(cycle)))
    return to_frames([encoded])[0]


@pytest.mark.parametrize(
    ("age", "applied"), [(0, True), (1, True), (7, True), (8, False), (10, False), (14, False)]
)
def test_realtime_applies_only_fresh_commands(realtime_pair: tuple, age: int, applied: bool) -> None:
    drive, ctrl = realtime_pair
    for k in range(20):  # cycles 0..14 answered in time, then 15..19 unanswered (5 ms < watchdog)
        for frame in drive.cycle_frames():
            for reply in ctrl.on_frame(frame):
                if k < 15:
                    drive.on_frame(reply, lockstep=False)
        drive.finish_cycle(lockstep=False)
    before = drive.units[0].setpoint_nm
    stats = drive.stats.streams["command"]
    stale_before, late_before = stats.stale, stats.late
    drive.cycle_frames()
    # A command answering cycle k - age (a replayed or long-delayed frame) arrives in cycle k.
    drive.on_frame(_command(drive, drive.cycle - age, 7.25), lockstep=False)
    assert (drive.units[0].setpoint_nm == 7.25) is applied
    if not applied:
        assert drive.units[0].setpoint_nm == before
    assert stats.stale - stale_before == (0 if applied else 1)
    assert stats.late - late_before == (1 if applied and age else 0)


@pytest.mark.slow
def test_sigterm_to_fjr_run_flushes_and_exits_143(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    process, _pids = start_long_run(run_dir)
    process.send_signal(signal.SIGTERM)
    _stdout, stderr = process.communicate(timeout=60)
    assert process.returncode == EXIT_TERMINATED, stderr
    assert "Traceback" not in stderr and "BrokenPipeError" not in stderr, stderr
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["processes"]["interrupted"] == "SIGTERM"
    for host in ("drive_emulator", "controller"):
        assert summary["processes"][host]["exit_code"] == EXIT_TERMINATED, summary["processes"]
    assert 0 < summary["cycles_completed"] < summary["cycles_planned"]
    for name in ("plant.csv", "controller.csv", "drive.json", "controller.json", "bus.log", "bus.blf"):
        assert (run_dir / name).stat().st_size > 0, name
    assert "terminated (SIGTERM)" in stderr.strip().splitlines()[-1]


PAPER = (SCENARIO_DIR / "paper.toml").read_text()


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            PAPER.replace("node_ids = [1, 2]", "node_ids = [1, 9]"),
            "drive.node_ids: expected node ids 1..8 (the nodes of the drive protocol's DBC), found [9]",
        ),
        (
            PAPER.replace("step_s = 0.001", 'step_s = "0.001"'),
            "timing.step_s: Input should be a valid number (found '0.001')",
        ),
        (
            PAPER.replace("duration_s = 20.0", "duration_s = true"),
            "timing.duration_s: Input should be a valid number (found True)",
        ),
        (
            # No upper bound (what bounds a run is the disk: tests/test_sample_histogram.py), but finite.
            PAPER.replace("duration_s = 20.0", "duration_s = inf"),
            "timing.duration_s: Input should be a finite number (found inf)",
        ),
        (
            PAPER.replace("watchdog_ms = 20.0", "watchdog_ms = -1"),
            "drive.watchdog_ms: Input should be greater than 0 (found -1)",
        ),
        ("", "empty scenario file"),
        (
            PAPER + '\n[plant.parameters]\n"K[1]" = "stiff"\n',
            "plant.parameters.K[1]: expected a number or true or false (found 'stiff')",
        ),
        (
            PAPER.replace('approximator = "bss"', 'approximator = "bss"\nn_joint = 3'),
            "expected controller.n_joint == len(drive.node_ids), found 3 != 2",
        ),
    ],
)
def test_load_errors_are_one_short_line(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "s.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as error:
        load_scenario(path)
    line = str(error.value)
    assert line.startswith(f"{path}: ") and message in line, line
    assert "\n" not in line and len(line) < 300 and "{'" not in line and "constrained" not in line, line


def test_a_missing_fmu_names_the_scenario_file(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text(PAPER.replace('fmu = "builtin"', 'fmu = "no-such.fmu"'))
    result = run_fjr("run", str(path), "--out", str(tmp_path / "r"), timeout=60)
    assert result.returncode == EXIT_CONFIG
    assert result.stderr.strip() == f"fjr run: error: {path}: plant.fmu: FMU file 'no-such.fmu' not found"


@pytest.fixture
def small_mount(tmp_path: Path) -> Iterator[callable]:
    mounts: list[Path] = []

    def mount(options: str) -> Path:
        point = tmp_path / f"mnt{len(mounts)}"
        point.mkdir()
        result = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(point)],
            capture_output=True,
            text=True,
            check=False,
        )
        if result.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here: {result.stderr.strip()}")
        mounts.append(point)
        return point

    yield mount
    for point in mounts:
        subprocess.run(["umount", str(point)], check=False)


def _fjr_run(out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return run_fjr("run", "paper", "--out", str(out), "--no-progress", *extra, timeout=120)


@pytest.mark.slow
def test_a_read_only_run_folder_fails_before_the_run(small_mount) -> None:
    read_only = small_mount("ro,size=1m")
    started = time.monotonic()
    result = _fjr_run(read_only / "run")
    assert result.returncode == EXIT_CONFIG, result.stderr
    assert result.stderr.strip().startswith(f"fjr run: error: run folder {read_only / 'run'}: not writable")
    assert "Traceback" not in result.stderr
    assert time.monotonic() - started < 30


@pytest.mark.slow
def test_a_full_disk_fails_before_the_run(small_mount) -> None:
    tiny = small_mount("size=4m")
    result = _fjr_run(tiny / "run")  # 20 s of the paper scenario writes ~51 MB
    assert result.returncode == EXIT_CONFIG, result.stderr
    line = result.stderr.strip()
    assert (
        line.startswith(f"fjr run: error: run folder {tiny / 'run'}: ")
        and "MB free, the run needs about" in line
    )
    assert not (tiny / "run" / "plant.csv").exists()
    # A run that fits goes ahead in the same folder.
    assert _fjr_run(tiny / "run", "--duration", "0.2", "--transport", "virtual").returncode == 0
    assert os.path.getsize(tiny / "run" / "summary.json") > 0


@pytest.mark.slow
def test_a_disk_that_fills_up_during_the_run_is_exit_8_not_success(small_mount) -> None:
    # Room for the start-up check (3 s: ≈ 7.8 MB estimated, with the 1 MB headroom), then filled.
    tiny = small_mount("size=12m")
    process = subprocess.Popen(
        [
            *FJR,
            "run",
            "paper",
            "--duration",
            "3",
            "--transport",
            "virtual",
            "--out",
            str(tiny / "run"),
            "--no-progress",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 60
    while not (tiny / "run" / "plant.csv").exists() and time.monotonic() < deadline:
        time.sleep(0.02)
    with (tiny / "filler").open("wb") as filler:  # another writer takes the rest of the disk
        try:
            while True:
                filler.write(b"\0" * (1 << 16))
                filler.flush()
        except OSError:
            pass
    _stdout, stderr = process.communicate(timeout=120)
    assert process.returncode == 8, stderr
    last = stderr.strip().splitlines()[-1]
    assert last.startswith("fjr run: ") and "could not be written" in last and "(exit 8)" in last, stderr
    assert "Traceback" not in stderr, stderr
