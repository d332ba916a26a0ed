"""Figures of a run: tracking metrics on the simulation time base, the one percentile definition,
and the bounded-memory series (:class:`SampleHistogram`) the hosts keep their latencies and cycle
times in.

The definitions are the public ones of ``summary.json`` and ``metrics.json`` (docs/results.md):
the tracking error is the true error e = q − q_d (not the compensated error v₁ the paper's theorem
bounds), windows are half-open in simulation time, and "saturated" means the drive clamped the
command of at least one joint in that control step.
"""

from __future__ import annotations

import math
from array import array
from typing import Any

import numpy as np
from hdrh.histogram import HdrHistogram

from bridge.results.records import ColumnRecorder

SETTLE_TIME_S = 5.0
TRANSIENT_TIME_S = 1.0


def _rms(values: np.ndarray) -> list[float]:
    if values.shape[0] == 0:
        return [math.nan] * values.shape[1]
    return np.sqrt(np.mean(values**2, axis=0)).tolist()


def _max_abs(values: np.ndarray) -> list[float]:
    if values.shape[0] == 0:
        return [math.nan] * values.shape[1]
    return np.max(np.abs(values), axis=0).tolist()


def tracking_metrics(
    t: np.ndarray,
    q: np.ndarray,
    q_d: np.ndarray,
    tau_cmd: np.ndarray,
    saturated: np.ndarray,
    settle_time_s: float = SETTLE_TIME_S,
    transient_time_s: float = TRANSIENT_TIME_S,
) -> dict[str, Any]:
    """Per-joint tracking figures: arrays are (n_steps,) for t and (n_steps, n_joint) otherwise."""
    t = np.asarray(t, dtype=float)
    error = np.asarray(q, dtype=float) - np.asarray(q_d, dtype=float)
    tau_cmd = np.asarray(tau_cmd, dtype=float)
    early = t < settle_time_s
    late = ~early
    after_transient = t >= transient_time_s
    any_saturated = np.any(np.asarray(saturated, dtype=bool), axis=1) if len(t) else np.zeros(0, bool)
    return {
        "rms_error_rad": _rms(error[late]),
        "max_error_after_5s_rad": _max_abs(error[late]),
        "rms_error_0_5s_rad": _rms(error[early]),
        "max_error_0_5s_rad": _max_abs(error[early]),
        "max_abs_torque_after_1s_nm": _max_abs(tau_cmd[after_transient]),
        "saturated_fraction": float(np.mean(any_saturated)) if len(t) else math.nan,
        "finite": bool(np.all(np.isfinite(error))),
        "duration_s": float(t[-1] - t[0]) if len(t) else 0.0,
        "steps": len(t),
    }


def percentile(values: list[float] | np.ndarray, p: float) -> float:
    """The nearest-rank p-th percentile: the smallest sample with at least p % of samples at or below it.

    Always a value that was observed (a p99 latency is a latency some frame had), the definition of
    every percentile this project reports (docs/results.md). ``values`` must not be empty.
    """
    ordered = np.sort(np.asarray(values, dtype=float))
    rank = max(1, math.ceil(p / 100.0 * len(ordered)))
    return float(ordered[rank - 1])


def percentiles(values: SampleHistogram | list[float] | np.ndarray) -> dict[str, float | int | None]:
    """p50, p99, p99.9 (nearest rank), max and count of ``values``; None figures when there are none.

    Exact for a list or an array; for a :class:`SampleHistogram` (every long series a host keeps)
    the percentiles are within its stated bound, max and count exact (docs/results.md).
    """
    if isinstance(values, SampleHistogram):
        figures = values.figures((50, 99, 99.9))
        return {name: figures[name] for name in ("p50", "p99", "p99.9", "max", "count")}
    if len(values) == 0:
        return {"p50": None, "p99": None, "p99.9": None, "max": None, "count": 0}
    return {
        "p50": percentile(values, 50),
        "p99": percentile(values, 99),
        "p99.9": percentile(values, 99.9),
        "max": float(np.max(values)),
        "count": len(values),
    }


# ---- bounded-memory percentiles of a long series ------------------------------------------------
#: A series' samples (µs) are recorded as whole nanoseconds (µs × 1000, rounded to nearest) ...
NS_PER_US = 1000.0
#: ... in an HdrHistogram (PyPI ``hdrhistogram``) keeping 3 significant decimal digits: 2048
#: sub-buckets, so a bucket is 1 ns wide below 2.048 µs and at most 1/1024 of its values above.
SIGNIFICANT_DIGITS = 3
#: The largest magnitude told apart: one hour. A sample beyond it (a latency that long would have
#: ended the run long before) counts as one hour for the percentiles; max and min stay exact.
HIGHEST_NS = 3_600_000_000_000
#: Samples gathered in the series' buffer before they are folded into the histogram in one batch.
FOLD_SAMPLES = 4096

