"""The labels view: queries joined with stage 2 (``qgmg.records.labels_view``)."""

from __future__ import annotations

import pyarrow as pa
import pytest
from store_helpers import new_run, queries_run, stage2_row

from qgmg.records import labels_view
from qgmg.store import Run, StoreError


@pytest.fixture
def run(tmp_path) -> Run:
    return new_run(tmp_path)


def test_labels_view_joins_queries_with_omega_star(run):
    queries_run(run)
    view = labels_view(run)
    rows = {r["query_id"]: r for r in view.to_pylist()}
    assert set(rows) == {"t0-1", "t1-0"}
    assert rows["t0-1"]["omega_star"] == [0] * 8 and rows["t1-0"]["omega_star"] == [1] * 8
    assert rows["t0-1"]["array_shard"] == "t0" and "c_star" in rows["t0-1"]
    assert view.schema.field("omega_star").type == pa.list_(pa.int8())
    run.write_rows("stage2", "again", [stage2_row(8, query_id="t0-1")])
    with pytest.raises(StoreError, match="more than one row for query_id 't0-1'"):
        labels_view(run)
