"""Campaign throughput on Dask against the serial baseline measured in the same run (issue 22).

Cases (``--case``; all by default except ``rss``, which takes ~10 min):

* ``speedup``   40 points × 5 s simulated, in process: the embedded cluster with 2 workers against
  the same points through ``run_scenario`` one after another in this process. Goal: ≥ 1.85.
* ``overhead``  400 points × 1 s: campaign throughput against serial ÷ 2 workers. Goal: ≥ 85 %.
* ``rss``       10 000 points × 0.2 s: the client's RSS growth over the campaign (goal ≤ 50 MB) and
  every row in the table once.

The serial baseline runs with ``OPENBLAS_NUM_THREADS=1``, as Dask's nannies set it for their
workers, so both sides run the same code (with it the records' spool is a fork, not a fresh
interpreter: bridge/results/spool.py). Wall times include the cluster's start and stop.

Run: ``.venv/bin/python bench/bench_sweep.py [--case speedup,overhead,rss] [--workers 2]``.
"""

from __future__ import annotations

import os

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")  # before numpy: as a Dask worker has it

import argparse  # noqa: E402
import resource  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

GOALS = {"speedup": 1.85, "overhead": 0.85, "rss_mb": 50.0}


def _campaign(folder: Path, points: int, duration_s: float) -> Path:
    """A campaign of ``points`` distinct points: the fault seed as its axis."""
    path = folder / f"bench-{points}x{duration_s:g}.toml"
    path.write_text(
        f'scenario = "paper"\n[set]\n"timing.duration_s" = {duration_s}\n'
        '"outputs.plots" = false\n'
        f'[[axis]]\nkey = "faults.seed"\nvalues = {list(range(points))}\n'
    )
    return path


def _plan(path: Path):
    from bridge.campaign.plan import plan_campaign
    from bridge.campaign.spec import load_campaign

    return plan_campaign(load_campaign(path))


def serial(plan, folder: Path) -> float:
    """The same points through run_scenario, one after another in this process."""
    from bridge.campaign.worker import PointTask, point_scenario
    from bridge.run import run_scenario

    started = time.perf_counter()
    for point in plan.points:
        task = PointTask(point.point_id, plan.base, point.assignments, 0, "none", "", "", None)
        out = folder / "serial" / point.point_id
        outcome = run_scenario(point_scenario(task), out, show_progress=False)
        if outcome.exit_code != 0:
            raise SystemExit(f"serial point {point.index} failed: {outcome.message}")
    return time.perf_counter() - started


def plain_parallel(plan, folder: Path, workers: int) -> float:
    """The floor of any engine: the points split over ``workers`` forks of this (warm) process, no
    engine, no guard, no table. What two cores give these points at best."""
    from bridge.campaign.worker import PointTask, point_scenario
    from bridge.run import run_scenario

    started = time.perf_counter()
    children = []
    for k in range(workers):
        pid = os.fork()
        if pid == 0:
            code = 0
            for point in plan.points[k::workers]:
                task = PointTask(point.point_id, plan.base, point.assignments, 0, "none", "", "", None)
                out = folder / "plain" / point.point_id
                code |= run_scenario(point_scenario(task), out, show_progress=False).exit_code
            os._exit(code)
        children.append(pid)
    codes = [os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]) for pid in children]
    if any(codes):
        raise SystemExit(f"a plain parallel worker failed: {codes}")
    return time.perf_counter() - started


def campaign(plan, folder: Path, workers: int) -> tuple[float, object]:
    from bridge.campaign.engine import sweep

    started = time.perf_counter()
    outcome = sweep(plan, folder / "campaign", workers=workers, keep="none", show_progress=False)
    wall = time.perf_counter() - started
    if outcome.exit_code != 0:
        raise SystemExit(f"campaign failed: {outcome.message}")
    return wall, outcome


def _rss_mb() -> float:
    with open("/proc/self/status", encoding="ascii") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def case_speedup(folder: Path, workers: int, points: int = 40, duration_s: float = 5.0) -> bool:
    plan = _plan(_campaign(folder, points, duration_s))
    serial_s = serial(plan, folder)
    plain_s = plain_parallel(plan, folder, workers)
    wall, _ = campaign(plan, folder, workers)
    speedup = serial_s / wall
    ok = speedup >= GOALS["speedup"]
    print(
        f"speedup   {points} × {duration_s:g} s: serial {serial_s:.1f} s, campaign ({workers} workers) "
        f"{wall:.1f} s -> speedup {speedup:.2f} (goal >= {GOALS['speedup']}) {'OK' if ok else 'MISSED'}; "
        f"floor: {workers} plain forks, no engine {plain_s:.1f} s = {serial_s / plain_s:.2f}"
    )
    _timeline(folder)
    return ok


