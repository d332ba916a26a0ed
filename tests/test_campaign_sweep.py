"""fjr sweep on Dask (issue 22): real clusters, real processes, the table read back by pandas.

* a campaign's rows equal the same points run one by one with the ``fjr run … --set …`` command
  each row names (summary.json flattened here with pandas.json_normalize, not by the bridge);
* a real ``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1, one worker killed with
  SIGKILL mid-campaign: every point exactly once, nothing left running, and the rows identical
  to the same campaign on the embedded cluster (determinism);
* Ctrl-C then ``--resume``: exit 130, no process left, then only the missing points run;
* a raising, a hanging and a crashing point (a PythonFMU plant told to misbehave) are rows with
  their verdicts, and the JUnit file (read back with junitparser) says the same;
* a bad campaign is one line, exit 2, nothing started; ``--report`` redraws from the table alone.
"""

from __future__ import annotations

import json
import math
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import foreign_fmus as ff
import pandas as pd
import psutil
import pytest

from bridge.campaign.plan import plan_campaign
from bridge.campaign.spec import CampaignError, load_campaign

FJR = [sys.executable, "-m", "bridge.cli"]
DASK = str(Path(sys.executable).parent / "dask")
#: Columns that follow the wall clock or the process, not the simulation (compared nowhere).
WALL_COLUMNS = (
    "wall_s",
    "cpu_s",
    "worker",
    "folder",
    "timing.wall_s",
    "timing.real_time_factor",
    "real_time_factor",
    "timing.spins",
    "controller_timing.spins",
    "latency_us.",
    "release_to_command_us.",
    "feedback_age_us.",
    "cycle_budget.",
    "processes.",
    "plant_check.fmu",
    "scenario_file",
    "files.",
)


def _physics(columns: list[str]) -> list[str]:
    return [c for c in columns if not c.startswith(WALL_COLUMNS)]


def _flatten(summary: dict) -> dict:
    """summary.json as a row, independently of the bridge: json_normalize, lists as .1, .2 …"""
    flat = pd.json_normalize(summary, sep=".").iloc[0].to_dict()
    row = {}
    for key, value in flat.items():
        if isinstance(value, list):
            if all(v is None or isinstance(v, bool | int | float | str) for v in value):
                row.update({f"{key}.{i}": v for i, v in enumerate(value, start=1)})
        else:
            row[key] = value
    return row


def _same(a: object, b: object) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if a is None or (isinstance(a, float) and math.isnan(a)):
        return b is None or (isinstance(b, float) and math.isnan(b))
    return a == b


def _sweep(*args: str, timeout: float = 300, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*FJR, "sweep", *args, "--no-progress"], capture_output=True, text=True, timeout=timeout, **kwargs
    )


def _table(folder: Path) -> pd.DataFrame:
    return pd.read_parquet(folder / "campaign.parquet").sort_values("point_id").reset_index(drop=True)


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


LOSS_CAMPAIGN = """
scenario = "paper"
[set]
"timing.duration_s" = {duration}
[[axis]]
key = "faults.rule"
values = [[], [{{stream = "command", loss = 10.0}}]]
[[axis]]
key = "faults.seed"
values = {seeds}
"""


