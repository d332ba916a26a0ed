"""The installed package stands on its own (issue 8, defect 3): a wheel built from this tree and
installed into a fresh venv outside the repository runs a bundled scenario and ``fjr compare``.

The fresh venv gets the project's dependencies from this environment's site-packages through a
``.pth`` line (no download); the project itself comes only from the wheel, which the test checks.
"""

from __future__ import annotations

import json
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def _run(command: list[str], cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=timeout, check=False)
    assert result.returncode == 0, f"{command}: {result.stdout[-2000:]}\n{result.stderr[-4000:]}"
    return result


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """bin/ of a fresh venv holding the wheel of this tree and nothing of the repository."""
    root = tmp_path_factory.mktemp("wheel")
    dist = root / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(REPO)], cwd=root)
    wheel = next(dist.glob("fjr_hil-*.whl"))
    venv = root / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=root)
    python = venv / "bin" / "python"
    _run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps", str(wheel)],
        cwd=root,
    )
    site = Path(
        _run(
            [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=root
        ).stdout.strip()
    )
    (site / "zz_fjr_test_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return venv / "bin"


def test_the_wheel_is_what_runs(installed: Path, tmp_path: Path) -> None:
    where = _run(
        [
            str(installed / "python"),
            "-c",
            "import bridge, fmu_plant; print(bridge.__file__); print(fmu_plant.__file__)",
        ],
        cwd=tmp_path,
    ).stdout.split()
    for path in where:
        assert str(installed.parent) in path and str(REPO) not in path, where


def test_bundled_scenario_runs_from_the_wheel(installed: Path, tmp_path: Path) -> None:
    _run(
        [str(installed / "fjr"), "run", "paper", "--duration", "0.5", "--out", "run", "--no-progress"],
        tmp_path,
    )
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["cycles_completed"] == 500
    assert summary["scenario_file"].startswith(str(installed.parent))


def test_compare_runs_from_the_wheel(installed: Path, tmp_path: Path) -> None:
    _run([str(installed / "fjr"), "compare", "paper", "--duration", "0.5", "--out", "cmp"], tmp_path)
    metrics = json.loads((tmp_path / "cmp" / "metrics.json").read_text())
    assert metrics["bss"]["steps"] == 500 and metrics["fuzzy"]["steps"] == 500
