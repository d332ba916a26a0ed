"""Campaign files and their points (issue 22): validation is one line per error before anything runs;
grid / random / lhs / sobol point sets are reproducible by seed and follow the axes; every point is
a scenario with ``--set`` assignments whose rerun command gives the same scenario back.

Judges: itertools' product for the grid, numpy's generator and scipy.stats.qmc run here directly for
the samples (independently of the mapping), and the scenario model for every point.
"""

from __future__ import annotations

import shlex
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import qmc

from bridge.campaign.points import campaign_points, point_id, toml_value
from bridge.campaign.spec import CampaignError, load_campaign
from bridge.scenario import load_scenario, with_assignments


def _campaign(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "c.toml"
    path.write_text(text)
    return path


GRID = """
scenario = "paper"
repeat = 2
[set]
"timing.duration_s" = 0.5
[[axis]]
key = "drive.watchdog_ms"
values = [10, 20, 50]
[[axis]]
key = "plant.parameters.K[1]"
range = [8.0, 12.0]
steps = 2
[[axis]]
key = "controller.gains.k1"
values = [14.0, 16.0]
zip = "gains"
[[axis]]
key = "controller.gains.k2"
values = [19.0, 21.0]
zip = "gains"
"""


def test_a_grid_is_the_product_of_its_dimensions_with_repeats(tmp_path: Path) -> None:
    points = campaign_points(load_campaign(_campaign(tmp_path, GRID)))
    # 3 watchdogs x 2 stiffnesses x 2 zipped gain pairs, twice each
    assert len(points) == 3 * 2 * 2 * 2
    keys = ("drive.watchdog_ms", "plant.parameters.K[1]", "controller.gains.k1", "controller.gains.k2")
    combos = [tuple(p.values[key] for key in keys) for p in points[::2]]
    pairs = ((14.0, 19.0), (16.0, 21.0))
    expected = [(w, k, g1, g2) for w in (10, 20, 50) for k in (8.0, 12.0) for g1, g2 in pairs]
    assert combos == expected
    assert [p.repeat for p in points[:4]] == [0, 1, 0, 1]
    assert [p.seed for p in points[:2]] == [0, 1]
    first = points[0].scenario
    assert first.drive.watchdog_ms == 10.0 and first.timing.duration_s == 0.5
    assert first.plant.parameters["K[1]"] == 8.0 and "K[2]" not in first.plant.parameters
    assert first.transport.kind == "inprocess"  # a campaign's default
    assert len({p.point_id for p in points}) == len(points)


def test_every_point_reruns_by_hand_to_the_same_scenario(tmp_path: Path) -> None:
    for point in campaign_points(load_campaign(_campaign(tmp_path, GRID)))[:5]:
        words = shlex.split(point.rerun)
        assert words[:3] == ["fjr", "run", "paper"]
        sets = [words[i + 1] for i, word in enumerate(words) if word == "--set"]
        again = with_assignments(load_scenario("paper"), sets)
        assert point_id(again) == point.point_id
        assert again.model_dump() == point.scenario.model_dump()


@pytest.mark.parametrize("method", ["random", "lhs", "sobol"])
def test_samples_are_reproducible_by_seed_and_follow_the_axes(tmp_path: Path, method: str) -> None:
    text = f"""
scenario = "paper"
[set]
"timing.duration_s" = 0.5
[[axis]]
key = "drive.watchdog_ms"
range = [10.0, 1000.0]
scale = "log"
[[axis]]
key = "controller.gains.k1"
range = [10.0, 20.0]
[[axis]]
key = "controller.approximator"
values = ["bss", "fuzzy"]
[sample]
method = "{method}"
n = 16
seed = 7
"""
    points = campaign_points(load_campaign(_campaign(tmp_path, text)))
    again = campaign_points(load_campaign(_campaign(tmp_path, text)))
    assert [p.point_id for p in points] == [p.point_id for p in again]
    other = campaign_points(load_campaign(_campaign(tmp_path, text.replace("seed = 7", "seed = 8"))))
    assert [p.point_id for p in points] != [p.point_id for p in other]
    # The unit samples, drawn here by the libraries themselves:
    units = {
        "random": lambda: np.random.default_rng(7).random((16, 3)),
        "lhs": lambda: qmc.LatinHypercube(d=3, seed=7).random(16),
        "sobol": lambda: qmc.Sobol(d=3, scramble=True, seed=7).random(16),
    }[method]()
    for point, u in zip(points, units, strict=True):
        assert point.values["drive.watchdog_ms"] == pytest.approx(10.0 * 100.0 ** u[0], rel=1e-12)
        assert point.values["controller.gains.k1"] == pytest.approx(10.0 + 10.0 * u[1], rel=1e-12)
        assert point.values["controller.approximator"] == ("bss" if u[2] < 0.5 else "fuzzy")
        assert point.scenario.controller.gains.k1 == point.values["controller.gains.k1"]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('scenario = "paper"\n[[axis]]\nkey = "drive.watchdog_ms"\n', "exactly one of values or range"),
        ('scenario = "paper"\n[[axis]]\nkey = "drive.watchdog_ms"\nvalues = []\n', "at least one value"),
        ('scenario = "paper"\n[[axis]]\nkey = "x"\nrange = [2.0, 1.0]\n', "low < high"),
        ('scenario = "paper"\n[[axis]]\nkey = "x"\nrange = [0.0, 1.0]\nscale = "log"\n', "above 0"),
        ('scenario = "paper"\n[[axis]]\nkey = "x"\nrange = [1.0, 2.0]\n', "a range in a grid needs steps"),
        ('scenario = "paper"\n[sample]\nmethod = "lhs"\n', "needs sample.n"),
        ('scenario = "paper"\n[sample]\nmethod = "halton"\nn = 3\n', "sample.method"),
        ('scenario = "paper"\nrepeat = 0\n', "repeat"),
        ('scenario = "paper"\nworkers = 3\n', "workers"),
        (
            'scenario = "paper"\n[[axis]]\nkey = "a"\nvalues = [1]\nzip = "z"\n'
            '[[axis]]\nkey = "b"\nvalues = [1, 2]\nzip = "z"\n',
            "zip 'z': in a grid its axes need as many values each",
        ),
        ('scenario = "paper"\n[[axis]]\nkey = "drive.watchdg_ms"\nvalues = [1]\n', "nearest: drive.watchdog"),
        ('scenario = "paper"\n[[axis]]\nkey = "drive.watchdog_ms"\nvalues = [-1]\n', "point 1 (drive."),
        ('scenario = "paper"\n[set]\n"timing.mode" = "realtime"\n', "realtime' is refused in a campaign"),
        ('scenario = "no-such-scenario"\n', "scenario: "),
        ("scenario = \n", "not valid TOML"),
    ],
)
def test_a_bad_campaign_is_one_line(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(CampaignError) as raised:
        campaign_points(load_campaign(_campaign(tmp_path, text)))
    line = str(raised.value)
    assert "\n" not in line and message in line, line


@pytest.mark.parametrize(
    ("value", "text"),
    [(1, "1"), (0.1, "0.1"), (True, "true"), ("fuzzy", '"fuzzy"'), ([1, 2.5], "[1, 2.5]"),
     ({"stream": "command", "loss": 1.0}, '{"stream" = "command", "loss" = 1.0}')],
)  # fmt: skip
def test_toml_values_read_back_as_themselves(value: object, text: str) -> None:
    import tomllib

    assert toml_value(value) == text
    assert tomllib.loads(f"v = {text}")["v"] == value
