"""``--set KEY=VALUE``: any scenario field by its dotted path, the value parsed as TOML, validated by
the same model as a file (issue 22: the one override path that campaigns use too).

The judge for every field type is the scenario file itself: setting a value with ``--set`` must give
the scenario that a file with that value gives (tomllib reads the file, the model validates both).
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest
from bridge_util import run_fjr

from bridge.scenario import SCENARIO_DIR, Scenario, ScenarioError, load_scenario, with_assignments

PAPER = SCENARIO_DIR / "paper.toml"


def _merged(base: dict, extra: dict) -> dict:
    out = dict(base)
    for key, value in extra.items():
        out[key] = _merged(out.get(key, {}), value) if isinstance(value, dict) else value
    return out


def _as_a_file_would_give(toml_text: str) -> Scenario:
    """The paper file's tables with ``toml_text``'s merged in, read by tomllib, through the model."""
    data = _merged(tomllib.loads(PAPER.read_text()), tomllib.loads(toml_text))
    return Scenario.model_validate(data)


@pytest.mark.parametrize(
    ("assignment", "as_toml"),
    [
        # float, given as an integer and as a float
        ("drive.watchdog_ms=50", "[drive]\nwatchdog_ms = 50\n"),
        ("drive.watchdog_ms=12.5", "[drive]\nwatchdog_ms = 12.5\n"),
        # int
        ("drive.status_divider=10", "[drive]\nstatus_divider = 10\n"),
        # bool
        ("outputs.plots=false", "[outputs]\nplots = false\n"),
        # a literal (a bare word is a string) and a quoted string
        ("controller.approximator=fuzzy", '[controller]\napproximator = "fuzzy"\n'),
        ('controller.approximator="fuzzy"', '[controller]\napproximator = "fuzzy"\n'),
        # a per-joint value: one number or a list
        ("controller.gains.k1=5", "[controller.gains]\nk1 = 5\n"),
        ("controller.gains.k1=[5, 6]", "[controller.gains]\nk1 = [5, 6]\n"),
        # an optional list
        ("drive.gear_ratio=[10.0, 12.0]", "[drive]\ngear_ratio = [10.0, 12.0]\n"),
        # a free table's entry: an FMU parameter, an array as its elements, an expectation
        ('plant.parameters."K[1]"=80.0', '[plant.parameters]\n"K[1]" = 80.0\n'),
        ("plant.parameters.K=[80.0, 90.0]", '[plant.parameters]\n"K[1]" = 80.0\n"K[2]" = 90.0\n'),
        ("expect.max_error_after_5s_rad=0.05", "[expect]\nmax_error_after_5s_rad = 0.05\n"),
        # a list of tables
        (
            'faults.rule=[{stream = "command", loss = 1.0}]',
            '[[faults.rule]]\nstream = "command"\nloss = 1.0\n',
        ),
    ],
)
def test_set_gives_the_scenario_a_file_with_that_value_gives(assignment: str, as_toml: str) -> None:
    paper = load_scenario(PAPER)
    via_set = with_assignments(paper, [assignment])
    assert via_set.model_dump() != paper.model_dump()
    assert via_set.model_dump() == _as_a_file_would_give(as_toml).model_dump()


@pytest.mark.parametrize(
    ("assignment", "message"),
    [
        ("drive.watchdg_ms=50", "--set: unknown key 'drive.watchdg_ms'; nearest: drive.watchdog_ms"),
        ("contrller.gains.k1=3", "--set: unknown key 'contrller.gains.k1'; nearest: controller"),
        ("controller.gains.k9=1", "--set: unknown key 'controller.gains.k9'; nearest: controller.gains.k"),
        ("drive.watchdog_ms.x=1", "--set: unknown key 'drive.watchdog_ms.x': drive.watchdog_ms is a value"),
        ("watchdog_ms", "--set: expected KEY=VALUE (e.g. drive.watchdog_ms=50), found 'watchdog_ms'"),
        ("timing.duration_s=[1", "--set timing.duration_s: '[1' is not a TOML value (quote a string)"),
        ('drive.watchdog_ms="soon"', "drive.watchdog_ms: Input should be a valid number (found 'soon')"),
        ("drive.watchdog_ms=-1", "drive.watchdog_ms: Input should be greater than 0"),
    ],
)
def test_a_bad_set_is_one_line_naming_the_key(assignment: str, message: str) -> None:
    with pytest.raises(ScenarioError) as raised:
        with_assignments(load_scenario(PAPER), [assignment])
    text = str(raised.value)
    assert "\n" not in text and message in text, text


def test_later_sets_win_and_named_options_come_after(tmp_path: Path) -> None:
    scenario = with_assignments(load_scenario(PAPER), ["drive.watchdog_ms=50", "drive.watchdog_ms=30"])
    assert scenario.drive.watchdog_ms == 30.0
    out = tmp_path / "run"
    result = run_fjr(
        "run", "paper", "--transport", "inprocess", "--set", "timing.duration_s=5", "--duration", "0.2",
        "--set", "controller.gains.k1=16", "--out", str(out), "--no-progress",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    resolved = json.loads((out / "scenario.json").read_text())
    assert resolved["timing"]["duration_s"] == 0.2  # --duration after --set
    assert resolved["controller"]["gains"]["k1"] == 16.0
    # A bad --set on the command line: one line, exit 2, nothing run.
    bad = run_fjr("run", "paper", "--set", "drive.watchdg_ms=5", "--out", str(tmp_path / "bad"))
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines() == [
        "fjr run: error: --set: unknown key 'drive.watchdg_ms'; nearest: drive.watchdog_ms, "
        "drive.node_ids, drive.status_divider"
    ]


@pytest.mark.parametrize(
    ("assignments", "as_toml"),
    [
        # an element of a list of tables, counted from 1 (as the results table's per-joint columns)
        (
            ['faults.rule=[{stream = "command", loss = 1.0}]', "faults.rule.1.loss=7.5"],
            '[[faults.rule]]\nstream = "command"\nloss = 7.5\n',
        ),
        # one past the end appends an element
        (
            [
                'faults.rule=[{stream = "command", loss = 1.0}]',
                'faults.rule.2.stream="feedback"',
                "faults.rule.2.delay_ms=2",
            ],
            '[[faults.rule]]\nstream = "command"\nloss = 1.0\n'
            '[[faults.rule]]\nstream = "feedback"\ndelay_ms = 2\n',
        ),
    ],
)
def test_set_reaches_into_a_list_by_element_number(assignments: list[str], as_toml: str) -> None:
    via_set = with_assignments(load_scenario(PAPER), assignments)
    assert via_set.model_dump() == _as_a_file_would_give(as_toml).model_dump()


@pytest.mark.parametrize(
    ("assignment", "message"),
    [
        ("faults.rule.x.loss=1", "faults.rule is a list; expected an element number (1, 2, …), found 'x'"),
        ("faults.rule.0.loss=1", "found '0'"),
        ("faults.rule.1.lossy=1", "nearest: faults.rule.1.loss"),
        ("faults.rule.3.loss=1", "element 3 of a list of 0"),
    ],
)
def test_a_bad_element_number_is_one_line(assignment: str, message: str) -> None:
    with pytest.raises(ScenarioError) as error:
        with_assignments(load_scenario(PAPER), [assignment])
    assert message in str(error.value) and "\n" not in str(error.value)