# HdrHistogram's layout for lowest trackable value 1 ns (unit magnitude 0) and 3 digits, as
# hdrh.histogram.HdrHistogram computes it (tested against it): sub-bucket count 2^11 ≥ 2·10³.
_HALF_MAGNITUDE = math.ceil(math.log2(2 * 10**SIGNIFICANT_DIGITS)) - 1
_HALF_COUNT = 1 << _HALF_MAGNITUDE
_SUB_BUCKET_MASK = (2 << _HALF_MAGNITUDE) - 1


def _counts_index(ns: np.ndarray) -> np.ndarray:
    """HdrHistogram's counts index of each value ≥ 0 (``HdrHistogram._counts_index_for``, vectorised);
    ``ns`` integers, as int64 or as integral float64.

    Its bucket is the bit length of ``value | sub-bucket mask`` less 11, i.e. that of
    ``max(value, mask)``: read off the float64 exponent (exact for integers below 2^53).
    """
    exponent = np.maximum(ns, float(_SUB_BUCKET_MASK)).view(np.int64) >> 52
    bucket = exponent - (1022 + _HALF_MAGNITUDE + 1)
    # ((bucket + 1) << half magnitude) + (value >> bucket) - half count, the first two folded
    return (bucket << _HALF_MAGNITUDE) + (ns.astype(np.int64) >> bucket)


def _lowest_ns(index: int) -> int:
    """The smallest value of counts index ``index`` (``HdrHistogram.get_value_from_index``)."""
    bucket = (index >> _HALF_MAGNITUDE) - 1
    sub_bucket = (index & (_HALF_COUNT - 1)) + _HALF_COUNT
    if bucket < 0:
        sub_bucket -= _HALF_COUNT
        bucket = 0
    return sub_bucket << bucket


def _highest_ns(index: int) -> int:
    """The largest value of counts index ``index`` (``get_highest_equivalent_value``)."""
    return _lowest_ns(index) + (1 << max(0, (index >> _HALF_MAGNITUDE) - 1)) - 1


class _Hdr:
    """One HdrHistogram (PyPI ``hdrhistogram``; ns, 3 digits) and its counters seen by numpy."""

    __slots__ = ("counts", "hdr")

    def __init__(self) -> None:
        self.hdr = HdrHistogram(1, HIGHEST_NS, SIGNIFICANT_DIGITS)
        # Its uint64 counters, sharing their memory, seen as int64 (as np.bincount counts): a count
        # never comes near 2^63.
        self.counts = np.ctypeslib.as_array(self.hdr.counts).view(np.int64)

    def add(self, indices: np.ndarray, count: int, low_ns: int, high_ns: int) -> None:
        """A block's samples (their counts indices), keeping the histogram's own total, min and
        max right (so that ``hdr.encode()`` and ``HdrHistogram.decode`` carry it whole)."""
        np.add.at(self.counts, indices, 1)
        hdr = self.hdr
        hdr.total_count += count
        hdr.min_value = min(hdr.min_value, low_ns)
        hdr.max_value = max(hdr.max_value, high_ns)


class _Block:
    """One batch of samples, quantised: the HdrHistogram counts index of each value ≥ 0 and of the
    magnitude of each < 0 (each side with its count and magnitude range in ns), and the batch's
    exact count, sum, min and max."""

    __slots__ = ("clipped", "count", "high", "low", "negative", "non_finite", "positive", "total")

    def __init__(self, values: np.ndarray) -> None:
        #: (counts indices, count, smallest ns, largest ns) of the values ≥ 0 / magnitudes of < 0
        self.positive: tuple[np.ndarray, int, int, int] | None = None
        self.negative: tuple[np.ndarray, int, int, int] | None = None
        self.clipped = self.non_finite = 0
        total = float(values.sum())
        if not math.isfinite(total):  # (a finite sum: every sample finite)
            finite = np.isfinite(values)
            self.non_finite = int(values.size - np.count_nonzero(finite))
            values = values[finite]
            total = float(values.sum())
        self.count = int(values.size)
        if not self.count:
            self.total, self.low, self.high = 0.0, math.inf, -math.inf
            return
        self.total = total
        low, high = self.low, self.high = float(values.min()), float(values.max())
        ns = values * NS_PER_US
        np.rint(ns, out=ns)  # whole ns, as integral floats
        # Rounding is monotone: the rounded extremes are the extremes rounded (round: half to even).
        low_ns, high_ns = round(low * NS_PER_US), round(high * NS_PER_US)
        if max(-low_ns, high_ns) > HIGHEST_NS:
            self.clipped = int(np.count_nonzero(np.abs(ns) > HIGHEST_NS))
            np.clip(ns, -HIGHEST_NS, HIGHEST_NS, out=ns)
            low_ns, high_ns = max(low_ns, -HIGHEST_NS), min(high_ns, HIGHEST_NS)
        if low_ns < 0:
            below = ns < 0
            magnitudes = -ns[below]
            self.negative = (_counts_index(magnitudes), int(magnitudes.size), int(magnitudes.min()), -low_ns)
            ns = ns[~below]
            low_ns = int(ns.min()) if ns.size else 0
        if ns.size:
            self.positive = (_counts_index(ns), int(ns.size), low_ns, high_ns)


