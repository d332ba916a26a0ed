"""Verdicts for CI (issue 12): ``[expect]`` bounds, exit code 9, JUnit XML parsed back by junitparser."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from bridge_util import run_fjr
from junitparser import Failure, JUnitXml

from bridge.expectations import CHECKS, Outcome, evaluate, expectations_markdown, junit_xml
from bridge.run import run_scenario
from bridge.scenario import SCENARIO_DIR, ScenarioError, load_scenario

ROOT = Path(__file__).resolve().parents[1]
SUMMARY = {
    "tracking": {"max_error_after_5s_rad": [0.02, 0.04], "rms_error_rad": [math.nan, 0.01]},
    "frames": {"command": {"lost": 2, "late": 1, "corrupted": 0}, "feedback": {"lost": 3, "corrupted": 4}},
    "deadline_misses": 0,
    "latency_us": {"p99": 420.0},
    "watchdog_trips": 1,
    "real_time_factor": 3.2,
    "commands_missing_longest_cycles": 5,
    "run_exit_code": 7,
    "watchdog_trip_after_event_ms": 20.0,
}


@pytest.mark.parametrize(
    ("key", "bound", "passed"),
    [
        ("max_error_after_5s_rad", 0.05, True),
        ("max_error_after_5s_rad", 0.03, False),  # joint 2 is above it
        ("rms_error_rad", 1.0, False),  # NaN (a run too short to have it) never passes
        ("frames_lost_max", 5, True),
        ("frames_lost_max", 4, False),
        ("commands_lost_max", 2, True),
        ("feedback_lost_max", 2, False),
        ("frames_corrupted_max", 3, False),
        ("late_commands_max", 1, True),
        ("deadline_misses_max", 0, True),
        ("latency_p99_us_max", 400, False),
        ("watchdog_trips_max", 0, False),
        ("watchdog_trips_min", 1, True),
        ("watchdog_trip_after_event_ms_max", 20, True),  # "must trip within 20 ms of the stall"
        ("watchdog_trip_after_event_ms_max", 19, False),
        ("real_time_factor_min", 4, False),
        ("consecutive_commands_missing_max", 5, True),
        ("exit_code", 7, True),
        ("exit_code", 0, False),
        ("saturated_fraction_max", 1.0, False),  # not in this summary: a missing figure fails
    ],
)
def test_each_expectation_against_a_hand_written_summary(key: str, bound: float, passed: bool) -> None:
    (outcome,) = evaluate({key: bound}, SUMMARY)
    assert outcome.passed is passed, outcome


def test_docs_list_every_expectation_as_the_code_has_it() -> None:
    assert expectations_markdown() in (ROOT / "docs" / "expectations.md").read_text()
    assert len(CHECKS) == len({check.key for check in CHECKS})


def test_junit_parsed_back_by_junitparser(tmp_path: Path) -> None:
    outcomes = evaluate({"deadline_misses_max": 0, "latency_p99_us_max": 400, "exit_code": 7}, SUMMARY)
    path = tmp_path / "junit.xml"
    path.write_bytes(junit_xml("paper", outcomes, 1.5))
    xml = JUnitXml.fromfile(str(path))
    (suite,) = list(xml)
    assert (suite.name, suite.tests, suite.failures) == ("paper", 3, 1)
    cases = {case.name: case for case in suite}
    assert set(cases) == {"deadline_misses_max", "latency_p99_us_max", "exit_code"}
    assert cases["deadline_misses_max"].is_passed and cases["exit_code"].is_passed
    (failure,) = cases["latency_p99_us_max"].result
    assert isinstance(failure, Failure) and "420 <= 400" in failure.message


def test_an_unknown_expectation_is_a_one_line_scenario_error() -> None:
    with pytest.raises(ScenarioError, match="expect: unknown expectation 'rms_eror'"):
        load_scenario(SCENARIO_DIR / "paper.toml").with_overrides(expect={"rms_eror": 1.0})


def _paper_inprocess(**overrides: object):
    base = load_scenario(SCENARIO_DIR / "paper.toml")
    return base.with_overrides(
        **{"transport.kind": "inprocess", "timing.duration_s": 6.0, "outputs.plots": False, **overrides}
    )


@pytest.mark.slow
def test_fjr_run_passes_fails_and_writes_junit(tmp_path: Path) -> None:
    scenario = tmp_path / "s.toml"
    scenario.write_text(
        (SCENARIO_DIR / "paper.toml").read_text()
        + "\n[expect]\nmax_error_after_5s_rad = 0.05\ndeadline_misses_max = 0\n"
    )
    common = ("run", str(scenario), "--transport", "inprocess", "--duration", "6", "--no-progress")
    passing = run_fjr(*common, "--out", str(tmp_path / "a"), "--junit", str(tmp_path / "a.xml"))
    assert passing.returncode == 0, passing.stderr
    assert "expect max_error_after_5s_rad: [" in passing.stdout and "<= 0.05  pass" in passing.stdout
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert [e["passed"] for e in summary["expectations"]] == [True, True]
    assert JUnitXml.fromfile(str(tmp_path / "a.xml")).failures == 0
    failing = run_fjr(*common, "--out", str(tmp_path / "b"), "--expect", "rms_error_rad=0.001",
                      "--junit", str(tmp_path / "b.xml"))  # fmt: skip
    assert failing.returncode == 9, failing.stderr
    assert "1 of 3 expectations failed: rms_error_rad" in failing.stderr.strip().splitlines()[-1]
    xml = JUnitXml.fromfile(str(tmp_path / "b.xml"))
    assert (xml.tests, xml.failures) == (3, 1)
    assert failing.stdout.strip().splitlines()[-1] == str(tmp_path / "b" / "summary.json")


def test_an_expected_failure_passes_and_an_unexpected_one_keeps_its_code(tmp_path: Path) -> None:
    # A gear ratio so large that r * qm leaves the wire's range: the drive trips, exit 7.
    broken = {"drive.gear_ratio": [5000.0, 5000.0], "timing.duration_s": 0.2}
    expected = run_scenario(_paper_inprocess(**broken, expect={"exit_code": 7}), tmp_path / "a", False)
    assert expected.exit_code == 0 and "completed as expected: exit 7" in expected.message
    unexpected = run_scenario(
        _paper_inprocess(**broken, expect={"watchdog_trips_max": 0}), tmp_path / "b", False
    )
    assert unexpected.exit_code == 7
    summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert summary["run_exit_code"] == 7 and summary["expectations"][0]["passed"] is True


def test_outcome_line_is_value_relation_bound_verdict() -> None:
    line = Outcome("latency_p99_us_max", 420.0, 400.0, "<=", False).line()
    assert line == "expect latency_p99_us_max: 420 <= 400  FAIL"
