"""Scenario files: the shipped ones load; bad fields are rejected with file, field and expectation."""

from __future__ import annotations

from pathlib import Path

import pytest

from bridge.scenario import SCENARIO_DIR, ScenarioError, load_scenario, plant_parameters

SHIPPED = sorted(SCENARIO_DIR.glob("*.toml"))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_scenarios_validate(path: Path) -> None:
    scenario = load_scenario(path)
    assert scenario.n_joint == scenario.controller.n_joint
    plant_parameters(scenario)


def test_paper_scenario_is_the_paper_setup() -> None:
    scenario = load_scenario(SCENARIO_DIR / "paper.toml")
    assert scenario.plant.preset == "paper-normalised"
    assert scenario.transport.kind == "zenoh"
    assert scenario.drive.torque_limit_nm == 50.0
    params = plant_parameters(scenario)
    # D = I + m·lc² = 1, r·K = 1: the regime of paper-math §3.3.
    for i in (1, 2):
        assert params[f"I[{i}]"] + params[f"m[{i}]"] * params[f"lc[{i}]"] ** 2 == pytest.approx(1.0)
        assert params[f"r[{i}]"] * params[f"K[{i}]"] == pytest.approx(1.0)


def write(tmp_path: Path, text: str, name: str = "bad.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        (
            'name = "x"\n[drive]\ntorque_limit_nm = -5\n',
            "drive.torque_limit_nm: Input should be greater than 0",
        ),
        ('name = "x"\n[drive]\ntorque_limit = 5\n', "drive.torque_limit: unknown field"),
        ('name = "x"\n[timing]\nmode = "fast"\n', "timing.mode: Input should be 'lockstep' or 'realtime'"),
        ('name = "x"\n[timing]\nstep_s = 2.0\nduration_s = 1.0\n', "expected step_s <= duration_s"),
        ('name = "x"\n[drive]\nnode_ids = [1, 1]\n', "expected distinct node ids"),
        (
            'name = "x"\n[drive]\nnode_ids = [1]\n[controller]\nn_joint = 2\n',
            "expected controller.n_joint == len(drive.node_ids), found 2 != 1",
        ),
        ('name = "x"\n[controller]\napproximator = "rbf"\n', "controller.approximator"),
        ('name = "x"\n[controller.gains]\nk9 = 1.0\n', "controller.gains.k9: unknown field"),
        ('name = "x"\n[plant.variables]\ntorque = "tau"\n', "containing '{i}'"),
        ('name = "x"\n[plant]\npreset = "moon"\n', "unknown preset 'moon'"),
        ("name = \n", "not valid TOML"),
    ],
)
def test_bad_fields_name_file_field_and_expectation(tmp_path: Path, text: str, needle: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert "\n" not in message
    assert needle in message
    if "unknown preset" not in needle:
        assert message.startswith(str(path))


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="scenario file not found"):
        load_scenario(tmp_path / "nope.toml")


def test_overrides_are_validated(tmp_path: Path) -> None:
    scenario = load_scenario(SCENARIO_DIR / "paper.toml")
    assert scenario.with_overrides(**{"transport.kind": "virtual"}).transport.kind == "virtual"
    with pytest.raises(ScenarioError, match=r"timing\.mode"):
        scenario.with_overrides(**{"timing.mode": "sometimes"})


def _field_paths(model: type, prefix: str = "") -> list[str]:
    paths = []
    for name, field in model.model_fields.items():
        if field.exclude:
            continue
        sub = getattr(field.annotation, "model_fields", None)
        if sub is not None and name != "controller":
            paths += _field_paths(field.annotation, f"{prefix}{name}.")
        else:
            paths.append(prefix + name)
    return paths


def test_docs_describe_every_scenario_field() -> None:
    from bridge.scenario import Scenario

    text = (Path(__file__).resolve().parents[1] / "docs" / "scenarios.md").read_text()
    lines = text.splitlines()

    def described(path: str) -> bool:
        if f"`{path}`" in text:
            return True
        parent, _, leaf = path.rpartition(".")
        # Grouped rows: "| `plant.variables.q`, `qd`, `qm` | …"
        return any(f"`{parent}." in line and f"`{leaf}`" in line for line in lines)

    missing = [path for path in _field_paths(Scenario) if not described(path)]
    assert not missing, f"docs/scenarios.md does not describe: {missing}"
