"""A run's verdict is true: a failure is never recorded as success, and every path prints one line
with the exit code it records (issue 8, defects 1 and 4).

The transport failure is real: the python-can ``virtual`` bus under the drive host is shut down
mid-run (as when a USB adapter is pulled), so the backend's own send raises.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
from bridge_util import paper, run_fjr

from bridge import cli, run
from bridge.hosts.report import EXIT_CONFIG, EXIT_INTERNAL, EXIT_INTERRUPTED, EXIT_PEER_LOST, EXIT_TRANSPORT
from bridge.hosts.wiring import ROLE_DRIVE, open_for_role
from bridge.scenario import SCENARIO_DIR


def _failing_drive_bus(monkeypatch: pytest.MonkeyPatch, after_frames: int) -> None:
    """The drive's bus goes away once the drive has sent ``after_frames`` frames."""

    def open_and_arm(scenario, role, **extra):
        transport = open_for_role(scenario, role, **extra)
        if role == ROLE_DRIVE:

            def pull_the_plug() -> None:
                deadline = time.monotonic() + 60
                while transport.counters.sent < after_frames and time.monotonic() < deadline:
                    time.sleep(0.001)
                transport.bus.shutdown()

            threading.Thread(target=pull_the_plug, daemon=True).start()
        return transport

    monkeypatch.setattr(run, "open_for_role", open_and_arm)


