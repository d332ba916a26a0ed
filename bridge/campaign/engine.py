"""``fjr sweep``: a campaign's points on Dask distributed, rows streamed to ``campaign.parquet``.

The engine is Dask's: an embedded ``LocalCluster`` of worker processes (one per core, one thread
each) by default, or the cluster at ``--scheduler`` / ``DASK_SCHEDULER_ADDRESS`` (``dask scheduler``
and ``dask worker`` by hand, dask-jobqueue, Kubernetes). What is ours:

* the plan (:mod:`bridge.campaign.plan`): every point validated before the first runs;
* the FMU shipped once to every worker (``Client.upload_file``), named by its hash;
* a window of submitted points (:data:`WINDOW` in flight, each future released once its row is
  in): the client's memory stays flat over 10 000 points (notes: campaigns.md);
* the guard around each point (:mod:`bridge.campaign.guard`) and its attempt folders
  (:mod:`bridge.campaign.worker`): a point that hangs, crashes or raises is a row;
* one row per point id, whatever Dask recomputes; rows in parts, merged at the end;
* a stop request (Ctrl-C, SIGTERM): no new points, the running ones killed on every worker, the
  table flushed, exit 130 / 143; ``--resume`` then runs only the points missing from the table.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import secrets
import shutil
import signal
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bridge.campaign.guard import ZYGOTES_ENV, start_zygotes
from bridge.campaign.plan import Plan, PlannedPoint
from bridge.campaign.rows import VERDICTS, ResultTable, done_point_ids, merge_parts
from bridge.campaign.spec import CampaignError
from bridge.campaign.worker import (
    TOKEN_FILE,
    PointTask,
    point_scenario,
    run_point,
    stop_points,
    unpack_folder,
)
from bridge.run import StopRequests

#: Points submitted and not yet collected, at most (Dask queues them on the scheduler).
WINDOW = 64
EXIT_PASSED, EXIT_FAILED, EXIT_BAD_CAMPAIGN = 0, 9, 2
EXIT_INTERRUPTED, EXIT_TERMINATED = 130, 143
KEEP_CHOICES = ("failures", "all", "none")
#: The embedded cluster's housekeeping, slowed: a worker's statistical profiler samples its threads
#: every 10 ms and its monitors run every 0.1-0.5 s; a campaign's workers only wait on their points.
#: Measured idle: 8.8 % of a core for 2 workers with Dask's defaults, 2.1 % with these.
EMBEDDED_CONFIG = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.admin.tick.interval": "200ms",
}


@dataclass
class SweepOutcome:
    exit_code: int
    message: str
    out_dir: Path
    by_verdict: dict[str, int]


@dataclass
class Engine:
    client: Any
    kind: str  # "embedded" | "cluster"
    address: str
    workers: int
    dashboard: str | None


def point_timeout_s(plan: Plan, point: PlannedPoint) -> float:
    run = plan.campaign.run
    return max(run.timeout_factor * point.duration_s, run.timeout_min_s)


@contextlib.contextmanager
def open_engine(
    workers: int | None, scheduler: str | None, scratch: Path, zygotes: list[tuple[int, str]] | None = None
) -> Iterator[Engine]:
    """A Dask client: to the cluster at ``scheduler`` (or DASK_SCHEDULER_ADDRESS), else embedded;
    an embedded cluster's workers use ``zygotes``, the runners forked from here (see sweep)."""
    import dask

    address = scheduler or dask.config.get("scheduler-address", None)
    if address:
        from distributed import Client

        try:
            client = Client(address, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise CampaignError(f"--scheduler {address}: cannot reach the Dask scheduler: {exc}") from None
        try:
            client.wait_for_workers(1, timeout=60)
        except TimeoutError:
            client.close()
            raise CampaignError(f"--scheduler {address}: the scheduler has no worker after 60 s") from None
        count = len(client.scheduler_info(n_workers=-1)["workers"])
        try:
            yield Engine(client, "cluster", str(address), count, _dashboard(client))
        finally:
            client.close()
        return
    count = workers or os.cpu_count() or 1
    scratch.mkdir(parents=True, exist_ok=True)
    zygotes = zygotes or []
    env = {"TMPDIR": str(scratch), ZYGOTES_ENV: json.dumps([path for _, path in zygotes])}
    from distributed import Client, LocalCluster

    with dask.config.set({"temporary-directory": str(scratch), **EMBEDDED_CONFIG}):
        cluster = LocalCluster(
            n_workers=count,
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0" if _has_bokeh() else None,
            local_directory=str(scratch),
            silence_logs=logging.ERROR,
            env=env,  # a point's scratch stays in the campaign's folder; the runners to use
        )
        client = Client(cluster)
    try:
        yield Engine(client, "embedded", str(cluster.scheduler_address), count, _dashboard(client, True))
    finally:
        _bounded(lambda: client.close(timeout=STOP_STEP_S), 2 * STOP_STEP_S)
        _bounded(lambda: cluster.close(timeout=10), 15.0)


def _has_bokeh() -> bool:
    import importlib.util

    return importlib.util.find_spec("bokeh") is not None


def _dashboard(client: Any, embedded: bool = False) -> str | None:
    """The dashboard's address when one is up: Dask's HTTP server serves it only with bokeh."""
    if embedded and not _has_bokeh():
        return None
    with contextlib.suppress(Exception):
        services = client.scheduler_info(n_workers=0).get("services", {})
        if "dashboard" in services:
            return str(client.dashboard_link)
    return None


class _Bar:
    """done / failed / running and the ETA, on stderr when it is a terminal."""

    def __init__(self, enabled: bool, total: int, label: str) -> None:
        self._progress = None
        if not enabled:
            return
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self._progress = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("failed {task.fields[failed]}  running {task.fields[running]}"),
            TimeRemainingColumn(),
            console=Console(stderr=True),
            transient=False,
        )
        self._progress.start()
        self._task = self._progress.add_task(label, total=total, failed=0, running=0)

    def update(self, done: int, failed: int, running: int) -> None:
        if self._progress is not None:
            self._progress.update(self._task, completed=done, failed=failed, running=running)

    def close(self) -> None:
        if self._progress is not None:
            self._progress.stop()


