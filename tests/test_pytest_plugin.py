"""The pytest plugin (issue 12), used as a user would: from a test file in a temporary project,
run by pytest's own ``pytester`` (a fresh pytest session that finds the plugin by its entry point)."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest_plugins = ["pytester"]
EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "examples" / "test_my_robot.py"


@pytest.mark.slow
def test_the_documented_example_runs_as_a_users_test(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_my_robot=EXAMPLE.read_text())
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider", "-rs")
    # The vcan0 test is skipped by its marker here (no CAN in this kernel); the other passes.
    vcan = Path("/sys/class/net/vcan0").exists()
    result.assert_outcomes(passed=2 if vcan else 1, skipped=0 if vcan else 1)
    if not vcan:
        result.stdout.fnmatch_lines(["*fjr_vcan: vcan0 not present*"])


@pytest.mark.slow
def test_a_failing_expectation_fails_the_users_test(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(
        test_strict="""
def test_too_strict(fjr_run):
    run = fjr_run("paper", transport="inprocess", duration_s=6.0, expect={"rms_error_rad": 1e-6})
    assert run.exit_code == 9
    assert run.summary["expectations"][0]["passed"] is False
    assert not run.passed
"""
    )
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider")
    result.assert_outcomes(passed=1)