@pytest.mark.slow
def test_a_transport_failure_mid_run_is_not_success(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _failing_drive_bus(monkeypatch, after_frames=600)
    scenario = paper(2.0, **{"transport.kind": "virtual"})
    outcome = run.run_scenario(scenario, tmp_path, show_progress=False)
    assert outcome.exit_code == EXIT_TRANSPORT, outcome.message
    assert "transport failed" in outcome.message
    summary = json.loads((tmp_path / "summary.json").read_text())
    drive = summary["processes"]["drive_emulator"]
    assert drive["exit_code"] == EXIT_TRANSPORT
    assert drive["reason"].startswith("transport failed at cycle ")
    assert 0 < summary["cycles_completed"] < summary["cycles_planned"]
    # The run's files are flushed up to the failure.
    assert json.loads((tmp_path / "drive.json").read_text())["exit_code"] == EXIT_TRANSPORT
    assert (tmp_path / "plant.csv").stat().st_size > 0


@pytest.mark.parametrize(
    ("processes", "code", "words"),
    [
        ({"drive_emulator": {"exit_code": 0}, "controller": {"exit_code": 0}}, 0, "completed"),
        # A host that ended without an exit code (a crashed thread) is a failure, not a success.
        (
            {
                "drive_emulator": {"exit_code": None, "reason": "no report written"},
                "controller": {"exit_code": 0},
            },
            EXIT_INTERNAL,
            "without an exit code",
        ),
        # The one that failed first is the cause; the one the orchestrator stopped (130) is not.
        (
            {
                "drive_emulator": {"exit_code": EXIT_INTERRUPTED, "reason": "interrupted"},
                "controller": {"exit_code": EXIT_CONFIG, "reason": "bad gains"},
            },
            EXIT_CONFIG,
            "controller exited with 2",
        ),
        (
            {
                "drive_emulator": {"exit_code": EXIT_PEER_LOST, "reason": "controller lost"},
                "controller": {"exit_code": -15, "reason": "no report written"},
            },
            EXIT_PEER_LOST,
            "drive emulator",
        ),
        (
            {"drive_emulator": {"exit_code": 0}, "controller": {"exit_code": -9}},
            EXIT_INTERNAL,
            "killed by signal 9 (SIGKILL)",
        ),
        # A host that lost its peer is not the cause when the peer failed on its own, even when it
        # ended first (the drive's session closes before the drive has written its files).
        (
            {
                "drive_emulator": {"exit_code": 4, "reason": "injected plant failure"},
                "controller": {"exit_code": EXIT_PEER_LOST, "reason": "drive vanished"},
                "failure_order": ["controller", "drive_emulator"],
            },
            4,
            "drive emulator exited with 4 (plant error): injected plant failure; then controller exited"
            " with 3",
        ),
        # A host fjr run signalled after its peer was lost, which still ended with an error of its
        # own (it was failing, writing its files), is the cause; one that ended 143 is not.
        (
            {
                "drive_emulator": {"exit_code": EXIT_PEER_LOST, "reason": "controller lost"},
                "controller": {
                    "exit_code": 5,
                    "reason": "injected controller failure",
                    "stopped_by_run": "SIGTERM (the drive emulator had failed)",
                },
                "failure_order": ["drive_emulator", "controller"],
            },
            5,
            "controller exited with 5 (controller error): injected controller failure; then drive",
        ),
        (
            {
                "drive_emulator": {"exit_code": EXIT_PEER_LOST, "reason": "controller lost"},
                "controller": {"exit_code": 143, "reason": "terminated", "stopped_by_run": "SIGTERM (x)"},
                "failure_order": ["drive_emulator", "controller"],
            },
            EXIT_PEER_LOST,
            "drive emulator exited with 3 (peer lost): controller lost; the controller was then stopped",
        ),
    ],
)
def test_verdict_from_recorded_codes(processes: dict, code: int, words: str) -> None:
    verdict_code, line = run.verdict(processes)
    assert verdict_code == code
    assert words in line


def test_an_internal_error_keeps_its_traceback_and_code(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # Stand-in for a bug (a bare ValueError from deep inside): it must not pass for bad input.
    def buggy_compare(*_args: object, **_kwargs: object) -> dict:
        raise ValueError("index out of step")

    monkeypatch.setattr("bridge.compare.compare", buggy_compare)
    with pytest.raises(ValueError, match="index out of step"):
        cli.main(["compare", str(SCENARIO_DIR / "paper.toml"), "--out", str(tmp_path)])


def test_a_validation_error_is_one_line_and_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[drive]\ntorque_limit_nm = -1\n')
    result = run_fjr("run", str(bad), "--out", str(tmp_path / "r"), timeout=120)
    assert result.returncode == EXIT_CONFIG
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "drive.torque_limit_nm" in lines[0], result.stderr


@pytest.mark.slow
def test_a_drive_load_error_prints_one_true_line(tmp_path: Path) -> None:
    scenario = tmp_path / "unknown-parameter.toml"
    scenario.write_text((SCENARIO_DIR / "paper.toml").read_text() + "\n[plant.parameters]\nstiffness = 3.0\n")
    out = tmp_path / "run"
    result = run_fjr(
        "run", str(scenario), "--out", str(out), "--duration", "0.5", "--no-progress", timeout=180
    )
    assert result.returncode == EXIT_CONFIG, result.stderr
    # No figures of a run that never ran; stdout is just the summary's path.
    assert result.stdout.strip().splitlines() == [str(out / "summary.json")]
    lines = [line for line in result.stderr.strip().splitlines() if line]
    assert len(lines) == 1, result.stderr
    # Caught by the plant check before any process started (bridge.cycle.plant_check).
    assert lines[0].startswith("fjr run: plant check: FJRPlant.fmu: plant.parameters names no variable")
    assert "stiffness" in lines[0] and lines[0].endswith("(exit 2)")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["exit_code"] == EXIT_CONFIG and summary["plant_check"]["ok"] is False
    assert summary["cycles_completed"] == 0


def test_an_interrupted_run_with_a_killed_host_says_so() -> None:
    code, line = run.verdict(
        {
            "drive_emulator": {"exit_code": -9, "reason": "no report written"},
            "controller": {"exit_code": 130, "reason": "interrupted (SIGINT)"},
            "interrupted": "SIGINT",
        }
    )
    assert code == EXIT_INTERRUPTED
    assert "drive emulator (SIGKILL) did not stop" in line and "files may be incomplete" in line
    code, line = run.verdict(
        {"drive_emulator": {"exit_code": 143}, "controller": {"exit_code": 143}, "interrupted": "SIGTERM"}
    )
    assert (code, line) == (143, "terminated (SIGTERM); files flushed")
