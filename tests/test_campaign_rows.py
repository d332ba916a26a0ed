"""The campaign table's parts and their merge, read back by pandas; the shipped campaigns plan.

In process and fast: the merge of parts whose columns differ (a figure missing from a failed point,
an integer meeting a float), the ids ``--resume`` skips, a kept folder that travels in its row, and
every shipped campaign planned (validated) as ``fjr sweep`` would.
"""

from __future__ import annotations

import io
import tarfile
from pathlib import Path

import pandas as pd
import pytest

from bridge.campaign import rows
from bridge.campaign.plan import plan_campaign
from bridge.campaign.spec import load_campaign, shipped_campaigns
from bridge.campaign.worker import unpack_folder


def test_parts_with_different_columns_merge_into_one_table_pandas_reads(tmp_path: Path) -> None:
    table = rows.ResultTable(tmp_path, {"fjr.axes": '[{"key": "x", "scale": "linear"}]'})
    table.add({"point_id": "a", "x": 1, "tracking.rms_error_rad.1": 0.5, "verdict": "passed"})
    table.flush()
    table.add({"point_id": "b", "x": 2.5, "verdict": "crashed", "message": "signal 9"})  # no figure
    table.flush()
    assert rows.done_point_ids(tmp_path) == {"a", "b"}  # from the parts, before the merge
    table.finish()
    assert not (tmp_path / rows.PARTS).exists()
    frame = pd.read_parquet(tmp_path / rows.TABLE)
    assert list(frame["point_id"]) == ["a", "b"]
    assert list(frame["x"]) == [1.0, 2.5]  # the integer became a float
    column = frame["tracking.rms_error_rad.1"]
    assert column[0] == 0.5 and pd.isna(column[1])
    assert pd.isna(frame.loc[0, "message"]) and frame.loc[1, "message"] == "signal 9"
    # --resume: new rows are merged after the old ones; the metadata (the axes) is kept.
    again = rows.ResultTable(tmp_path)
    again.add({"point_id": "c", "x": 3, "verdict": "passed"})
    again.finish()
    import pyarrow.parquet as pq

    assert pq.read_schema(tmp_path / rows.TABLE).metadata[b"fjr.axes"].startswith(b"[{")
    assert list(pd.read_parquet(tmp_path / rows.TABLE)["point_id"]) == ["a", "b", "c"]
    assert rows.done_point_ids(tmp_path) == {"a", "b", "c"}


def test_a_part_cut_short_by_a_kill_is_not_a_finished_point(tmp_path: Path) -> None:
    table = rows.ResultTable(tmp_path)
    table.add({"point_id": "a", "verdict": "passed"})
    table.flush()
    (tmp_path / rows.PARTS / "part-000002.parquet").write_bytes(b"PAR1 cut short")
    assert rows.done_point_ids(tmp_path) == {"a"}


def test_flatten_keeps_every_scalar_and_numbers_per_joint_lists() -> None:
    summary = {"a": 1, "b": {"c": [0.5, None], "d": "x", "e": [{"f": 1}]}, "g": [], "h": True}
    assert rows.flatten(summary) == {"a": 1, "b.c.1": 0.5, "b.c.2": None, "b.d": "x", "h": True}


def test_a_kept_folder_travels_in_its_row_and_is_unpacked_once(tmp_path: Path) -> None:
    buffer = io.BytesIO()
    source = tmp_path / "src"
    source.mkdir()
    (source / "summary.json").write_text("{}")
    with tarfile.open(fileobj=buffer, mode="w:gz") as archive:
        archive.add(source, arcname=".")
    out = tmp_path / "campaign"
    assert unpack_folder(buffer.getvalue(), out, "p1") == out / "runs" / "p1"
    assert (out / "runs" / "p1" / "summary.json").read_text() == "{}"
    assert unpack_folder(buffer.getvalue(), out, "p1") is None  # a second attempt: the first stays


@pytest.mark.parametrize("name", shipped_campaigns())
def test_every_shipped_campaign_plans(name: str) -> None:
    plan = plan_campaign(load_campaign(name))
    assert plan.points and len({p.point_id for p in plan.points}) == len(plan.points)
    assert all("outputs.plots=false" in p.assignments for p in plan.points)
    if name == "ci-matrix":
        assert len(plan.points) == 18
        assert all("timing.sched_fifo_lockstep=false" in p.assignments for p in plan.points)
    if name == "plant-tolerance":
        assert len(plan.points) == 200
