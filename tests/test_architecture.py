"""The layering of docs/architecture.md is enforced by import-linter, and the enforcement can fail.

The contracts live in pyproject.toml. A copy of the packages with one upward import added must
break the layering contract (so a contract that checks nothing would fail this test).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def _lint(cwd: Path, pythonpath: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(pythonpath)}
    return subprocess.run(
        [str(LINT_IMPORTS), "--no-cache"],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )


def test_the_repository_keeps_every_contract() -> None:
    result = _lint(REPO, REPO)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "broken" not in result.stdout.replace("0 broken", "")


def test_an_upward_import_breaks_the_layering(tmp_path: Path) -> None:
    for package in ("bridge", "controller", "fmu_plant"):
        shutil.copytree(REPO / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(REPO / "pyproject.toml", tmp_path / "pyproject.toml")
    crc = tmp_path / "bridge" / "protocol" / "crc.py"
    crc.write_text(crc.read_text() + "\nfrom bridge.hosts import report  # noqa: E402,F401\n")
    result = _lint(tmp_path, tmp_path)
    assert result.returncode != 0
    assert "bridge.protocol.crc -> bridge.hosts.report" in result.stdout, result.stdout


def test_the_core_naming_a_profile_breaks_the_plug_in_contract(tmp_path: Path) -> None:
    """The core reaches a profile only through the registry (entry points): an import of one of the
    bundled profiles from a host breaks the contract, as one from a third-party package could not
    even be written."""
    for package in ("bridge", "controller", "fmu_plant"):
        shutil.copytree(REPO / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(REPO / "pyproject.toml", tmp_path / "pyproject.toml")
    wiring = tmp_path / "bridge" / "hosts" / "wiring.py"
    wiring.write_text(wiring.read_text() + "\nfrom bridge.profiles.odrive import keys  # noqa: E402,F401\n")
    result = _lint(tmp_path, tmp_path)
    assert result.returncode != 0
    assert "the core imports no drive profile" in result.stdout, result.stdout
    assert "bridge.hosts.wiring -> bridge.profiles.odrive.keys" in result.stdout, result.stdout
