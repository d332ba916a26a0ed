"""Helpers shared by the bridge's end-to-end tests (not a test module)."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bridge.cycle.loop import run_closed_loop
from bridge.results.records import read_csv
from bridge.scenario import SCENARIO_DIR, Scenario, load_scenario

FJR = [sys.executable, "-m", "bridge.cli"]
#: The plant record columns a transported lockstep run must reproduce exactly.
STATE_COLUMNS = tuple(f"{name}[{i}]" for name in ("q", "qd", "qm", "qmd", "tau_applied") for i in (1, 2))


def run_fjr(*args: str, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    """``fjr ARGS`` as a new process, output captured."""
    return subprocess.run([*FJR, *args], capture_output=True, text=True, timeout=timeout, check=False)


def plant_columns(path: Path) -> dict[str, np.ndarray]:
    header, data = read_csv(path)
    return {name: data[:, header.index(name)] for name in header}


def paper(duration_s: float, **overrides: object) -> Scenario:
    base = load_scenario(SCENARIO_DIR / "paper.toml")
    return base.with_overrides(**{"timing.duration_s": duration_s, **overrides})


def assert_equals_in_process(run_dir: Path, scenario: Scenario, atol: float = 1e-12) -> None:
    """The run's plant record equals the in-process loop with the same frame quantization."""
    reference = run_closed_loop(scenario, quantize=True)
    transported = plant_columns(run_dir / "plant.csv")
    assert len(transported["k"]) == reference.drive_record.rows
    for name in STATE_COLUMNS:
        np.testing.assert_allclose(
            transported[name], reference.drive_record.column(name), rtol=0, atol=atol, err_msg=name
        )


def children_running(marker: str) -> dict[str, int]:
    """``python -m MODULE`` processes whose command line mentions ``marker``: {role: pid}.

    The role is the module's last part without ``_process`` (``bridge.hosts.controller_process`` →
    ``controller``, ``bridge.hosts.drive_process`` → ``drive``).
    """
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        text = [part.decode(errors="replace") for part in cmdline]
        if any(marker in part for part in text) and "-m" in text:
            module = text[text.index("-m") + 1]
            found[module.rsplit(".", 1)[-1].removesuffix("_process")] = int(entry.name)
    return found


def start_long_run(run_dir: Path, new_session: bool = False) -> tuple[subprocess.Popen[str], dict[str, int]]:
    """Start a 60 s ``fjr run`` of the paper scenario; return once its controller child is cycling."""
    process = subprocess.Popen(
        [
            *FJR,
            "run",
            str(SCENARIO_DIR / "paper.toml"),
            "--duration",
            "60",
            "--out",
            str(run_dir),
            "--no-progress",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=new_session,
    )
    deadline = time.monotonic() + 60
    pids: dict[str, int] = {}
    while time.monotonic() < deadline and process.poll() is None:
        pids = children_running(str(run_dir))
        if "controller" in pids and (run_dir / "scenario.json").exists():
            break
        time.sleep(0.2)
    if "controller" not in pids:
        process.kill()
        raise AssertionError(f"controller child never appeared; fjr run: {process.communicate()[1]}")
    time.sleep(8.0)  # past start-up (imports, Zenoh connect, configuration): the drives are cycling
    return process, pids
