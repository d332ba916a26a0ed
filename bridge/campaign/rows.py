"""A campaign's results table: one row per point, streamed to Parquet (pyarrow) as points finish.

A row is the point's outcome (``exit_code``, ``verdict``, ``exit_meaning``, ``message``), where it
ran, and every scalar of its summary.json flattened with dots, per-joint lists as ``.1``, ``.2``
(``tracking.rms_error_rad.1``, ``frames.command.lost``).

Rows are written in parts (``campaign.parts/part-NNNNNN.parquet``, every :data:`BATCH_ROWS` rows or
:data:`BATCH_S` seconds), so a client killed mid-campaign loses at most one batch and ``--resume``
finds every point already done. At the end (and after a Ctrl-C) the parts and any earlier table are
merged into ``campaign.parquet`` — one part in memory at a time, columns unified (a figure that is
missing from a point is null there; an integer column that meets a float becomes float).
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bridge.hosts.report import EXIT_MEANINGS

if TYPE_CHECKING:
    import pyarrow as pa

# pyarrow is imported where it is used: its import starts threads, and the client forks the
# point runners (bridge.campaign.guard.start_zygotes) before anything may have.

BATCH_ROWS = 500
BATCH_S = 10.0
TABLE = "campaign.parquet"
PARTS = "campaign.parts"
#: A point's verdict, from how it ended.
VERDICTS = ("passed", "failed", "timeout", "crashed", "error")
#: Exit codes of a point that did not end by itself (shell conventions): killed at its timeout
#: (``timeout``'s 124), killed by a signal (128 + the signal), its own code raised (1, internal error).
EXIT_TIMEOUT = 124
EXIT_RAISED = 1
#: Columns that depend on the wall clock, the host or the process (not on the simulation): two
#: runs of the same lockstep campaign agree on every other column.
WALL_DEPENDENT_PREFIXES = (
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
)


def flatten(summary: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Every scalar of ``summary`` by its dotted path; lists of scalars as ``.1``, ``.2`` …"""
    flat: dict[str, Any] = {}
    for key, value in summary.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flatten(value, f"{name}."))
        elif isinstance(value, list | tuple):
            if all(_is_scalar(item) for item in value):
                flat.update({f"{name}.{i}": item for i, item in enumerate(value, start=1)})
        elif _is_scalar(value):
            flat[name] = value
    return flat


def _is_scalar(value: Any) -> bool:
    return value is None or isinstance(value, bool | int | float | str)


def outcome_row(outcome: dict[str, Any]) -> dict[str, Any]:
    """The row of one point from the guard's outcome (see bridge.campaign.guard)."""
    kind = outcome["kind"]
    summary = outcome.get("summary") or {}
    if kind == "ran":
        code = int(outcome["exit_code"])
        verdict = "passed" if code == 0 else "failed"
    elif kind == "timeout":
        code, verdict = EXIT_TIMEOUT, "timeout"
    elif kind == "crashed":
        code, verdict = 128 + int(outcome["signal"]) if "signal" in outcome else 1, "crashed"
    else:
        code, verdict = EXIT_RAISED, "error"
    meaning = {
        "timeout": "timed out",
        "crashed": "crashed",
        "error": "raised",
    }.get(verdict, EXIT_MEANINGS.get(code, "error"))
    row: dict[str, Any] = {
        "exit_code": code,
        "verdict": verdict,
        "exit_meaning": meaning,
        "message": outcome.get("message", ""),
        "wall_s": outcome.get("wall_s"),
        "cpu_s": outcome.get("cpu_s"),
    }
    for key, value in flatten(summary).items():
        row.setdefault(key, value)
    return row


def _column(values: list[Any]) -> pa.Array:
    import pyarrow as pa

    try:
        return pa.array(values)
    except (pa.ArrowInvalid, pa.ArrowTypeError):  # mixed kinds (rare): kept, as text
        return pa.array([None if v is None else str(v) for v in values], pa.string())


