"""A campaign's plots and JUnit, drawn from ``campaign.parquet`` alone (``fjr sweep --report DIR``).

The axes are in the table's own metadata (``fjr.axes``), so the table is all a report needs:

* one axis: the chosen figure against it — the median over seeds and repeats, the min–max band,
  points that did not pass marked (red ×) and points whose drives tripped (watchdog or over-range,
  orange ▲);
* two axes: a heat map of the figure's median, points that did not pass marked (×); a scatter
  coloured by the figure when the axes were sampled (too many distinct values for a grid);
* none or three and more: the figure's distribution (a histogram, failures counted) beside the
  figure against each axis.

The figure (``--figure COLUMN``) defaults to the worst joint's RMS tracking error, over the whole
run when the run is long enough for it, else over the first 5 s.
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path
from typing import Any
from xml.etree import ElementTree

import numpy as np

from bridge.campaign.rows import TABLE
from bridge.campaign.spec import CampaignError

PLOT = "campaign.png"
_DEFAULT_FIGURES = ("tracking.rms_error_rad", "tracking.rms_error_0_5s_rad", "tracking.max_error_0_5s_rad")


def read_table(out_dir: Path) -> tuple[dict[str, list[Any]], list[dict[str, Any]]]:
    """The table's columns (name -> values) and its axes (key, scale) from its metadata."""
    import pyarrow.parquet as pq

    path = out_dir / TABLE
    if not path.is_file():
        raise CampaignError(f"{out_dir}: no {TABLE} (fjr sweep writes it)")
    table = pq.read_table(path)
    meta = table.schema.metadata or {}
    axes = json.loads(meta.get(b"fjr.axes", b"[]"))
    return table.to_pydict(), axes


def _campaign_name(out_dir: Path) -> str:
    """The campaign file's name from the table's metadata, else the folder's."""
    import pyarrow.parquet as pq

    meta = pq.read_schema(out_dir / TABLE).metadata or {}
    source = meta.get(b"fjr.campaign", b"").decode()
    return Path(source).stem if source and source != "None" else out_dir.name


def figure_values(columns: dict[str, list[Any]], figure: str | None) -> tuple[str, np.ndarray]:
    """The figure per row (its name and values; NaN where a point has none): a column, or the worst
    joint of a per-joint figure (``tracking.rms_error_rad`` → max over ``.1``, ``.2``…)."""
    names = [figure] if figure else list(_DEFAULT_FIGURES)
    n = len(next(iter(columns.values()), []))
    for name in names:
        if name in columns:
            return name, _floats(columns[name])
        joints = sorted(k for k in columns if k.startswith(name + ".") and k[len(name) + 1 :].isdigit())
        if joints:
            stacked = np.vstack([_floats(columns[k]) for k in joints])
            with warnings.catch_warnings():  # a point with no value at all: NaN, said nowhere else
                warnings.simplefilter("ignore", RuntimeWarning)
                worst = np.nanmax(stacked, axis=0)
            if figure or not np.all(np.isnan(worst)):
                return f"{name} (worst joint)", worst
    if figure:
        raise CampaignError(f"--figure {figure!r}: no such column in the table")
    return "exit_code", _floats(columns.get("exit_code", [math.nan] * n))


def _floats(values: list[Any]) -> np.ndarray:
    def number(v: Any) -> float:
        return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan

    return np.array([number(v) for v in values], float)


def _axis_values(values: list[Any]) -> tuple[np.ndarray | None, list[str]]:
    """Numbers when every value is one (else None) and the values as labels."""
    labels = [_label(v) for v in values]
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        return np.array(values, float), labels
    return None, labels


def _label(value: Any, width: int = 28) -> str:
    """A short label: tables without their empty fields, cut at ``width`` characters."""

    def compact(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: compact(x) for k, x in v.items() if x is not None}
        if isinstance(v, list | tuple) or hasattr(v, "tolist"):
            return [compact(x) for x in (v.tolist() if hasattr(v, "tolist") else v)]
        return v

    table = isinstance(value, list | dict) or hasattr(value, "tolist")
    text = json.dumps(compact(value)) if table else str(value)
    return text if len(text) <= width else text[: width - 1] + "…"


