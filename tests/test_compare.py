"""`fjr compare` (bridge.compare) on short runs of the real FMU: metrics.json shape and values
against an independent recomputation from the CSVs it writes, figures, divergence handling, errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from bridge import cli
from bridge.compare import FORMAT, compare, nominal_input_gains
from bridge.results.records import read_csv
from bridge.scenario import SCENARIO_DIR, ScenarioError, load_scenario

DURATION_S = 6.0  # the 5 s–T window must exist
PER_JOINT = ("rms_error_rad", "max_error_after_5s_rad", "max_abs_torque_after_1s_nm")
SCALARS = ("saturated_fraction", "adaptive_parameter_count", "step_us_median")


@pytest.fixture(scope="module")
def paper_compare(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("compare-paper")
    document = compare(SCENARIO_DIR / "paper.toml", out, duration_s=DURATION_S)
    return out, document


def _column_block(header: list[str], data: np.ndarray, prefix: str) -> np.ndarray:
    return data[:, [i for i, name in enumerate(header) if name.startswith(prefix + "[")]]


@pytest.mark.slow
def test_metrics_json_shape(paper_compare: tuple[Path, dict]) -> None:
    out, _ = paper_compare
    document = json.loads((out / "metrics.json").read_text())
    assert document["format"] == FORMAT
    assert document["scenario"] == "paper"
    assert document["duration_s"] == DURATION_S
    assert document["quantize"] is False
    for name in ("bss", "fuzzy"):
        entry = document[name]
        for key in PER_JOINT:
            assert isinstance(entry[key], list) and len(entry[key]) == 2, key
            assert all(isinstance(v, float) and math.isfinite(v) for v in entry[key]), key
        for key in SCALARS:
            assert isinstance(entry[key], int | float) and not isinstance(entry[key], bool), key
        assert entry["diverged"] is False and entry["divergence_time_s"] is None
    # Counts: 2 approximators × 2 joints × (n_deg + p_shift + 1 = 8) and × 7·7 = 49 (docs/controller.md).
    assert document["bss"]["adaptive_parameter_count"] == 2 * 2 * 8
    assert document["fuzzy"]["adaptive_parameter_count"] == 2 * 2 * 49


@pytest.mark.parametrize("name", ["bss", "fuzzy"])
def test_metrics_agree_with_the_written_timeseries(paper_compare: tuple[Path, dict], name: str) -> None:
    out, _ = paper_compare
    entry = json.loads((out / "metrics.json").read_text())[name]
    drive_header, drive = read_csv(out / f"drive_{name}.csv")
    t = drive[:, drive_header.index("t")]
    q = _column_block(drive_header, drive, "q")
    tau = _column_block(drive_header, drive, "tau_cmd")
    saturated = _column_block(drive_header, drive, "saturated")
    assert len(t) == round(DURATION_S / 1e-3)
    # Independent reference: the paper's q_d, written out here.
    q_d = np.column_stack(
        [0.8 * np.sin(0.8 * t) + 0.3 * np.cos(0.4 * t), 0.6 * np.cos(0.6 * t) + 0.2 * np.sin(0.3 * t)]
    )
    error = q - q_d
    late = t >= 5.0
    np.testing.assert_allclose(entry["rms_error_rad"], np.sqrt(np.mean(error[late] ** 2, axis=0)), rtol=1e-9)
    np.testing.assert_allclose(entry["max_error_after_5s_rad"], np.abs(error[late]).max(axis=0), rtol=1e-9)
    np.testing.assert_allclose(
        entry["rms_error_0_5s_rad"], np.sqrt(np.mean(error[~late] ** 2, axis=0)), rtol=1e-9
    )
    np.testing.assert_allclose(
        entry["max_abs_torque_after_1s_nm"], np.abs(tau[t >= 1.0]).max(axis=0), rtol=1e-12
    )
    assert entry["saturated_fraction"] == pytest.approx(np.mean(saturated.max(axis=1) > 0.5), abs=1e-12)
    # Θ̂ arrays and their recorded norms.
    arrays = np.load(out / f"theta_{name}.npz")
    weights = 8 if name == "bss" else 49
    assert arrays["theta1"].shape == (len(t), 2, weights)
    ctrl_header, ctrl = read_csv(out / f"controller_{name}.csv")
    np.testing.assert_allclose(
        _column_block(ctrl_header, ctrl, "theta2_norm"), np.linalg.norm(arrays["theta2"], axis=2), rtol=1e-9
    )
    np.testing.assert_allclose(entry["theta2_norm_max"], np.linalg.norm(arrays["theta2"], axis=2).max(axis=0))
    assert entry["step_us_median"] > 0


@pytest.mark.slow
def test_markdown_table_and_figures(paper_compare: tuple[Path, dict]) -> None:
    out, document = paper_compare
    table = (out / "metrics.md").read_text()
    assert "| metric | bss | fuzzy |" in table
    assert "| adaptive parameters | 32 | 196 |" in table
    expected = [f"{kind}_{name}.png" for kind in ("tracking", "torque", "theta") for name in ("bss", "fuzzy")]
    for png in [*expected, "error_compare.png"]:
        path = out / png
        assert str(path) in document["files"]
        image = imread(path)
        assert image.shape[0] > 200 and image.shape[1] > 400, png
        # Not a blank canvas: a real plot has many distinct colours.
        assert len(np.unique(image.reshape(-1, image.shape[2]), axis=0)) > 50, png


@pytest.mark.slow
def test_diverging_run_is_reported_not_raised(tmp_path: Path) -> None:
    """The stiff planar arm with the nominal scaling diverges within ≈1 s (docs/reproduction.md)."""
    document = compare(
        SCENARIO_DIR / "planar-arm-nominal.toml", tmp_path, duration_s=1.5, approximators=["bss"]
    )
    entry = document["bss"]
    assert entry["diverged"] is True
    assert 0.0 < entry["divergence_time_s"] < 1.5
    assert entry["divergence_reason"]
    assert entry["acceptance"]["passed"] is False
    # Figures and series up to the divergence: every completed step, all finite.
    header, drive = read_csv(tmp_path / "drive_bss.csv")
    assert len(drive) == round(entry["divergence_time_s"] / 1e-3)
    assert np.all(np.isfinite(_column_block(header, drive, "q")))
    assert (tmp_path / "tracking_bss.png").stat().st_size > 10_000
    written = json.loads((tmp_path / "metrics.json").read_text())
    assert written["bss"]["diverged"] is True


def test_nominal_gains_match_an_independent_inertia_matrix() -> None:
    scenario = load_scenario(SCENARIO_DIR / "paper-planar-scaled.toml")
    gain, inertia = nominal_input_gains(scenario, q2_rad=0.0)
    # Preset paper-planar: m = 2, 1; l1 = 1; lc = 0.5; I = 0.1667, 0.0833; r·K = 3, 1.
    d22 = 0.0833 + 1.0 * 0.25
    d12 = 0.0833 + 1.0 * (0.25 + 0.5)
    d11 = 0.1667 + 0.0833 + 2.0 * 0.25 + 1.0 * (1.0 + 0.25 + 1.0)
    expected = np.linalg.inv([[d11, d12], [d12, d22]]) @ np.diag([3.0, 1.0])
    np.testing.assert_allclose(gain, expected, rtol=1e-12)
    assert inertia == [0.1, 0.1]
    # The scenario file carries these numbers (rounded to 6 decimals).
    np.testing.assert_allclose(scenario.controller.nominal_link_input_gain, expected, atol=1e-6)


def test_cli_bad_scenario_path(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = cli.main(["compare", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "out")])
    assert code == 2
    err = capsys.readouterr().err
    assert "missing.toml" in err and "not found" in err
    assert not (tmp_path / "out").exists()


def test_cli_bad_duration(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = cli.main(
        ["compare", str(SCENARIO_DIR / "paper.toml"), "--duration", "-1", "--out", str(tmp_path / "o")]
    )
    assert code == 2
    assert "--duration: expected a positive number of seconds, found -1.0" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_bad_scenario_path_raises_typed_error(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="scenario file not found"):
        compare(tmp_path / "missing.toml", tmp_path / "out")


@pytest.mark.slow
def test_cli_writes_metrics(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = cli.main(
        ["compare", str(SCENARIO_DIR / "paper.toml"), "--duration", "0.5", "--out", str(tmp_path)]
    )
    assert code == 0
    printed = capsys.readouterr().out
    assert str(tmp_path / "metrics.json") in printed
    document = json.loads((tmp_path / "metrics.json").read_text())
    # 0.5 s: no 5 s–T window; the format writes null for metrics of an empty window.
    assert document["bss"]["rms_error_rad"] == [None, None]
    assert document["bss"]["max_abs_torque_after_1s_nm"] == [None, None]
