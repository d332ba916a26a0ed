"""A drive profile from another package: docs/profile-example/ (the smallest complete profile of
docs/profiles.md) built and installed from a temporary folder into a fresh venv, then the paper
scenario run with it through ``fjr run`` — over Zenoh, so both host processes find it by its entry
point — and no file of this repository changed.

The fresh venv reaches fjr-hil and its dependencies through the test's own environment (a ``.pth``
that adds its site-packages), so nothing is downloaded; the plug-in itself is built by pip from its
own pyproject.toml and lives only in the fresh venv.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _git_status() -> str:
    return subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=all"],
        cwd=REPO, capture_output=True, text=True, check=True, timeout=60,
    ).stdout  # fmt: skip


def test_a_profile_installed_from_another_package_runs_the_paper_scenario(tmp_path: Path) -> None:
    before = _git_status()
    package = tmp_path / "fjr-profile-example"
    shutil.copytree(REPO / "docs" / "profile-example", package, ignore=shutil.ignore_patterns("__pycache__"))
    fresh = tmp_path / "venv"
    venv.EnvBuilder(with_pip=False).create(fresh)
    fresh_python = fresh / "bin" / "python"
    fresh_site = Path(
        subprocess.run(
            [str(fresh_python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            capture_output=True, text=True, check=True, timeout=60,
        ).stdout.strip()
    )  # fmt: skip
    ours = sysconfig.get_paths()["purelib"]
    (fresh_site / "zz_fjr_hil_env.pth").write_text(f"import site; site.addsitedir({ours!r})\n")
    # The plug-in: built from its pyproject.toml by pip (this environment's pip and setuptools),
    # installed into the fresh venv only.
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation", "--no-index",
         "--target", str(fresh_site), str(package)],
        check=True, timeout=300, capture_output=True, text=True,
    )  # fmt: skip

    def fjr(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [str(fresh_python), "-m", "bridge.cli", *args],
            capture_output=True, text=True, timeout=300, cwd=tmp_path, check=False,
        )  # fmt: skip

    listed = fjr("profiles")
    assert listed.returncode == 0, listed.stderr
    assert "example\tthe fjr frames under another name" in listed.stdout
    # This environment (without the plug-in) does not know it: an unknown profile lists the others.
    here = subprocess.run(
        [sys.executable, "-m", "bridge.cli", "run", "paper", "--profile", "example",
         "--out", str(tmp_path / "x")],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert here.returncode == 2
    assert "drive profile 'example' is not installed; installed: cia402, fjr, mit, odrive" in here.stderr

    out = tmp_path / "run"
    run = fjr(
        "run", "paper", "--profile", "example", "--transport", "zenoh", "--duration", "0.3",
        "--set", "drive.example.key_segment=demo", "--out", str(out),
    )  # fmt: skip
    assert run.returncode == 0, run.stdout + run.stderr
    summary = json.loads((out / "summary.json").read_text())
    scenario = json.loads((out / "scenario.json").read_text())
    assert scenario["drive"]["profile"] == "example"
    assert scenario["drive"]["example"] == {"key_segment": "demo"}
    assert summary["frames"]["command"]["received"] == 600
    assert summary["bus_load"]["profile"] == "example"
    bad = fjr(
        "run",
        "paper",
        "--profile",
        "example",
        "--set",
        "drive.example.colour=1",
        "--out",
        str(tmp_path / "y"),
    )
    assert bad.returncode == 2
    assert "drive.example.colour" in bad.stderr and "drive.example.key_segment" in bad.stderr
    assert _git_status() == before
