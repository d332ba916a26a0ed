"""End to end with real separate processes: ``fjr run`` and the two hosts over Zenoh on 127.0.0.1,
over python-can udp_multicast inside a network namespace the test creates, and over SocketCAN vcan0
when this kernel has one. Zenoh sessions use explicit tcp/127.0.0.1 endpoints, no multicast scouting.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from bridge_util import (
    FJR,
    assert_equals_in_process,
    children_running,
    paper,
    plant_columns,
    start_long_run,
)

from bridge.scenario import SCENARIO_DIR
from bridge.transport import free_tcp_port


def fjr(*args: str, timeout: float = 240, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*FJR, *args], capture_output=True, text=True, timeout=timeout, check=False, cwd=cwd
    )


@pytest.mark.slow
def test_zenoh_two_processes_lockstep_equals_in_process(tmp_path: Path) -> None:
    result = fjr("run", str(SCENARIO_DIR / "paper.toml"), "--duration", "1.0", "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == str(tmp_path / "summary.json")
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["transport"] == "zenoh"
    assert summary["mode"] == "lockstep"
    processes = summary["processes"]
    assert processes["drive_emulator"]["exit_code"] == 0
    assert processes["controller"]["exit_code"] == 0
    assert processes["drive_emulator"]["pid"] != processes["controller"]["pid"] != os.getpid()
    assert summary["frames"]["command"]["lost"] == 0
    assert summary["frames"]["command"]["received"] == 2000
    for key in ("p50", "p99", "max"):
        assert summary["latency_us"][key] > 0
    for name in ("timeseries.csv", "plant.csv", "controller.csv", "bus.log", "bus.blf", "tracking.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert_equals_in_process(tmp_path, paper(1.0))


@pytest.mark.slow
def test_bus_log_holds_every_frame_the_drive_saw(tmp_path: Path) -> None:
    import can

    result = fjr("run", str(SCENARIO_DIR / "paper.toml"), "--duration", "0.2", "--transport", "virtual",
                 "--out", str(tmp_path))  # fmt: skip
    assert result.returncode == 0, result.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    for log in ("bus.log", "bus.blf"):
        messages = list(can.LogReader(str(tmp_path / log)))
        rx = [m for m in messages if m.is_rx]
        tx = [m for m in messages if not m.is_rx]
        frames = summary["frames"]
        assert len(rx) == frames["command"]["received"] + frames["config"]["received"], log
        assert len(tx) == (
            frames["feedback"]["sent"]
            + frames["sync"]["sent"]
            + frames["status"]["sent"]
            + frames["config"]["sent"]
        ), log


@pytest.mark.slow
def test_realtime_run_reports_latency_and_deadlines(tmp_path: Path) -> None:
    result = fjr("run", str(SCENARIO_DIR / "paper.toml"), "--duration", "2.0", "--mode", "realtime",
                 "--out", str(tmp_path))  # fmt: skip
    summary = json.loads((tmp_path / "summary.json").read_text())
    # Wall-clock pacing on a shared machine may really lose the drives (late commands → watchdog):
    # then the verdict must say so (7) and name them; otherwise the run is clean (0).
    if summary["drive_problems"]:
        assert result.returncode == 7, result.stderr
        assert "drive fault" in result.stderr.strip().splitlines()[-1]
    else:
        assert result.returncode == 0, result.stderr
        assert summary["watchdog_trips"] == 0
    assert summary["mode"] == "realtime"
    assert summary["cycles_completed"] == 2000
    # Every frame sent was received, lost or still in flight at the stop, and the three add up.
    for name, stream in summary["frames"].items():
        assert (
            stream["sent"] == stream["received"] + stream["corrupted"] + stream["lost"] + stream["in_flight"]
        ), name
        assert stream["lost"] >= 0 and stream["in_flight"] >= 0, name
    commands = summary["frames"]["command"]
    # Reliable loopback: nothing is lost (answers to the drives' last cycles may be on their way).
    assert commands["lost"] == 0
    assert isinstance(summary["deadline_misses"], int)
    # One round trip per command received, but for those aliased onto a newer Sync (> 14 cycles late).
    assert 0 < summary["latency_us"]["count"] <= commands["received"]
    assert summary["latency_us"]["p50"] <= summary["latency_us"]["p99"] <= summary["latency_us"]["max"]
    # From the release (before the drive's own work of the cycle) is longer, command by command.
    release = summary["release_to_command_us"]
    assert release["count"] == summary["latency_us"]["count"]
    assert release["p50"] > summary["latency_us"]["p50"] and release["max"] >= summary["latency_us"]["max"]
    assert summary["timing"]["gc_disabled"] is True
    if summary["timing"]["sched_fifo"]:  # root here: zenoh's threads were raised below the loop
        assert summary["timing"]["io_threads_fifo"] >= 1
        assert summary["controller_timing"]["io_threads_fifo"] >= 1
    assert np.isfinite(summary["tracking"]["max_error_0_5s_rad"]).all()


def _wait_for_progress(process: subprocess.Popen[str], cycles: int, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    assert process.stdout is not None
    while time.monotonic() < deadline:
        line = process.stdout.readline()
        if not line:
            break
        if json.loads(line)["progress"] >= cycles:
            return
    raise AssertionError(f"drive host did not reach cycle {cycles} within {timeout} s")


@pytest.mark.parametrize("profile", ["fjr", "odrive", "cia402"])
@pytest.mark.slow
def test_killed_controller_trips_watchdog_and_ends_the_run_cleanly(tmp_path: Path, profile: str) -> None:
    # Safe torque off in each profile's own terms: a fjr drive's watchdog, an ODrive axis's watchdog
    # (IDLE with WATCHDOG_TIMER_EXPIRED), a CiA 402 drive's RPDO timeout (FAULT with EMCY 0x8250).
    port = free_tcp_port()
    scenario = paper(30.0, **{"transport.zenoh.listen": [f"tcp/127.0.0.1:{port}"],
                              "timing.lockstep_timeout_ms": 20.0, "drive.profile": profile})  # fmt: skip
    scenario_file = tmp_path / "scenario.json"
    scenario_file.write_text(scenario.model_dump_json())
    drive = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bridge.hosts.drive_process",
            str(scenario_file),
            "--out",
            str(tmp_path),
            "--progress",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    controller = subprocess.Popen(
        [sys.executable, "-m", "bridge.hosts.controller_process", str(scenario_file), "--out", str(tmp_path)]
    )
    try:
        _wait_for_progress(drive, 300, timeout=60)
        controller.send_signal(signal.SIGKILL)
        controller.wait(10)
        assert drive.wait(60) == 3
    finally:
        for process in (drive, controller):
            if process.poll() is None:
                process.kill()
    report = json.loads((tmp_path / "drive.json").read_text())
    assert report["exit_code"] == 3
    assert "controller lost" in report["reason"]
    assert report["watchdog_trips"] == 2
    assert report["final_state"] == ["FAULT", "FAULT"]
    plant = plant_columns(tmp_path / "plant.csv")
    commanded = np.isfinite(plant["tau_cmd[1]"])
    last_valid_t = plant["t"][commanded][-1]
    expected_trip = last_valid_t + scenario.drive.watchdog_ms / 1000.0
    assert report["watchdog_trip_times_s"] == [pytest.approx(expected_trip, abs=1e-9)] * 2
    after = plant["t"] >= expected_trip - 1e-9
    assert after.any()
    assert np.all(plant["tau_applied[1]"][after] == 0.0)
    assert np.all(plant["tau_applied[2]"][after] == 0.0)
    if profile == "odrive":
        assert report["axis_errors"] == {"1": 0x01000000, "2": 0x01000000}  # WATCHDOG_TIMER_EXPIRED
    if profile == "cia402":
        assert report["emcy"] == {"1": [0x8250], "2": [0x8250]}  # CiA 301: RPDO timeout


@pytest.mark.slow
def test_fjr_run_ends_non_zero_when_a_child_dies(tmp_path: Path) -> None:
    run_dir = tmp_path / "crash-run"
    process, pids = start_long_run(run_dir)
    try:
        os.kill(pids["controller"], signal.SIGKILL)
        _, stderr = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            process.kill()
    # The host that failed first is the verdict (exit 1: killed by a signal); what the drives did
    # about it (their watchdog, then "controller lost") follows in the same line.
    assert process.returncode == 1, stderr
    last = stderr.strip().splitlines()[-1]
    assert last.startswith(
        "fjr run: controller was killed by signal 9 (SIGKILL); then drive emulator exited with 3"
    ), last
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["processes"]["controller"]["exit_code"] == -signal.SIGKILL
    assert summary["watchdog_trips"] == 2
    assert (run_dir / "plant.csv").stat().st_size > 0


def test_udp_multicast_two_processes_in_a_network_namespace(netns: str, tmp_path: Path) -> None:
    scenario = str(SCENARIO_DIR / "paper.toml")
    command = ["ip", "netns", "exec", netns, *FJR, "run", scenario, "--duration", "1.0",
               "--transport", "udp_multicast", "--out", str(tmp_path)]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, timeout=240, check=False)
    assert result.returncode == 0, result.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["transport"] == "udp_multicast"
    assert summary["frames"]["command"]["lost"] == 0
    assert_equals_in_process(tmp_path, paper(1.0))


@pytest.mark.vcan
@pytest.mark.skipif(
    not Path("/sys/class/net/vcan0").exists(), reason="vcan0 not present (this kernel has no CAN support)"
)
@pytest.mark.parametrize(
    ("profile", "duration"), [("fjr", 1.0), ("odrive", 0.2), ("cia402", 0.2), ("mit", 0.2)]
)
def test_socketcan_vcan0_lockstep_equals_in_process(tmp_path: Path, profile: str, duration: float) -> None:
    # Each drive protocol over the kernel's SocketCAN (the VM's vcan0); shorter for the profiles
    # that go through cantools / canopen in Python (the VM emulates its CPU).
    # The VM emulates its CPU (TCG): a cycle of the Python-heavy profiles can take longer than the
    # default 200 ms lockstep wait, and a command that misses it is held (a different run, not a
    # wrong one). Equality is what is tested here, so the wait is long and a timeout is named.
    # mit: the paper plant's motor angle needs more than the model's ±12.5 rad (docs/profiles.md#mit).
    sets = {"drive.mit.position_rad": 25.0} if profile == "mit" else {}
    result = fjr(
        "run", str(SCENARIO_DIR / "paper-vcan.toml"), "--duration", str(duration), "--profile", profile,
        "--set", "timing.lockstep_timeout_ms=5000", "--out", str(tmp_path),
        *[f"--set={key}={value}" for key, value in sets.items()],
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["timing"]["lockstep_timeouts"] == 0, summary["timing"]
    assert_equals_in_process(tmp_path, paper(duration, **{"drive.profile": profile, **sets}))
    _assert_replays(tmp_path)


def _assert_replays(run_dir: Path) -> None:
    """The run replayed (issue 26): every command the controller sent, bit for bit. In this process
    (tests/test_replay.py runs the command): under the VM's TCG a fresh interpreter's imports
    alone take half a minute."""
    from bridge.replay import run_replay

    code, line, report = run_replay(run_dir, None)
    assert code == 0, line
    host = json.loads((run_dir / "controller.json").read_text())
    assert report["cycles"] == host["cycles"] > 0
    assert report["commands_compared"] == report["commands_equal"] >= 2 * host["cycles"]


@pytest.mark.vcan
@pytest.mark.skipif(
    not Path("/sys/class/net/vcan0").exists(), reason="vcan0 not present (this kernel has no CAN support)"
)
@pytest.mark.parametrize("profile", ["fjr", "odrive", "cia402", "mit"])
def test_socketcan_vcan0_realtime_replays_bit_for_bit(tmp_path: Path, profile: str) -> None:
    # Realtime on the kernel's SocketCAN: the controller's record replays exactly whatever the
    # emulated CPU (TCG) did to the timing. 100 Hz, a 2 s watchdog and 10 s before a silent
    # controller is given up: the VM's Python is ~15x slower (its first cycles slower still; at
    # 250 Hz the fjr run's drives were never enabled there, exit 7), and a run that trips a drive
    # is not the run this test is about.
    sets = ["--set", "drive.mit.position_rad=25.0"] if profile == "mit" else []
    result = fjr(
        "run", str(SCENARIO_DIR / "paper-vcan.toml"), "--duration", "0.6", "--profile", profile,
        "--set", "timing.mode=realtime", "--set", "timing.step_s=0.01", "--set", "drive.watchdog_ms=2000",
        "--set", "timing.abort_after_lost_ms=10000",
        "--set", "outputs.plots=false", "--out", str(tmp_path), *sets,
    )  # fmt: skip
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert result.returncode == 0, (result.stderr, summary.get("frames"), summary.get("latency_us"))
    _assert_replays(tmp_path)


def test_bad_scenario_field_exits_2_with_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[drive]\nwatchdog_ms = "soon"\n')
    result = fjr("run", str(bad), "--out", str(tmp_path / "run"))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1
    assert "drive.watchdog_ms" in lines[0] and str(bad) in lines[0]


def test_wrong_fmu_exits_2_naming_the_file(tmp_path: Path) -> None:
    not_an_fmu = tmp_path / "plant.fmu"
    not_an_fmu.write_bytes(b"this is not a zip archive")
    scenario = tmp_path / "s.toml"
    scenario.write_text(f'name = "s"\n[plant]\nfmu = "{not_an_fmu}"\n[transport]\nkind = "virtual"\n')
    result = fjr("run", str(scenario), "--out", str(tmp_path / "run"))
    assert result.returncode == 2
    assert "plant.fmu" in result.stderr and "not a readable FMU" in result.stderr


@pytest.mark.slow
def test_diverging_plant_stops_cleanly_with_files_flushed(tmp_path: Path) -> None:
    # The FMU's default planar arm (stiff joints, D⁻¹rK ≫ 1) with the printed design diverges
    # (paper-math §3.3): the drive must stop with a reason, not crash, and keep what it recorded.
    scenario = tmp_path / "diverge.toml"
    scenario.write_text('name = "diverge"\n[transport]\nkind = "virtual"\n[timing]\nduration_s = 3.0\n')
    result = fjr("run", str(scenario), "--out", str(tmp_path / "run"))
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    if result.returncode == 0:
        pytest.fail(
            f"expected the printed design to fail on the stiff planar arm; summary: {summary['tracking']}"
        )
    # The motor runs away until its feedback frame cannot carry the velocity: the drive trips (exit
    # 7), as a real drive does; the plant did not fail. The first line said why, and what to set.
    assert result.returncode == 7, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 2, result.stderr
    assert lines[0].startswith("fjr run: warning: plant.preset and controller.input_gain_scaling")
    assert "beyond the" in lines[1] and "FaultCode FEEDBACK_RANGE" in lines[1]
    plant = plant_columns(tmp_path / "run" / "plant.csv")
    assert 0 < len(plant["k"]) < 3000
    assert summary["cycles_completed"] == len(plant["k"])


@pytest.mark.slow
def test_ctrl_c_stops_both_processes_and_flushes_everything(tmp_path: Path) -> None:
    run_dir = tmp_path / "interrupted"
    # A terminal's Ctrl-C sends SIGINT to the whole foreground process group: do the same.
    process, _ = start_long_run(run_dir, new_session=True)
    try:
        os.killpg(process.pid, signal.SIGINT)
        _, stderr = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    assert process.returncode == 130, stderr
    assert not children_running(str(run_dir))
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["processes"]["drive_emulator"]["exit_code"] == 130
    assert summary["processes"]["controller"]["exit_code"] == 130
    plant = plant_columns(run_dir / "plant.csv")
    assert 0 < len(plant["k"]) < 60000
    assert summary["cycles_completed"] == len(plant["k"])
    assert (run_dir / "bus.log").stat().st_size > 0