def _cumulative(side: _Hdr | None, pending: tuple[np.ndarray, int, int, int] | None) -> np.ndarray:
    """Cumulative counts of a histogram and a pending block's together (empty: neither)."""
    if side is None and pending is None:
        return np.zeros(0, dtype=np.int64)
    if side is None:
        return np.cumsum(np.bincount(pending[0]))
    counts = side.counts.copy()
    if pending is not None:
        np.add.at(counts, pending[0], 1)
    return np.cumsum(counts)


class SampleHistogram:
    """A series of µs samples (a latency per frame, a time per cycle) in bounded memory.

    :meth:`append` is an ``array("d")`` append and a length check in a Python method (≈ 0.1 µs more
    than the bare append on these machines; HdrHistogram's own ``record_value`` costs ≈ 2 µs): samples
    gather in a buffer of :data:`FOLD_SAMPLES` and are then folded, in one numpy batch, into an
    HdrHistogram (PyPI ``hdrhistogram``) of whole nanoseconds with 3 significant digits. Memory is
    that buffer and the histogram (≈ 270 kB, allocated with the series), however long the run.
    Values below zero go to a second histogram of their magnitudes (allocated when the first one
    comes), so a series that can be negative (a release lateness) is summarised as it is.

    The figures (:func:`percentiles`, :meth:`figures`) are nearest-rank percentiles as
    :func:`percentile` defines them: the rank counted exactly, the value the top of the rank's
    histogram bucket. Each is at most 1/1024 (< 0.1 %) of its magnitude above the exact
    nearest-rank value (at most 0.5 ns below 2.048 µs) and at most 0.5 ns below it (the rounding to
    whole ns), and never outside the exact min and max, which are kept apart as floats, as is the
    sum for the mean (of the samples themselves, not of their buckets). NaN and infinite samples
    are counted in :attr:`non_finite` and left out.

    Reading the figures never changes the series: a gateway's status can read them while its
    forwarding thread appends.
    """

    __slots__ = (
        "_buffer",
        "_count",
        "_high",
        "_low",
        "_negative",
        "_positive",
        "_total",
        "clipped",
        "fold_at",
        "fold_every",
        "non_finite",
    )

    def __init__(self, fold_at: int = FOLD_SAMPLES, first_fold_at: int | None = None) -> None:
        """``first_fold_at``: fold the first time after that many samples (then every ``fold_at``),
        so that two series appended together fold in different calls."""
        self.fold_every = fold_at
        self.fold_at = fold_at if first_fold_at is None else first_fold_at
        self._buffer = array("d")  # 8 bytes a sample, at most fold_at of them
        # The folded samples ≥ 0 (ns), allocated now (≈ 0.1 ms: not inside a cycle, at a first fold);
        # the magnitudes of those < 0 when the first one comes.
        self._positive = _Hdr()
        self._negative: _Hdr | None = None
        self._count = 0  # folded (finite) samples
        self._total = 0.0
        self._low = math.inf
        self._high = -math.inf
        self.clipped = 0  # samples of more than HIGHEST_NS in magnitude (counted at it)
        self.non_finite = 0  # NaN or infinite samples (left out)

    def append(self, value: float) -> None:
        """One sample (µs)."""
        buffer = self._buffer
        buffer.append(value)
        if len(buffer) >= self.fold_at:
            self.fold()

    def extend(self, values: Any) -> None:
        """Several samples (µs): any iterable of floats."""
        buffer = self._buffer
        buffer.extend(values)
        if len(buffer) >= self.fold_at:
            self.fold()

    def __len__(self) -> int:
        """How many samples were given (the non-finite ones among the last unfolded included)."""
        return self._count + len(self._buffer)

    @property
    def buffered(self) -> int:
        """Samples in the buffer, not folded yet (at most ``fold_at``, after :meth:`extend` a batch more)."""
        return len(self._buffer)

    def fold(self) -> None:
        """Fold the buffered samples into the histogram now (:meth:`append` does it when full)."""
        buffer = self._buffer
        if not buffer:
            return
        values = np.array(buffer, dtype=np.float64)  # a copy: the buffer is exported only for it
        del buffer[:]
        self.fold_at = self.fold_every
        self.record_block(values)

    def record_block(self, values: np.ndarray) -> None:
        """A batch of samples (µs) straight into the histogram, bypassing the buffer."""
        block = _Block(np.asarray(values, dtype=np.float64))
        self.non_finite += block.non_finite
        if not block.count:
            return
        self.clipped += block.clipped
        self._count += block.count
        self._total += block.total
        self._low = min(self._low, block.low)
        self._high = max(self._high, block.high)
        if block.positive is not None:
            self._positive.add(*block.positive)
        if block.negative is not None:
            if self._negative is None:
                self._negative = _Hdr()
            self._negative.add(*block.negative)

    def hdr_histograms(self) -> tuple[Any, Any]:
        """The folded samples as HdrHistograms (ns): of those ≥ 0 and of the magnitudes of those
        < 0 (None until one comes); e.g. ``.encode()`` for HdrHistogram's compressed,
        mergeable form."""
        return tuple(None if side is None else side.hdr for side in (self._positive, self._negative))

    @property
    def counts_len(self) -> int:
        """Counters allocated, both histograms together: fixed (doubled once, by a first negative)."""
        return sum(side.counts.size for side in (self._positive, self._negative) if side is not None)

    def figures(self, ps: tuple[float, ...] = (50.0, 99.0)) -> dict[str, Any]:
        """``count``, ``mean``, ``min``, ``max`` (exact) and the nearest-rank percentile of each of
        ``ps`` (keys ``p50``, ``p99``, ``p99.9`` …), as bounded above; None figures when empty."""
        names = [f"p{p:g}" for p in ps]
        pending = np.array(array("d", self._buffer), dtype=np.float64)  # a private copy
        block = _Block(pending) if pending.size else None
        count, total, low, high = self._count, self._total, self._low, self._high
        if block is not None and block.count:
            count += block.count
            total += block.total
            low, high = min(low, block.low), max(high, block.high)
        if not count:
            return {"count": 0, "mean": None, "min": None, "max": None, **dict.fromkeys(names)}
        positive = _cumulative(self._positive, block.positive if block else None)
        negative = _cumulative(self._negative, block.negative if block else None)
        n_negative = int(negative[-1]) if negative.size else 0
        result: dict[str, Any] = {"count": count, "mean": total / count, "min": low, "max": high}
        for name, p in zip(names, ps, strict=True):
            rank = max(1, math.ceil(p / 100.0 * count))
            if rank <= n_negative:
                # In signed order the negatives come first, largest magnitude first: the rank-th
                # smallest sample has the (n_negative - rank + 1)-th smallest magnitude, and its
                # bucket's smallest magnitude is the signed top of the bucket.
                index = int(np.searchsorted(negative, n_negative - rank + 1))
                value = -_lowest_ns(min(index, negative.size - 1)) / NS_PER_US
            else:
                index = int(np.searchsorted(positive, rank - n_negative))
                value = _highest_ns(min(index, positive.size - 1)) / NS_PER_US
            result[name] = min(high, max(low, value))
        return result


def join_on_cycle(
    drive_record: ColumnRecorder, controller_record: ColumnRecorder
) -> tuple[np.ndarray, np.ndarray]:
    """Row indices of the cycles k both hosts recorded: (drive rows, controller rows), in k order."""
    k_drive = drive_record.column("k").astype(int)
    k_ctrl = controller_record.column("k").astype(int)
    _common, i_drive, i_ctrl = np.intersect1d(k_drive, k_ctrl, return_indices=True)
    return i_drive, i_ctrl


def merged_tracking(drive_record: ColumnRecorder, controller_record: ColumnRecorder) -> dict[str, Any]:
    """Tracking figures from the drive's plant record and the controller's reference, joined on k."""
    i_drive, i_ctrl = join_on_cycle(drive_record, controller_record)
    q = drive_record.columns_matching("q")[i_drive]
    q_d = controller_record.columns_matching("q_d")[i_ctrl]
    tau = drive_record.columns_matching("tau_cmd")[i_drive]
    tau = np.where(np.isnan(tau), 0.0, tau)
    saturated = drive_record.columns_matching("saturated")[i_drive] > 0.5
    t = drive_record.column("t")[i_drive]
    return tracking_metrics(t, q, q_d, tau, saturated)