def to_table(rows: list[dict[str, Any]]) -> pa.Table:
    """Rows (dicts that need not share keys) as one table, columns in first-seen order."""
    import pyarrow as pa

    names: dict[str, None] = {}
    for row in rows:
        names.update(dict.fromkeys(row))
    return pa.table({name: _column([row.get(name) for row in rows]) for name in names})


class ResultTable:
    """The rows of one campaign folder, written as they come (see the module's docstring)."""

    def __init__(self, out_dir: Path, metadata: dict[str, str] | None = None) -> None:
        self.out_dir = out_dir
        self.metadata = metadata
        self.parts = out_dir / PARTS
        self.parts.mkdir(parents=True, exist_ok=True)
        self._rows: list[dict[str, Any]] = []
        self._last_flush = time.monotonic()
        numbers = (int(p.stem.split("-")[1]) for p in self.parts.glob("part-*.parquet"))
        self._next = 1 + max(numbers, default=0)

    def add(self, row: dict[str, Any]) -> None:
        self._rows.append(row)
        if len(self._rows) >= BATCH_ROWS or time.monotonic() - self._last_flush >= BATCH_S:
            self.flush()

    def flush(self) -> None:
        """Write the rows held as one part (atomically: a part is complete or absent)."""
        import pyarrow.parquet as pq

        self._last_flush = time.monotonic()
        if not self._rows:
            return
        target = self.parts / f"part-{self._next:06d}.parquet"
        scratch = target.with_suffix(".tmp")
        pq.write_table(to_table(self._rows), scratch)
        os.replace(scratch, target)
        self._next += 1
        self._rows.clear()

    def finish(self) -> Path:
        """Flush, then merge the earlier table and every part into ``campaign.parquet``."""
        self.flush()
        return merge_parts(self.out_dir, self.metadata)


def _sources(out_dir: Path) -> list[Path]:
    table = out_dir / TABLE
    parts = sorted((out_dir / PARTS).glob("part-*.parquet"))
    return ([table] if table.is_file() else []) + parts


def merge_parts(out_dir: Path, metadata: dict[str, str] | None = None) -> Path:
    """``campaign.parquet`` from the table and parts there (the parts are then removed);
    ``metadata`` goes into its schema (else the earlier table's is kept)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    sources = _sources(out_dir)
    target = out_dir / TABLE
    parts = [path for path in sources if path != target]
    if not parts and (target.is_file() or not sources):
        return target
    schemas = [pq.read_schema(path) for path in sources]
    kept = (schemas[0].metadata or {}) if target.is_file() else {}
    schema = pa.unify_schemas([s.remove_metadata() for s in schemas], promote_options="permissive")
    schema = schema.with_metadata({**kept, **(metadata or {})})
    scratch = out_dir / f".{TABLE}.tmp"
    with pq.ParquetWriter(scratch, schema) as writer:
        for path in sources:
            writer.write_table(_conform(pq.read_table(path), schema))
    os.replace(scratch, target)
    for path in parts:
        with contextlib.suppress(OSError):
            path.unlink()
    with contextlib.suppress(OSError):
        (out_dir / PARTS).rmdir()
    return target


def _conform(table: pa.Table, schema: pa.Schema) -> pa.Table:
    import pyarrow as pa

    columns = []
    for field in schema:
        if field.name in table.column_names:
            column = table.column(field.name)
            columns.append(column if column.type == field.type else column.cast(field.type))
        else:
            columns.append(pa.nulls(len(table), field.type))
    return pa.Table.from_arrays(columns, schema=schema.remove_metadata()).replace_schema_metadata(
        schema.metadata
    )


def done_point_ids(out_dir: Path) -> set[str]:
    """The ids of the points already in the table or its parts (what ``--resume`` skips)."""
    sources = _sources(out_dir)
    if not sources:
        return set()  # (without importing pyarrow: see the module's comment on threads)
    import pyarrow.parquet as pq

    ids: set[str] = set()
    for path in sources:
        with contextlib.suppress(Exception):  # a part cut short by a kill is not a finished point
            ids.update(pq.read_table(path, columns=["point_id"]).column("point_id").to_pylist())
    return ids


def finite(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