def _row(point: PlannedPoint, result: dict[str, Any], axis_keys: list[str]) -> dict[str, Any]:
    """The point's columns first (id, axes, seed), then the outcome and the summary's scalars."""
    row: dict[str, Any] = {"point_id": point.point_id}
    for key in axis_keys:
        row[key] = point.values.get(key)
    row["seed"] = point.seed
    row["repeat"] = point.repeat
    row["index"] = point.index
    row.update({k: result.pop(k) for k in ("exit_code", "verdict", "exit_meaning", "message")})
    row["rerun"] = point.rerun
    for key in ("wall_s", "cpu_s", "worker", "folder"):
        row[key] = result.pop(key, None)
    for key, value in result.items():
        row.setdefault(key, value)
    return row


#: How long each step of a stop may take (cancel, stop the running points, close the client).
STOP_STEP_S = 5.0


def _bounded(step: Any, timeout_s: float) -> None:
    """Run ``step`` in a thread and wait for it at most ``timeout_s`` (errors ignored): a stop
    must end even when a worker no longer answers."""
    import threading

    def run() -> None:
        with contextlib.suppress(Exception):
            step()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(timeout_s)


def _fetch(future: Any, stops: StopRequests) -> dict[str, Any] | None:
    """A finished point's row, fetched from its worker; None when a stop comes first. A result lost
    with its worker is computed again by Dask (the wait then lasts a point), and a Ctrl-C that has
    just killed the embedded cluster's workers must not wait for it (it waited forever)."""
    while True:
        try:
            return future.result(timeout=1.0)
        except TimeoutError:
            if stops.requested.is_set():
                return None
        except Exception:  # the task failed after all: its row says so
            return _task_failed(future)


def _task_failed(future: Any) -> dict[str, Any]:
    """The row of a point whose Dask task itself failed (e.g. it killed its worker every time)."""
    try:
        exc = future.exception()
        text = f"{type(exc).__name__}: {exc}".splitlines()[0]
    except Exception as error:  # cancelled, or the exception could not be fetched
        text = f"{type(error).__name__}: {error}"
    return {
        "exit_code": 1,
        "verdict": "error",
        "exit_meaning": "task failed",
        "message": f"the point's Dask task failed: {text}",
    }


def sweep(
    plan: Plan,
    out_dir: Path,
    workers: int | None = None,
    scheduler: str | None = None,
    resume: bool = False,
    keep: str = "failures",
    show_progress: bool = True,
    stops: StopRequests | None = None,
) -> SweepOutcome:
    """Run the plan's points (those not in the table yet, with ``resume``) and write the results."""
    if keep not in KEEP_CHOICES:
        raise CampaignError(f"--keep {keep!r}: expected one of {', '.join(KEEP_CHOICES)}")
    out_dir.mkdir(parents=True, exist_ok=True)
    scratch = out_dir / ".dask"
    zygotes = _fork_runners(plan, workers, scheduler, scratch, keep)
    try:
        return _sweep(plan, out_dir, workers, scheduler, resume, keep, show_progress, stops, zygotes)
    finally:
        for pid, _ in zygotes:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
            with contextlib.suppress(ChildProcessError):
                os.waitpid(pid, 0)


