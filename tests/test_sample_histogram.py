"""Latency and cycle-time percentiles in bounded memory (issue 21 §4), and runs longer than a day.

Every long series a host keeps (command latency, release lateness, cycle work, feedback age, the
gateway's residence, the cycle budget) is a :class:`SampleHistogram`: a buffer folded into an
HdrHistogram of whole nanoseconds with 3 significant digits. Its figures are nearest-rank
percentiles within the bound docs/results.md states: at most 1/1024 of the value above the exact
one (0.5 ns below 2.048 µs), at most 0.5 ns below it; min, max, count and mean exact.
"""

from __future__ import annotations

import json
import math
from array import array
from pathlib import Path

import numpy as np
import pytest
from bridge_util import paper, run_fjr
from hdrh.histogram import HdrHistogram

from bridge.cycle.stats import BUDGET_PARTS, CycleBudget, SideStats
from bridge.hosts.report import EXIT_CONFIG
from bridge.results import metrics
from bridge.results.folder import RunFolderError, check_run_folder, estimated_run_bytes
from bridge.results.metrics import FOLD_SAMPLES, SampleHistogram, percentile, percentiles
from bridge.scenario import SCENARIO_DIR, load_scenario

PS = (0.0, 50.0, 99.0, 99.9, 100.0)


def within_bound(reported: float, exact: float) -> bool:
    """The stated bound: exact − 0.5 ns ≤ reported ≤ exact + max(|exact| / 1024, 0.5 ns)."""
    return exact - 0.0005 <= reported <= exact + max(abs(exact) / 1024, 0.0005)


def _distributions() -> list[tuple[str, np.ndarray]]:
    rng = np.random.default_rng(21)
    return [
        ("uniform 0-1000 us", rng.uniform(0.0, 1000.0, 50_000)),
        ("lognormal heavy tail", rng.lognormal(5.0, 2.0, 50_000)),
        ("sub-2-us parts (1-ns buckets)", rng.uniform(0.0, 2.0, 9_000)),
        ("constant", np.full(10_000, 250.0)),
        ("single sample", np.array([123.456789])),
        ("two samples", np.array([10.0, 20.0])),
        ("signed: a lateness around 0", rng.normal(5.0, 40.0, 20_000)),
        ("negative only", -rng.exponential(30.0, 5_000)),
        ("a seconds-long stall among us", np.concatenate([rng.uniform(100, 200, 9_999), [3.2e6]])),
    ]


@pytest.mark.parametrize(("name", "values"), _distributions(), ids=[n for n, _ in _distributions()])
def test_figures_are_nearest_rank_within_the_stated_bound(name: str, values: np.ndarray) -> None:
    series = SampleHistogram()
    for value in values.tolist():  # the hosts' way: one append a sample, folded every 4096
        series.append(value)
    figures = series.figures(PS)
    for p in PS:
        exact = float(np.percentile(values, p, method="inverted_cdf"))  # numpy's nearest rank
        assert exact == percentile(values, p)
        assert within_bound(figures[f"p{p:g}"], exact), (name, p, figures[f"p{p:g}"], exact)
    assert figures["count"] == len(values) == len(series)
    assert figures["max"] == float(np.max(values)) and figures["min"] == float(np.min(values))
    assert figures["mean"] == pytest.approx(float(np.mean(values)), rel=1e-12, abs=1e-12)
    # percentiles(): the same keys as of a list, the same counts and max
    of_list = percentiles(values)
    of_series = percentiles(series)
    assert list(of_series) == list(of_list) == ["p50", "p99", "p99.9", "max", "count"]
    assert of_series["max"] == of_list["max"] and of_series["count"] == of_list["count"]
    # Reading changes nothing; folding what is buffered changes no figure.
    assert series.figures(PS) == figures
    series.fold()
    assert series.buffered == 0 and series.figures(PS) == figures


def test_a_constant_or_single_series_is_exact() -> None:
    series = SampleHistogram()
    series.extend([250.0] * 10_000)
    assert percentiles(series) == {"p50": 250.0, "p99": 250.0, "p99.9": 250.0, "max": 250.0, "count": 10_000}
    one = SampleHistogram()
    one.append(123.456789)
    assert percentiles(one) == {
        "p50": 123.456789,
        "p99": 123.456789,
        "p99.9": 123.456789,
        "max": 123.456789,
        "count": 1,
    }


def test_an_empty_series_has_null_figures() -> None:
    assert percentiles(SampleHistogram()) == {
        "p50": None,
        "p99": None,
        "p99.9": None,
        "max": None,
        "count": 0,
    }
    assert percentiles(SampleHistogram()) == percentiles([])
    budget = CycleBudget().as_dict()
    assert budget["cycles_sampled"] == 0
    assert budget["wall_us"] == {"p50": None, "p99": None, "mean": None, "min": None}