def _timeline(folder: Path) -> None:
    import json

    summary = json.loads((folder / "campaign" / "campaign.json").read_text())
    line = ", ".join(f"{k.removesuffix('_s')} {v:.2f} s" for k, v in summary["timeline"].items())
    print(f"          campaign timeline: {line}")


def case_overhead(folder: Path, workers: int, points: int = 400, duration_s: float = 1.0) -> bool:
    plan = _plan(_campaign(folder, points, duration_s))
    serial_s = serial(plan, folder)
    plain_s = plain_parallel(plan, folder, workers)
    wall, _ = campaign(plan, folder, workers)
    ratio = (points / wall) / (points / serial_s * workers)
    ok = ratio >= GOALS["overhead"]
    print(
        f"overhead  {points} × {duration_s:g} s: serial {points / serial_s:.2f} points/s, campaign "
        f"{points / wall:.2f} points/s = {100 * ratio:.1f} % of serial × {workers} "
        f"(goal >= {100 * GOALS['overhead']:.0f} %) {'OK' if ok else 'MISSED'}; per point: serial "
        f"{1000 * serial_s / points:.0f} ms, campaign {1000 * wall * workers / points:.0f} ms of a worker; "
        f"floor: {workers} plain forks, no engine "
        f"{100 * (points / plain_s) / (points / serial_s * workers):.1f} %"
    )
    _timeline(folder)
    return ok


def case_rss(folder: Path, workers: int, points: int = 10_000, duration_s: float = 0.2) -> bool:
    """The client's RSS over the campaign, sampled every 0.5 s. The growth that counts is the one
    that scales with the points: from when the campaign is running (the first 500 rows in, the
    engine, its in-process scheduler and nannies and pyarrow loaded) to its end. The footprint
    before the engine starts is printed beside it."""
    import json

    import pyarrow.parquet as pq

    plan = _plan(_campaign(folder, points, duration_s))
    before = _rss_mb()
    samples: list[tuple[float, float]] = []
    done = threading.Event()
    started = time.monotonic()

    def sample() -> None:
        while not done.wait(0.5):
            samples.append((time.monotonic() - started, _rss_mb()))

    threading.Thread(target=sample, daemon=True).start()
    wall, _ = campaign(plan, folder, workers)
    done.set()
    ids = pq.read_table(folder / "campaign" / "campaign.parquet", columns=["point_id"]).column("point_id")
    once = len(ids) == points and len(set(ids.to_pylist())) == points
    timeline = json.loads((folder / "campaign" / "campaign.json").read_text())["timeline"]
    # 500 rows in: the running rate after the first row, from the whole campaign.
    rate = points / max(timeline["last_row_s"] - timeline["first_row_s"], 1e-9)
    steady_t = timeline["first_row_s"] + 500 / rate
    running = [rss for t, rss in samples if steady_t <= t <= timeline["last_row_s"]]
    steady, peak = running[0], max(running)
    growth = peak - steady
    ok = growth <= GOALS["rss_mb"] and once
    quarters = [running[min(len(running) - 1, k * len(running) // 4)] for k in range(5)]
    print(
        f"rss       {points} × {duration_s:g} s in {wall:.0f} s ({points / wall:.1f} points/s): client RSS "
        f"{before:.0f} MB before the engine, {steady:.0f} MB 500 rows in, peak {peak:.0f} MB -> growth over "
        f"the campaign {growth:.1f} MB (goal <= {GOALS['rss_mb']:.0f}); by quarter "
        f"{' '.join(f'{q:.0f}' for q in quarters)} MB; rows {len(ids)}, each point once: {once} "
        f"{'OK' if ok else 'MISSED'}"
    )
    return ok


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", default="speedup,overhead", help="speedup, overhead, rss (comma-separated)")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    cases = {"speedup": case_speedup, "overhead": case_overhead, "rss": case_rss}
    results = []
    print(f"bench_sweep: {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}")
    for name in args.case.split(","):
        with tempfile.TemporaryDirectory(prefix=f"bench-sweep-{name}-") as folder:
            results.append(cases[name](Path(folder), args.workers))
    cpu = resource.getrusage(resource.RUSAGE_SELF)
    print(f"bench_sweep: client CPU {cpu.ru_utime + cpu.ru_stime:.1f} s")
    return 0 if all(results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