def write_report(
    out_dir: Path, figure: str | None = None, junit: Path | None = None, skip_plots: bool = False
) -> list[Path]:
    """Draw ``campaign.png`` (and write ``junit``) from the table; returns the files written."""
    columns, axes = read_table(out_dir)
    written: list[Path] = []
    if junit is not None:
        junit.write_bytes(junit_xml(out_dir.name, columns, [axis["key"] for axis in axes]))
        written.append(junit)
    if not skip_plots and columns.get("point_id"):
        written.append(plot(out_dir, columns, axes, figure))
    return written


def plot(
    out_dir: Path, columns: dict[str, list[Any]], axes: list[dict[str, Any]], figure: str | None
) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    name, values = figure_values(columns, figure)
    failed = np.array([v != "passed" for v in columns["verdict"]])
    trips = _floats(columns.get("watchdog_trips", [0] * len(failed))) + _floats(
        columns.get("over_range_trips", [0] * len(failed))
    )
    tripped = np.nan_to_num(trips) > 0
    axes = [axis for axis in axes if axis["key"] in columns]
    title = f"{_campaign_name(out_dir)}: {len(failed)} points, {int(failed.sum())} did not pass"
    if len(axes) == 1:
        fig, ax = plt.subplots(figsize=(7, 4.5))
        _one_axis(ax, columns[axes[0]["key"]], axes[0], values, failed, tripped, name)
    elif len(axes) == 2:
        fig, ax = plt.subplots(figsize=(7, 5.5))
        _two_axes(fig, ax, columns, axes, values, failed, name)
    else:
        count = 1 + len(axes)
        ncols = min(4, count)
        nrows = math.ceil(count / ncols)
        fig, grid = plt.subplots(
            nrows, ncols, figsize=(4.2 * ncols, 3.8 * nrows), squeeze=False, layout="constrained"
        )
        panels = [ax for row in grid for ax in row]
        _distribution(panels[0], values, failed, name)
        for ax, axis in zip(panels[1:count], axes, strict=True):
            _one_axis(ax, columns[axis["key"]], axis, values, failed, tripped, name, band=False)
        for ax in panels[count:]:
            ax.set_visible(False)
    fig.suptitle(title)
    if fig.get_layout_engine() is None:
        fig.tight_layout()
    target = out_dir / PLOT
    fig.savefig(target, dpi=110)
    plt.close(fig)
    return target


def _one_axis(
    ax: Any,
    raw: list[Any],
    axis: dict[str, Any],
    values: np.ndarray,
    failed: np.ndarray,
    tripped: np.ndarray,
    name: str,
    band: bool = True,
) -> None:
    numbers, labels = _axis_values(raw)
    if numbers is None:  # categories, in first-seen order
        order = list(dict.fromkeys(labels))
        x = np.array([order.index(label) for label in labels], float)
        ax.set_xticks(range(len(order)), order, rotation=20, ha="right", fontsize="small")
        ax.margins(x=0.15)
    else:
        x = numbers
        if axis.get("scale") == "log":
            ax.set_xscale("log")
    if band:
        xs = np.unique(x)
        med, low, high = [], [], []
        for value in xs:
            chosen = values[(x == value) & ~np.isnan(values)]
            med.append(np.median(chosen) if chosen.size else np.nan)
            low.append(chosen.min() if chosen.size else np.nan)
            high.append(chosen.max() if chosen.size else np.nan)
        ax.fill_between(xs, low, high, alpha=0.25, label="min–max over seeds")
        ax.plot(xs, med, "o-", label="median")
    else:
        ax.plot(x[~failed], values[~failed], ".", alpha=0.6, label="passed")
    if tripped.any():
        ax.plot(x[tripped], values[tripped], "^", color="tab:orange", label="a drive tripped")
    if failed.any():
        shown = np.where(np.isnan(values), np.nanmin(values) if np.any(~np.isnan(values)) else 0, values)
        ax.plot(x[failed], shown[failed], "x", color="tab:red", label="did not pass")
    ax.set_xlabel(axis["key"])
    ax.set_ylabel(name)
    ax.ticklabel_format(axis="y", useOffset=False)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small")


