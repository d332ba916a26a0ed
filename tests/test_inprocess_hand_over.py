"""``--transport inprocess`` hands values over quantized as the codec would, without frames; the
framed loop (every value encoded and decoded as on a bus) is the judge. Every record and every
account must be the same: plant.csv and controller.csv byte for byte (but the wall clock),
drive.json and controller.json field for field (but pids and timings), the exit codes and the
fault of a drive whose feedback leaves the encodable range."""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

import pytest
from bridge_util import paper

from bridge.hosts.inprocess_host import run_inprocess
from bridge.hosts.options import HostOptions
from bridge.scenario import Scenario, load_scenario

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
#: Fields that differ between any two runs (process, wall clock, where the time went).
VARYING = {"pid", "timing", "cycle_budget", "fmu_messages"}


def _run(scenario: Scenario, out: Path, frames: bool) -> dict[str, Any]:
    out.mkdir(parents=True)
    processes = run_inprocess(scenario, HostOptions(out, threading.Event(), None, False), frames=frames)
    return {
        "exit": {role: entry["exit_code"] for role, entry in processes.items()},
        "drive": json.loads((out / "drive.json").read_text()),
        "controller": json.loads((out / "controller.json").read_text()),
    }


def _csv_without_wall_clock(path: Path) -> list[list[str]]:
    rows = [line.split(",") for line in path.read_text().splitlines()]
    keep = [i for i, name in enumerate(rows[0]) if name != "wall_s"]
    return [[row[i] for i in keep] for row in rows]


def _assert_same_runs(scenario: Scenario, tmp_path: Path) -> dict[str, Any]:
    framed = _run(scenario, tmp_path / "frames", frames=True)
    handed = _run(scenario, tmp_path / "values", frames=False)
    assert handed["drive"]["timing"]["hand_over"].startswith("values")
    assert framed["drive"]["timing"]["hand_over"] == "frames"
    assert handed["exit"] == framed["exit"]
    for role in ("drive", "controller"):
        a = {k: v for k, v in framed[role].items() if k not in VARYING}
        b = {k: v for k, v in handed[role].items() if k not in VARYING}
        assert a == b, role
    for name in ("plant.csv", "controller.csv"):
        assert _csv_without_wall_clock(tmp_path / "frames" / name) == _csv_without_wall_clock(
            tmp_path / "values" / name
        ), name
    return handed


@pytest.mark.parametrize("layout", ["compact", "split", "fd"])
@pytest.mark.slow
def test_values_equal_frames_for_every_feedback_layout(layout: str, tmp_path: Path) -> None:
    handed = _assert_same_runs(paper(0.6, **{"drive.feedback_layout": layout}), tmp_path)
    assert handed["exit"] == {"drive_emulator": 0, "controller": 0}
    assert handed["drive"]["streams"]["command"]["received"] == 1200


def test_values_equal_frames_with_saturation_and_a_tight_status_divider(tmp_path: Path) -> None:
    scenario = paper(0.5, **{"drive.torque_limit_nm": 3.0, "drive.status_divider": 3})
    handed = _assert_same_runs(scenario, tmp_path)
    assert handed["controller"]["drive_state"]  # status frames reached the controller


def test_values_equal_frames_for_the_planar_arm(tmp_path: Path) -> None:
    scenario = load_scenario(SCENARIOS / "planar-arm.toml").with_overrides(**{"timing.duration_s": 0.4})
    _assert_same_runs(scenario, tmp_path)


def test_a_feedback_the_encoder_refuses_faults_the_same_way(tmp_path: Path) -> None:
    # A gear ratio so large that r * qm leaves the compact layout's range at the first cycle.
    scenario = paper(0.2, **{"drive.gear_ratio": [5000.0, 5000.0]})
    handed = _assert_same_runs(scenario, tmp_path)
    assert handed["exit"]["drive_emulator"] == 7  # the drive tripped: a drive fault, not a plant error
    assert "the feedback frame carries" in (handed["drive"]["fault"] or "")
