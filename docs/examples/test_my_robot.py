"""An example of a user's own CI test with the fjr-hil pytest plugin (docs/pytest-plugin.md).

Copy it into your test suite; the plugin comes with the package (no conftest.py needed).
"""

import pytest


def test_paper_controller_tolerates_one_percent_command_loss(fjr_run) -> None:
    run = fjr_run(
        "paper",
        transport="inprocess",
        duration_s=8.0,
        faults={"seed": 1, "rule": [{"stream": "command", "loss": 1.0}]},
        expect={"max_error_after_5s_rad": 0.05, "watchdog_trips_max": 0},
    )
    assert run.passed, run.message
    assert run.summary["frames"]["command"]["lost"] == run.summary["faults"]["command"]["injected"]["loss"]
    assert run.timeseries["t"][-1] == pytest.approx(7.999)


@pytest.mark.fjr_vcan
def test_the_same_on_vcan0(fjr_run) -> None:
    run = fjr_run("paper-vcan", duration_s=2.0, expect={"commands_lost_max": 0})
    assert run.passed, run.message