def _fork_runners(
    plan: Plan, workers: int | None, scheduler: str | None, scratch: Path, keep: str
) -> list[tuple[int, str]]:
    """An embedded cluster's point runners, forked from this process before anything here starts a
    thread (pyarrow, Dask do): each warms up on the first point while the cluster starts."""
    import dask

    if scheduler or dask.config.get("scheduler-address", None):
        return []
    first = plan.points[0]
    scenario = point_scenario(PointTask(first.point_id, plan.base, first.assignments, 0, keep, "", "", None))
    request = {"scenario": scenario.model_dump(mode="json"), "source": scenario.source}
    return start_zygotes(workers or os.cpu_count() or 1, scratch / "runners", request)


def _sweep(
    plan: Plan,
    out_dir: Path,
    workers: int | None,
    scheduler: str | None,
    resume: bool,
    keep: str,
    show_progress: bool,
    stops: StopRequests | None,
    zygotes: list[tuple[int, str]],
) -> SweepOutcome:
    scratch = out_dir / ".dask"
    done = done_point_ids(out_dir)
    if done and not resume:
        raise CampaignError(
            f"{out_dir} already holds a campaign's results ({len(done)} points): --resume to run the "
            "missing ones, or another --out"
        )
    token = secrets.token_hex(8)
    (out_dir / TOKEN_FILE).write_text(token + "\n")
    todo = [point for point in plan.points if point.point_id not in done]
    axis_keys = [axis.key for axis in plan.campaign.axis]
    stops = stops or StopRequests()
    started = time.monotonic()
    counts = dict.fromkeys(VERDICTS, 0)
    axes = [{"key": axis.key, "scale": axis.scale} for axis in plan.campaign.axis]
    table = ResultTable(out_dir, {"fjr.axes": json.dumps(axes), "fjr.campaign": str(plan.campaign.source)})
    engine_info: dict[str, Any] = {}
    interrupted: str | None = None
    recorded: set[str] = set()
    timeline: dict[str, float] = {}
    try:
        with open_engine(workers, scheduler, scratch, zygotes) as engine:
            timeline["engine_up_s"] = time.monotonic() - started

            engine_info = {
                "kind": engine.kind,
                "scheduler": engine.address,
                "workers": engine.workers,
                "dashboard": engine.dashboard,
            }
            print(
                f"fjr sweep: {len(todo)} points ({len(done)} already done) on "
                f"{engine.workers} Dask worker(s), {engine.kind} scheduler {engine.address}",
                file=sys.stderr,
            )
            if engine.dashboard:
                where = "" if engine.kind == "embedded" else " (when bokeh is installed on the scheduler)"
                print(f"fjr sweep: Dask dashboard at {engine.dashboard}{where}", file=sys.stderr)
            interrupted = _run_points(
                plan,
                todo,
                engine,
                out_dir,
                token,
                keep,
                axis_keys,
                table,
                counts,
                recorded,
                stops,
                show_progress,
                timeline,
                started,
            )
            timeline["last_row_s"] = time.monotonic() - started
    finally:
        timeline["engine_closed_s"] = time.monotonic() - started
        table.finish()
        shutil.rmtree(out_dir / "runs" / ".attempts", ignore_errors=True)
        shutil.rmtree(scratch, ignore_errors=True)
        (out_dir / TOKEN_FILE).unlink(missing_ok=True)
    wall_s = time.monotonic() - started
    if done:  # resumed: the table holds earlier rows too
        by_verdict, total = _table_counts(out_dir)
    else:
        by_verdict = {verdict: n for verdict, n in counts.items() if n}
        total = sum(by_verdict.values())
    timeline["table_written_s"] = time.monotonic() - started
    summary = {
        "format": "fjr-hil/campaign/1",
        "campaign": plan.campaign.source,
        "scenario": plan.campaign.scenario,
        "campaign_spec": plan.campaign.model_dump(mode="json"),
        "points": len(plan.points),
        "points_in_table": total,
        "points_run_now": sum(counts.values()),
        "points_skipped_as_done": len(plan.points) - len(todo),
        "by_verdict": by_verdict,
        "engine": engine_info.get("kind"),
        "scheduler": engine_info.get("scheduler"),
        "workers": engine_info.get("workers"),
        "plant_checks": plan.plant_checks,
        "wall_s": wall_s,
        "timeline": timeline,
        "interrupted": interrupted,
    }
    (out_dir / "campaign.json").write_text(json.dumps(summary, indent=2) + "\n")
    failed = sum(n for verdict, n in by_verdict.items() if verdict != "passed")
    missing = len(plan.points) - total
    line = ", ".join(f"{n} {verdict}" for verdict, n in by_verdict.items() if n) or "no point"
    if interrupted:
        code = EXIT_TERMINATED if interrupted == "SIGTERM" else EXIT_INTERRUPTED
        message = (
            f"interrupted ({interrupted}): {sum(counts.values())} points ran now, {missing} not run "
            f"(fjr sweep --resume runs them); table: {line}"
        )
    elif failed or missing:
        code = EXIT_FAILED
        message = f"{failed} of {total} points did not pass ({line}); see {out_dir / 'campaign.parquet'}"
    else:
        code = EXIT_PASSED
        message = f"all {total} points passed in {wall_s:.1f} s"
    return SweepOutcome(code, message, out_dir, by_verdict)