@pytest.mark.slow
def test_a_campaigns_rows_equal_its_points_run_one_by_one_with_fjr_run_set(tmp_path: Path) -> None:
    campaign = _write(tmp_path / "loss.toml", LOSS_CAMPAIGN.format(duration=0.4, seeds="[3]"))
    done = _sweep(str(campaign), "--out", str(tmp_path / "out"), "--workers", "2", "--keep", "none")
    assert done.returncode == 0, done.stderr
    table = _table(tmp_path / "out")
    assert len(table) == 2 and set(table["verdict"]) == {"passed"}
    assert list(table.columns[:3]) == ["point_id", "faults.rule", "faults.seed"]
    for _, row in table.iterrows():
        command = shlex.split(row["rerun"])
        assert command[:2] == ["fjr", "run"]
        out = tmp_path / f"rerun-{row['point_id']}"
        rerun = subprocess.run(
            [*FJR, *command[1:], "--out", str(out), "--no-progress"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert rerun.returncode == 0, rerun.stderr
        expected = _flatten(json.loads((out / "summary.json").read_text()))
        compared = _physics(list(expected))
        assert len(compared) > 100  # every scalar figure of the summary is a column
        different = [k for k in compared if not _same(row.get(k), expected[k])]
        assert not different, {k: (row.get(k), expected[k]) for k in different[:5]}
    # The report is drawn from the table alone (its axes are in the table's metadata).
    alone = tmp_path / "report"
    alone.mkdir()
    shutil.copy(tmp_path / "out" / "campaign.parquet", alone)
    report = _sweep("--report", str(alone))
    assert report.returncode == 0, report.stderr
    assert (alone / "campaign.png").stat().st_size > 10_000


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _descendants(pid: int) -> list[psutil.Process]:
    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []


def _alive(pids: set[int], within_s: float = 15.0) -> list[str]:
    """The processes of ``pids`` still running after ``within_s`` (a point's record writer may
    take a moment to flush after its host is gone; an orphan never ends)."""
    deadline = time.monotonic() + within_s
    while True:
        alive = []
        for pid in pids:
            try:
                process = psutil.Process(pid)
                if process.status() != psutil.STATUS_ZOMBIE:
                    alive.append(f"{pid} {' '.join(process.cmdline())[:120]}")
            except psutil.NoSuchProcess:
                pass
        if not alive or time.monotonic() > deadline:
            return alive
        time.sleep(0.1)


@pytest.mark.slow
def test_a_real_cluster_with_a_worker_killed_mid_campaign_gives_every_point_once_as_embedded(
    tmp_path: Path,
) -> None:
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    scheduler = subprocess.Popen(
        [DASK, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
    )
    workers = [
        subprocess.Popen(
            [
                DASK,
                "worker",
                address,
                "--nthreads",
                "1",
                "--no-dashboard",
                "--name",
                f"w{i}",
                "--local-directory",
                str(tmp_path / f"w{i}"),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=env,
        )
        for i in range(2)
    ]
    try:
        text = LOSS_CAMPAIGN.format(duration=3.0, seeds="[1, 2, 3, 4, 5, 6]")
        campaign = _write(tmp_path / "loss.toml", text)
        sweep = subprocess.Popen(
            [
                *FJR,
                "sweep",
                str(campaign),
                "--scheduler",
                address,
                "--out",
                str(tmp_path / "cluster"),
                "--keep",
                "none",
                "--no-progress",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        # Wait until the first worker runs a point (nanny -> worker -> runner -> point), then kill -9
        # the worker process: its nanny restarts it and the scheduler runs its point elsewhere.
        victim, doomed = None, set()
        deadline = time.monotonic() + 120
        while victim is None and time.monotonic() < deadline and sweep.poll() is None:
            for worker in psutil.Process(workers[0].pid).children():
                chain = worker.children(recursive=True)
                if any(p.children() for p in chain if "bridge.campaign.guard" in " ".join(p.cmdline())):
                    victim, doomed = worker, {p.pid for p in chain}
            time.sleep(0.05)
        assert victim is not None, "no point started on the first worker"
        victim.send_signal(signal.SIGKILL)
        _, err = sweep.communicate(timeout=300)
        assert sweep.returncode == 0, err
        left = _alive(doomed)
        assert not left, f"the killed worker's runner or point is still running: {left}"
    finally:
        for process in [*workers, scheduler]:
            process.terminate()
        for process in [*workers, scheduler]:
            process.wait(timeout=30)
    cluster = _table(tmp_path / "cluster")
    assert len(cluster) == 12 and cluster["point_id"].is_unique
    assert set(cluster["verdict"]) == {"passed"}
    assert set(cluster["worker"]) == {"w0", "w1"}
    summary = json.loads((tmp_path / "cluster" / "campaign.json").read_text())
    assert summary["engine"] == "cluster" and summary["by_verdict"] == {"passed": 12}
    # The same campaign on the embedded cluster: identical rows (lockstep is deterministic).
    embedded = _sweep(str(campaign), "--out", str(tmp_path / "embedded"), "--workers", "2", "--keep", "none")
    assert embedded.returncode == 0, embedded.stderr
    local = _table(tmp_path / "embedded")
    columns = _physics(list(local.columns))
    assert columns == _physics(list(cluster.columns))
    pd.testing.assert_frame_equal(local[columns], cluster[columns])


@pytest.mark.slow
def test_ctrl_c_stops_the_campaign_and_resume_runs_only_the_missing_points(tmp_path: Path) -> None:
    campaign = _write(tmp_path / "loss.toml", LOSS_CAMPAIGN.format(duration=2.0, seeds="[1, 2, 3, 4, 5, 6]"))
    out = tmp_path / "out"
    sweep = subprocess.Popen(
        [*FJR, "sweep", str(campaign), "--out", str(out), "--workers", "2", "--keep", "all", "--no-progress"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    seen: set[int] = set()
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and sweep.poll() is None:
        seen |= {p.pid for p in _descendants(sweep.pid)}
        runs = out / "runs"
        # Two workers, one point each at a time: a 4th run folder means two points have ended on
        # the workers, the first of them a point's run earlier (its row has reached the client).
        if runs.is_dir() and len([p for p in runs.iterdir() if not p.name.startswith(".")]) >= 4:
            break
        time.sleep(0.05)
    seen |= {p.pid for p in _descendants(sweep.pid)}
    os.killpg(sweep.pid, signal.SIGINT)  # a terminal's Ctrl-C: the whole foreground group
    stopped = time.monotonic()
    try:
        _, err = sweep.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        tree = [f"{p.pid} {' '.join(p.cmdline())[:120]}" for p in _descendants(sweep.pid)]
        sweep.kill()
        raise AssertionError(f"fjr sweep still running 120 s after Ctrl-C; its processes: {tree}") from None
    assert sweep.returncode == 130, err
    assert "interrupted (SIGINT)" in err and "--resume" in err
    assert time.monotonic() - stopped < 60, "the stop took more than a minute"
    left = _alive(seen)
    assert not left, f"processes left after Ctrl-C: {left}"
    first = _table(out)
    # The rows the client had when the stop came (how many depends on the machine's speed).
    assert 1 <= len(first) < 12 and first["point_id"].is_unique
    resumed = _sweep(str(campaign), "--out", str(out), "--workers", "2", "--resume", "--keep", "none")
    assert resumed.returncode == 0, resumed.stderr
    table = _table(out)
    assert len(table) == 12 and table["point_id"].is_unique
    summary = json.loads((out / "campaign.json").read_text())
    assert summary["points_skipped_as_done"] == len(first)
    assert summary["points_run_now"] == 12 - len(first)
    # The rows of the first attempt are kept as they were: none ran twice.
    kept = table.set_index("point_id").loc[first["point_id"], "wall_s"]
    assert list(kept) == list(first["wall_s"])
    # Without --resume, a folder that holds results is refused (nothing is overwritten).
    again = _sweep(str(campaign), "--out", str(out), "--workers", "1")
    assert again.returncode == 2 and "--resume" in again.stderr


@pytest.fixture(scope="module")
def misbehaving_fmu(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("misbehaving")
    path = ff.build(ff.ForeignPlant(1, misbehave_at_s=0.05), folder, "Misbehaving")
    ff.declare_units(path, ff.si_units(ff.ForeignPlant(1)))
    return path


@pytest.mark.slow
def test_a_raising_a_hanging_and_a_crashing_point_are_rows_and_junit_cases(
    tmp_path: Path, misbehaving_fmu: Path
) -> None:
    from junitparser import Error, Failure, JUnitXml

    shutil.copy(misbehaving_fmu, tmp_path / "plant.fmu")
    _write(
        tmp_path / "foreign.toml",
        'name = "foreign"\n[plant]\nfmu = "plant.fmu"\n[drive]\nnode_ids = [1]\n'
        '[controller]\nreference = "paper_q_d_per_joint"\n[transport]\nkind = "inprocess"\n'
        "[timing]\nduration_s = 0.3\n[outputs]\nbus_log = false\n",
    )
    campaign = _write(
        tmp_path / "misbehave.toml",
        'scenario = "foreign.toml"\n[[axis]]\nkey = "plant.parameters.misbehaviour"\nvalues = [0, 1, 2, 3]\n'
        "[run]\ntimeout_factor = 1.0\ntimeout_min_s = 4.0\n",
    )
    junit = tmp_path / "campaign.xml"
    started = time.monotonic()
    done = _sweep(str(campaign), "--out", str(tmp_path / "out"), "--workers", "2", "--junit", str(junit))
    assert time.monotonic() - started < 120
    assert done.returncode == 9, done.stderr
    table = _table(tmp_path / "out").set_index("plant.parameters.misbehaviour")
    assert table.loc[0, "verdict"] == "passed"
    assert (table.loc[1, "verdict"], table.loc[1, "exit_code"]) == ("failed", 4)  # plant error
    assert "raises at t=" in table.loc[1, "message"]
    assert (table.loc[2, "verdict"], table.loc[2, "exit_code"]) == ("timeout", 124)
    assert 4.0 <= table.loc[2, "wall_s"] < 10.0
    assert (table.loc[3, "verdict"], table.loc[3, "exit_code"]) == ("crashed", 128 + 9)
    assert "signal 9 (SIGKILL)" in table.loc[3, "message"]
    # Failing points' folders are kept (an ordinary run folder), the passing one's is not; the FMU
    # the point ran is the copy shipped to the worker, not the user's file.
    for value in (1, 2, 3):
        folder = tmp_path / "out" / table.loc[value, "folder"]
        scenario = json.loads((folder / "scenario.json").read_text())
        assert Path(scenario["plant"]["fmu"]).name.startswith("fjr-plant-")
    assert pd.isna(table.loc[0, "folder"])
    summary = json.loads((tmp_path / "out" / "campaign.json").read_text())
    assert summary["by_verdict"] == {"passed": 1, "failed": 1, "timeout": 1, "crashed": 1}
    cases = {case.name: case for suite in JUnitXml.fromfile(str(junit)) for case in suite}
    assert len(cases) == 4
    results = {name.split("misbehaviour=")[1][0]: case.result for name, case in cases.items()}
    assert results["0"] == []
    assert isinstance(results["1"][0], Failure) and "plant error" in results["1"][0].message
    assert isinstance(results["2"][0], Error) and results["2"][0].type == "timeout"
    assert isinstance(results["3"][0], Error) and "SIGKILL" in results["3"][0].message


@pytest.mark.parametrize(
    ("campaign", "expected"),
    [
        ('scenario = "paper"\n[[axis]]\nkey = "drive.watchdog_msec"\nvalues = [10]\n', "drive.watchdog_ms"),
        ('scenario = "paper"\n[[axis]]\nkey = "drive.watchdog_ms"\nvalues = ["soon"]\n', "point 1"),
        ('scenario = "paper"\n[[axis]]\nkey = "plant.parameters.NOPE"\nvalues = [1.0]\n', "plant check"),
        ('scenario = "nowhere"\n', "scenario"),
        ('scenario = "paper"\n[set]\n"timing.mode" = "realtime"\n', "realtime"),
    ],
)
def test_a_bad_campaign_is_one_line_before_anything_runs(
    tmp_path: Path, campaign: str, expected: str
) -> None:
    with pytest.raises(CampaignError) as error:
        plan_campaign(load_campaign(_write(tmp_path / "bad.toml", campaign)))
    assert expected in str(error.value) and "\n" not in str(error.value)


@pytest.mark.slow
def test_fjr_sweep_of_a_bad_campaign_exits_2_with_one_line_and_writes_nothing(tmp_path: Path) -> None:
    text = 'scenario = "paper"\n[[axis]]\nkey = "drive.watchdog_ms"\nvalues = [-5]\n'
    campaign = _write(tmp_path / "bad.toml", text)
    done = _sweep(str(campaign), "--out", str(tmp_path / "out"), timeout=60)
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1 and "point 1" in done.stderr
    assert not (tmp_path / "out").exists()
