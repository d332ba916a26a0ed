"""``fjr run --transport inprocess``: the same run folder as a two-process run, the same lockstep
result bit for bit (checked against a real two-process Zenoh run and the reference loop), the same
exit codes, and signals that end it with every file written."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from bridge_util import FJR, STATE_COLUMNS, assert_equals_in_process, paper, plant_columns, run_fjr

from bridge.hosts.report import EXIT_CONFIG, EXIT_CONTROLLER, EXIT_INTERRUPTED, EXIT_TERMINATED
from bridge.run import run_scenario
from controller import Controller


@pytest.mark.slow
def test_inprocess_equals_the_two_process_zenoh_lockstep_run_bit_for_bit(tmp_path: Path) -> None:
    two = run_scenario(paper(1.0), tmp_path / "zenoh", show_progress=False)
    one = run_scenario(paper(1.0, **{"transport.kind": "inprocess"}), tmp_path / "one", show_progress=False)
    assert two.exit_code == one.exit_code == 0, (two.message, one.message)
    a, b = plant_columns(tmp_path / "zenoh" / "plant.csv"), plant_columns(tmp_path / "one" / "plant.csv")
    for name in (*STATE_COLUMNS, "tau_cmd[1]", "tau_cmd[2]"):
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert_equals_in_process(tmp_path / "one", paper(1.0))
    files = ("summary.json", "drive.json", "controller.json", "plant.csv", "controller.csv", "timeseries.csv")
    for name in files:
        assert (tmp_path / "one" / name).stat().st_size > 0, name
    summary = one.summary
    assert summary["transport"] == "inprocess"
    assert summary["frames"]["command"]["sent"] == summary["frames"]["command"]["received"] == 2000
    assert summary["tracking"] == two.summary["tracking"]
    assert summary["real_time_factor"] > 0


def test_realtime_inprocess_is_refused_at_load_with_exit_2(tmp_path: Path) -> None:
    result = run_fjr("run", "paper", "--transport", "inprocess", "--mode", "realtime", "--out", str(tmp_path))
    assert result.returncode == EXIT_CONFIG, result.stderr
    assert "timing.mode = 'lockstep' with transport 'inprocess'" in result.stderr.strip().splitlines()[-1]


@pytest.mark.slow
def test_a_controller_failure_is_exit_5_with_the_files_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    step = Controller.step_values

    def failing(self, t, measurement, dt):  # type: ignore[no-untyped-def]
        if t >= 0.2:
            raise FloatingPointError("injected by the test at t=0.2")
        return step(self, t, measurement, dt)

    monkeypatch.setattr(Controller, "step_values", failing)
    outcome = run_scenario(paper(1.0, **{"transport.kind": "inprocess"}), tmp_path, show_progress=False)
    assert outcome.exit_code == EXIT_CONTROLLER, outcome.message
    assert "injected by the test" in outcome.message
    assert outcome.summary["cycles_completed"] == 200
    assert len(plant_columns(tmp_path / "plant.csv")["k"]) == 200


@pytest.mark.parametrize(
    ("signum", "code"), [(signal.SIGINT, EXIT_INTERRUPTED), (signal.SIGTERM, EXIT_TERMINATED)]
)
@pytest.mark.slow
def test_a_signal_ends_the_run_with_its_code_and_every_file_written(
    signum: int, code: int, tmp_path: Path
) -> None:
    process = subprocess.Popen(
        [*FJR, "run", "paper", "--transport", "inprocess", "--duration", "3600", "--out", str(tmp_path),
         "--no-progress"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 60
    while not (tmp_path / "plant.csv").exists() or (tmp_path / "plant.csv").stat().st_size < 10_000:
        assert time.monotonic() < deadline and process.poll() is None, process.communicate()
        time.sleep(0.1)
    process.send_signal(signum)
    _stdout, stderr = process.communicate(timeout=60)
    assert process.returncode == code, stderr
    assert "Traceback" not in stderr, stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert 0 < summary["cycles_completed"] < summary["cycles_planned"]
    assert len(plant_columns(tmp_path / "plant.csv")["k"]) == summary["cycles_completed"]