def _table_counts(out_dir: Path) -> tuple[dict[str, int], int]:
    import pyarrow.parquet as pq

    table_path = out_dir / "campaign.parquet"
    if not table_path.is_file():
        merge_parts(out_dir)
    if not table_path.is_file():
        return {}, 0
    verdicts = pq.read_table(table_path, columns=["verdict"]).column("verdict").to_pylist()
    by_verdict = {verdict: verdicts.count(verdict) for verdict in VERDICTS if verdict in verdicts}
    return by_verdict, len(verdicts)


def _run_points(
    plan: Plan,
    todo: list[PlannedPoint],
    engine: Engine,
    out_dir: Path,
    token: str,
    keep: str,
    axis_keys: list[str],
    table: ResultTable,
    counts: dict[str, int],
    recorded: set[str],
    stops: StopRequests,
    show_progress: bool,
    timeline: dict[str, float],
    started: float,
) -> str | None:
    """Submit in a window, collect as they finish; returns the stop signal's name if stopped."""
    client = engine.client
    for name, path in plan.fmus.items():
        staged = out_dir / ".dask" / name
        staged.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, staged)
        client.upload_file(str(staged), load=False)
    finished: queue.Queue = queue.Queue()
    in_flight: dict[str, tuple[Any, PlannedPoint]] = {}
    pending = iter(todo)
    bar = _Bar(show_progress and sys.stderr.isatty(), len(todo), plan.campaign.source or "campaign")
    done = failed = 0

    def submit_next() -> bool:
        point = next(pending, None)
        if point is None:
            return False
        task = PointTask(
            point.point_id,
            plan.base,
            point.assignments,
            point_timeout_s(plan, point),
            keep,
            str(out_dir.resolve()),
            token,
            point.fmu_name,
        )
        future = client.submit(run_point, task, key=f"fjr-point-{point.point_id}", pure=False)
        in_flight[future.key] = (future, point)
        future.add_done_callback(finished.put)
        return True

    try:
        while len(in_flight) < WINDOW and submit_next():
            pass
        import pyarrow.parquet  # noqa: F401  (now, while the first points run, not at the end)

        while in_flight:
            if stops.requested.is_set():
                break
            try:
                future = finished.get(timeout=0.2)
            except queue.Empty:
                bar.update(done, failed, min(len(in_flight), engine.workers))
                continue
            entry = in_flight.pop(future.key, None)
            if entry is None:
                continue
            _, point = entry
            if future.status == "finished":
                result = _fetch(future, stops)
                if result is None:  # stopped while its result was on its way: not recorded
                    in_flight[future.key] = entry
                    break
            else:
                result = _task_failed(future)
            future.release()
            archive = result.pop("folder_tar", None)
            if archive is not None and unpack_folder(archive, out_dir, point.point_id) is None:
                result["folder"] = str(Path("runs") / point.point_id)
            if point.point_id not in recorded:
                if not recorded:
                    timeline["first_row_s"] = time.monotonic() - started
                recorded.add(point.point_id)
                row = _row(point, result, axis_keys)
                table.add(row)
                counts[row["verdict"]] = counts.get(row["verdict"], 0) + 1
                done += 1
                failed += row["verdict"] != "passed"
            if not stops.requested.is_set():
                submit_next()
            bar.update(done, failed, min(len(in_flight), engine.workers))
    finally:
        bar.close()
    if stops.requested.is_set():
        futures = [future for future, _ in in_flight.values()]
        _bounded(lambda: client.cancel(futures, force=True), STOP_STEP_S)
        # The points already running, on every worker. Bounded: a terminal's Ctrl-C reaches an
        # embedded cluster's worker processes too, and Client.run waits for every worker it knows.
        _bounded(lambda: client.run(stop_points, on_error="ignore"), STOP_STEP_S)
        first = stops.first
        return first.name if first is not None else signal.SIGINT.name
    return None
