"""What a Dask worker runs for each campaign point (and nothing here imports Dask at import time).

:func:`run_point` takes a :class:`PointTask` (the base scenario, the point's ``--set`` assignments,
its id and deadline), runs it behind the guard (:mod:`bridge.campaign.guard`) in a folder of its
own for this attempt, and returns the point's row: its outcome and every scalar of its summary.

A point may run twice (Dask recomputes a result lost with its worker), so an attempt never writes
where another can: it runs in ``runs/.attempts/<point id>-<random>`` and, when its folder is kept,
is renamed into ``runs/<point id>`` once (a second attempt finds the name taken and deletes its
own). When the campaign's folder is not on the worker's file system (a cluster without a shared
disk), the kept folder travels back in the row as a tar archive and the client unpacks it.
"""

from __future__ import annotations

import contextlib
import io
import os
import secrets
import shutil
import socket
import tarfile
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bridge.campaign.guard import PointRunner, RunnerLostError
from bridge.campaign.rows import outcome_row
from bridge.scenario import Scenario, with_assignments

#: The token file in a campaign's folder: a worker that reads the same token shares the disk.
TOKEN_FILE = ".campaign-token"
_local = threading.local()


@dataclass(frozen=True)
class PointTask:
    """One point as the client sends it: small, and the same base scenario for every point."""

    point_id: str
    base: dict[str, Any]  # the campaign's scenario, as JSON (model_dump), with its source
    assignments: tuple[str, ...]
    timeout_s: float
    keep: str  # "failures" | "all" | "none"
    out_dir: str  # the campaign's folder, as the client sees it
    token: str  # the campaign's token (see TOKEN_FILE)
    fmu_name: str | None  # the plant FMU shipped with Client.upload_file, or None: use plant.fmu


def _runner() -> PointRunner:
    runner = getattr(_local, "runner", None)
    if runner is None:
        runner = _local.runner = PointRunner()
        _RUNNERS.append(runner)
    return runner


_RUNNERS: list[PointRunner] = []


def stop_points() -> int:
    """Kill every point this worker is running (Ctrl-C at the client); returns how many runners."""
    for runner in list(_RUNNERS):
        runner.stop()
    return len(_RUNNERS)


def _worker_info() -> tuple[str, Path]:
    """The worker's name and local directory (where upload_file put the FMU)."""
    try:
        from distributed import get_worker

        worker = get_worker()
        return str(worker.name), Path(worker.local_directory)
    except (ImportError, ValueError):  # called outside a Dask worker (tests, serial runs)
        return socket.gethostname(), Path.cwd()


def _shares_disk(task: PointTask) -> bool:
    with contextlib.suppress(OSError):
        return (Path(task.out_dir) / TOKEN_FILE).read_text().strip() == task.token
    return False


def point_scenario(task: PointTask, fmu_dir: Path | None = None) -> Scenario:
    """The point's scenario: the base with its assignments, the plant FMU the shipped copy."""
    base = Scenario.model_validate({k: v for k, v in task.base.items() if k != "source"})
    base = base.model_copy(update={"source": task.base.get("source")})
    scenario = with_assignments(base, task.assignments)
    if task.fmu_name is not None and fmu_dir is not None:
        shipped = fmu_dir / task.fmu_name
        if shipped.is_file():
            scenario = scenario.with_overrides(**{"plant.fmu": str(shipped)})
    return scenario


def run_point(task: PointTask) -> dict[str, Any]:
    """Run one point and return its row; never raises for the point's own failure."""
    worker, local_dir = _worker_info()
    shared = _shares_disk(task)
    attempts = (Path(task.out_dir) if shared else local_dir / "fjr-points") / "runs" / ".attempts"
    attempt = attempts / f"{task.point_id}-{secrets.token_hex(4)}"
    attempt.mkdir(parents=True, exist_ok=True)
    try:
        scenario = point_scenario(task, local_dir)
        data = scenario.model_dump(mode="json")
        request = {"scenario": data, "source": scenario.source, "out_dir": str(attempt)}
        try:
            outcome = _runner().run(request, task.timeout_s)
        except RunnerLostError as exc:
            outcome = {"kind": "crashed", "message": str(exc)}
        row = outcome_row(outcome)
        row["worker"] = worker
        kept = task.keep == "all" or (task.keep == "failures" and row["verdict"] != "passed")
        row["folder"] = None
        if kept:
            if shared:
                final = Path(task.out_dir) / "runs" / task.point_id
                try:
                    os.rename(attempt, final)
                    row["folder"] = str(Path("runs") / task.point_id)
                except OSError:  # another attempt of the point was there first: keep that one
                    pass
            else:
                row["folder_tar"] = _tar(attempt)
                row["folder"] = str(Path("runs") / task.point_id)
        return row
    finally:
        shutil.rmtree(attempt, ignore_errors=True)


def _tar(folder: Path) -> bytes:
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:gz") as archive:
        archive.add(folder, arcname=".")
    return buffer.getvalue()


def unpack_folder(archive: bytes, out_dir: Path, point_id: str) -> Path | None:
    """The client's side of a kept folder that travelled in its row; None when one is there already."""
    final = out_dir / "runs" / point_id
    if final.exists():
        return None
    staging = out_dir / "runs" / ".attempts" / f"{point_id}-client-{secrets.token_hex(4)}"
    staging.mkdir(parents=True)
    with tarfile.open(fileobj=io.BytesIO(archive), mode="r:gz") as tar:
        tar.extractall(staging, filter="data")
    try:
        os.rename(staging, final)
    except OSError:
        shutil.rmtree(staging, ignore_errors=True)
        return None
    return final