def test_non_finite_samples_are_counted_apart_and_left_out() -> None:
    series = SampleHistogram()
    series.extend([1.0, math.nan, 2.0, math.inf, 3.0])
    series.fold()
    assert series.non_finite == 2
    assert percentiles(series) == {"p50": 2.0, "p99": 3.0, "p99.9": 3.0, "max": 3.0, "count": 3}


def test_the_layout_is_hdrhistograms_own() -> None:
    """The vectorised fold puts each value where HdrHistogram.record_value would, and reads a
    bucket's range as HdrHistogram does; the histogram encodes and decodes as any HdrHistogram."""
    reference = HdrHistogram(1, metrics.HIGHEST_NS, metrics.SIGNIFICANT_DIGITS)
    edges = [2**k + d for k in range(1, 42) for d in (-2, -1, 0, 1, 2)]
    rng = np.random.default_rng(4)
    anywhere = rng.integers(0, metrics.HIGHEST_NS, 5000)
    values = np.unique(np.concatenate([np.arange(0, 5000), edges, anywhere, [metrics.HIGHEST_NS]]))
    values = values.astype(np.int64)
    expected = [reference._counts_index_for(int(v)) for v in values]
    assert metrics._counts_index(values).tolist() == expected
    for index in [*range(0, 4200), *rng.integers(0, reference.counts_len, 2000).tolist()]:
        lowest = reference.get_value_from_index(index)
        assert metrics._lowest_ns(index) == lowest
        assert metrics._highest_ns(index) == reference.get_highest_equivalent_value(lowest)
    series = SampleHistogram()
    samples = rng.lognormal(5.5, 0.5, 20_000)
    series.record_block(samples)
    positive, negative = series.hdr_histograms()
    assert negative is None and positive.get_total_count() == 20_000
    for value in np.rint(samples * 1000).astype(np.int64).tolist():
        reference.record_value(value)
    decoded = HdrHistogram.decode(positive.encode())
    assert decoded.get_total_count() == 20_000
    for p in (50, 99, 99.9):
        assert decoded.get_value_at_percentile(p) == reference.get_value_at_percentile(p)


def test_memory_stays_bounded_over_ten_million_samples() -> None:
    """10 million samples (≈ 2.8 hours of a 1 kHz drive's 2 joints' latency): the buffer never
    holds more than one fold and one batch, and the histogram's counters are allocated once."""
    series = SampleHistogram()
    rng = np.random.default_rng(5)
    for value in rng.lognormal(5.5, 0.6, 3 * FOLD_SAMPLES).tolist():  # the append path, folding
        series.append(value)
        assert series.buffered < FOLD_SAMPLES
    assert series.counts_len == 33_792  # allocated with the series (≈ 270 kB)
    batch = array("d", rng.lognormal(5.5, 0.6, 1000).tolist())
    batch[0] = -3.0  # a negative sample allocates the second (mirrored) histogram, once
    series.extend(batch)
    series.fold()
    counters = series.counts_len
    fed = 3 * FOLD_SAMPLES + len(batch)
    while fed < 10_000_000:
        series.extend(batch)  # the gateway's way: a batch at a time
        fed += len(batch)
        assert series.buffered < FOLD_SAMPLES + len(batch)
        assert series.counts_len == counters
    assert len(series) == fed and percentiles(series)["count"] == fed
    assert counters == 2 * 33_792  # 2 × 33 792 counters of 8 bytes: ≈ 540 kB, however long the run


def test_series_appended_together_fold_in_different_calls() -> None:
    """A fold takes ≈ 0.1 ms: the drive's two command series (appended in one call) fold half a
    buffer apart, so no cycle carries both."""
    stats = SideStats()
    folded: dict[str, set[int]] = {"latency": set(), "release": set()}
    for i in range(3 * FOLD_SAMPLES):
        stats.latency_us.append(100.0)
        stats.release_to_command_us.append(200.0)
        if not stats.latency_us.buffered:
            folded["latency"].add(i)
        if not stats.release_to_command_us.buffered:
            folded["release"].add(i)
    assert len(folded["latency"]) == 3 and len(folded["release"]) == 3
    assert not folded["latency"] & folded["release"]
    assert percentiles(stats.release_to_command_us)["count"] == 3 * FOLD_SAMPLES