def _two_axes(
    fig: Any,
    ax: Any,
    columns: dict[str, list[Any]],
    axes: list[dict[str, Any]],
    values: np.ndarray,
    failed: np.ndarray,
    name: str,
) -> None:
    first, second = (columns[axis["key"]] for axis in axes)
    _, labels_x = _axis_values(first)
    _, labels_y = _axis_values(second)
    order_x = list(dict.fromkeys(labels_x))
    order_y = list(dict.fromkeys(labels_y))
    if len(order_x) <= 30 and len(order_y) <= 30:
        order_x = _sorted_labels(order_x, first, labels_x)
        order_y = _sorted_labels(order_y, second, labels_y)
        grid = np.full((len(order_y), len(order_x)), np.nan)
        for i, ly in enumerate(order_y):
            for j, lx in enumerate(order_x):
                cell = zip(values, labels_x, labels_y, strict=True)
                chosen = [v for v, a, b in cell if a == lx and b == ly and not math.isnan(v)]
                if chosen:
                    grid[i, j] = float(np.median(chosen))
        image = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis")
        ax.set_xticks(range(len(order_x)), order_x, rotation=30, ha="right")
        ax.set_yticks(range(len(order_y)), order_y)
        for a, b, bad in zip(labels_x, labels_y, failed, strict=True):
            if bad:
                ax.plot(order_x.index(a), order_y.index(b), "x", color="tab:red", markersize=12, mew=2)
    else:
        x, _ = _axis_values(first)
        y, _ = _axis_values(second)
        image = ax.scatter(x, y, c=values, cmap="viridis")
        ax.plot(np.asarray(x)[failed], np.asarray(y)[failed], "x", color="tab:red")
    fig.colorbar(image, ax=ax, label=name)
    ax.set_xlabel(axes[0]["key"])
    ax.set_ylabel(axes[1]["key"])


def _sorted_labels(order: list[str], raw: list[Any], labels: list[str]) -> list[str]:
    numbers, _ = _axis_values(raw)
    if numbers is None:
        return order
    by_label = dict(zip(labels, numbers, strict=True))
    return sorted(order, key=lambda label: by_label[label])


def _distribution(ax: Any, values: np.ndarray, failed: np.ndarray, name: str) -> None:
    finite = values[~np.isnan(values)]
    if finite.size:
        ax.hist(finite, bins=min(40, max(5, finite.size // 5)))
    ax.set_xlabel(name)
    ax.set_ylabel("points")
    ax.set_title(f"{int(failed.sum())} of {failed.size} did not pass", fontsize="small")


def junit_xml(suite: str, columns: dict[str, list[Any]], axis_keys: list[str]) -> bytes:
    """One ``<testcase>`` per point (named by its axis values and repeat), a ``<failure>`` for each
    that did not pass carrying its verdict line."""
    n = len(columns.get("point_id", []))
    verdicts = columns.get("verdict", [])
    failures = sum(1 for v in verdicts if v == "failed")
    errors = sum(1 for v in verdicts if v not in ("passed", "failed"))
    walls = _floats(columns.get("wall_s", [0.0] * n))
    suites = ElementTree.Element(
        "testsuites", {"name": "fjr sweep", "tests": str(n), "failures": str(failures), "errors": str(errors)}
    )
    element = ElementTree.SubElement(
        suites,
        "testsuite",
        {
            "name": suite,
            "tests": str(n),
            "failures": str(failures),
            "errors": str(errors),
            "skipped": "0",
            "time": f"{np.nansum(walls):.3f}",
        },
    )
    for i in range(n):
        parts = [f"{key}={columns[key][i]}" for key in axis_keys if key in columns]
        if "repeat" in columns:
            parts.append(f"repeat={columns['repeat'][i]}")
        name = f"point {columns['point_id'][i]}" + (f" [{', '.join(parts)}]" if parts else "")
        time_s = 0.0 if math.isnan(walls[i]) else walls[i]
        case = ElementTree.SubElement(
            element, "testcase", {"classname": f"fjr.sweep.{suite}", "name": name, "time": f"{time_s:.3f}"}
        )
        verdict = verdicts[i]
        if verdict != "passed":
            tag = "failure" if verdict == "failed" else "error"
            code, meaning = columns["exit_code"][i], columns["exit_meaning"][i]
            message = f"{verdict}: exit {code} ({meaning}): {columns['message'][i]}"
            failure = ElementTree.SubElement(case, tag, {"message": message, "type": verdict})
            failure.text = f"rerun: {columns.get('rerun', [''] * n)[i]}"
    return ElementTree.tostring(suites, encoding="utf-8", xml_declaration=True)
