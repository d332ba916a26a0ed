"""A pytest plugin for users' own CI tests of a scenario (entry point ``pytest11: fjr_hil``).

Installed with the package, so any test suite in an environment that has fjr-hil gets:

* the fixture ``fjr_run``: ``fjr_run("paper", transport="inprocess", faults=..., expect=...)`` runs
  the scenario (a bundled name or a TOML path) with overrides in the test's temporary folder, the
  way ``fjr run`` does, and returns a :class:`FjrRun` — exit code, message, run folder, the parsed
  summary.json and the time series as numpy columns;
* the markers ``fjr_vcan`` (skip unless SocketCAN ``vcan0`` exists) and ``fjr_root`` (skip unless
  root, e.g. for a network namespace).

docs/pytest-plugin.md has an example test file.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest


@dataclass
class FjrRun:
    """What one run left behind."""

    exit_code: int
    message: str
    out_dir: Path
    summary: dict[str, Any]
    timeseries: dict[str, np.ndarray] = field(default_factory=dict)  # timeseries.csv by column

    @property
    def passed(self) -> bool:
        """Completed (exit 0), every ``[expect]`` bound met."""
        return self.exit_code == 0


class _Runner:
    def __init__(self, folder: Path) -> None:
        self._folder = folder
        self._runs = 0

    def __call__(
        self,
        scenario: str | os.PathLike[str] = "paper",
        *,
        transport: str | None = None,
        mode: str | None = None,
        duration_s: float | None = None,
        faults: dict[str, Any] | None = None,
        expect: dict[str, float] | None = None,
        **overrides: Any,
    ) -> FjrRun:
        """Run ``scenario`` with the given overrides (``overrides``: dotted scenario paths with ``__``
        for the dots, e.g. ``drive__torque_limit_nm=40``) into a fresh folder of the test."""
        from bridge.results.records import read_csv
        from bridge.run import run_scenario
        from bridge.scenario import load_scenario

        chosen: dict[str, Any] = {key.replace("__", "."): value for key, value in overrides.items()}
        for path, value in (
            ("transport.kind", transport),
            ("timing.mode", mode),
            ("timing.duration_s", duration_s),
            ("faults", faults),
            ("expect", expect),
        ):
            if value is not None:
                chosen[path] = value
        loaded = load_scenario(scenario)
        if chosen:
            loaded = loaded.with_overrides(**chosen)
        self._runs += 1
        out_dir = self._folder / f"fjr-run-{self._runs}"
        outcome = run_scenario(loaded, out_dir, show_progress=False)
        summary_path = out_dir / "summary.json"
        summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
        series: dict[str, np.ndarray] = {}
        if (out_dir / "timeseries.csv").is_file():
            header, data = read_csv(out_dir / "timeseries.csv")
            series = {name: data[:, index] for index, name in enumerate(header)}
        return FjrRun(outcome.exit_code, outcome.message, out_dir, summary, series)


@pytest.fixture
def fjr_run(tmp_path: Path) -> _Runner:
    """Runs scenarios into this test's temporary folder: ``fjr_run("paper", transport="inprocess")``."""
    return _Runner(tmp_path)


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "fjr_vcan: needs a SocketCAN vcan0 interface (skipped without)")
    config.addinivalue_line("markers", "fjr_root: needs root, e.g. for a network namespace (skipped without)")


def pytest_runtest_setup(item: pytest.Item) -> None:
    if item.get_closest_marker("fjr_vcan") and not Path("/sys/class/net/vcan0").exists():
        pytest.skip("fjr_vcan: vcan0 not present (this kernel has no SocketCAN vcan)")
    if item.get_closest_marker("fjr_root") and os.geteuid() != 0:
        pytest.skip("fjr_root: not root")