def test_the_cycle_budget_stays_bounded_and_sums_each_cycle_first() -> None:
    budget = CycleBudget(stride=1, fold_rows=64)
    ticks = iter(np.arange(0.0, 10.0, 1e-6).tolist())
    budget._clock = lambda: next(ticks)  # 1 µs a tick: parts of 1 µs, walls of 7 µs
    budget.end_cycle()
    sizes = set()
    for _cycle in range(5_000):
        for part in range(len(BUDGET_PARTS)):
            budget.lap(part)
        budget.end_cycle()
        assert len(budget._rows) < 64 * (len(BUDGET_PARTS) + 1)
        assert len(budget._columns) <= 10  # folded one a measured cycle
        sizes.add(sum(series.counts_len for series in budget.series.values()))
    assert sizes == {10 * 33_792}  # allocated with the budget, never again
    figures = budget.as_dict()
    assert figures["cycles_sampled"] == 5_000
    for name in BUDGET_PARTS:
        assert figures["parts_us"][name]["p50"] == pytest.approx(1.0, abs=1e-6)
    assert figures["cpu_us"]["p50"] == pytest.approx(5.0, abs=1e-6)
    assert figures["cpu_beyond_physics_us"]["p50"] == pytest.approx(4.0, abs=1e-6)
    assert figures["wall_us"]["p50"] == pytest.approx(7.0, abs=1e-6)
    assert figures["unattributed_us"]["p50"] == pytest.approx(1.0, abs=1e-6)


# ---- summary.json keeps its keys --------------------------------------------------------------
FIGURES = ["p50", "p99", "p99.9", "max", "count"]
BUDGET_FIGURES = ["p50", "p99", "mean", "min"]
BUDGET_KEYS = [
    "stride", "cycles_sampled", "parts_us", "cpu_us", "cpu_beyond_physics_us", "wall_us", "unattributed_us",
]  # fmt: skip


@pytest.mark.slow
def test_a_runs_summary_json_has_the_same_keys(tmp_path: Path) -> None:
    # Over Zenoh: both hosts' series; realtime: the drive's release lateness and work too.
    run = ("run", "paper", "--mode", "realtime", "--duration", "0.5", "--out", str(tmp_path), "--no-progress")
    result = run_fjr(*run, timeout=120)
    assert result.returncode == 0, result.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    series = {
        "latency_us": summary["latency_us"],
        "release_to_command_us": summary["release_to_command_us"],
        "feedback_age_us": summary["feedback_age_us"],
        "timing.release_lateness_us": summary["timing"]["release_lateness_us"],
        "timing.cycle_work_us": summary["timing"]["cycle_work_us"],
    }
    for name, figures in series.items():
        assert list(figures) == FIGURES, name
        assert figures["count"] > 0 and figures["p50"] <= figures["p99"] <= figures["max"], name
    assert summary["latency_us"]["count"] == summary["release_to_command_us"]["count"]
    for host in ("drive", "controller"):
        budget = summary["cycle_budget"][host]
        assert list(budget) == BUDGET_KEYS, host
        assert list(budget["parts_us"]) == list(BUDGET_PARTS)
        for figures in [*budget["parts_us"].values(), *(budget[k] for k in BUDGET_KEYS[3:])]:
            assert list(figures) == BUDGET_FIGURES
            assert figures["min"] <= figures["p50"] <= figures["p99"]


# ---- no one-day cap: the disk decides -------------------------------------------------------------
def test_a_scenario_longer_than_a_day_is_accepted(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "week.toml"
    text = (SCENARIO_DIR / "paper.toml").read_text()
    path.write_text(text.replace("duration_s = 20.0", "duration_s = 604800.0"))  # a week at 1 kHz
    scenario = load_scenario(path)
    assert scenario.timing.n_steps == 604_800_000
    assert paper(2 * 86_400.0).timing.duration_s == 172_800.0  # an override too
    needed = estimated_run_bytes(scenario)  # ≈ 1.6 TB of records: what a machine must have free
    assert needed == 604_800_000 * 2_600  # 2 600 B a cycle of 2 joints (measured: 2 575, folder.py)
    with pytest.raises(RunFolderError, match="MB free, the run needs about"):
        check_run_folder(tmp_path / "run", 10**18)  # the disk check stays: more than any disk

    class Roomy:  # a disk with room for the week
        free = needed + 2**21

    monkeypatch.setattr("bridge.results.folder.shutil.disk_usage", lambda _path: Roomy)
    check_run_folder(tmp_path / "run", needed)


def test_fjr_run_refuses_what_does_not_fit_on_the_disk(tmp_path: Path) -> None:
    # 10⁹ s at 1 kHz: ~1.7 PB of records. Refused by the disk check, before anything runs.
    result = run_fjr("run", "paper", "--duration", "1e9", "--out", str(tmp_path / "run"), "--no-progress")
    assert result.returncode == EXIT_CONFIG, result.stderr
    assert "MB free, the run needs about" in result.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "run" / "plant.csv").exists()
