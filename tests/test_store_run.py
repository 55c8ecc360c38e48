"""Run's reads and writes: round trips of every table and group, files by path, filters, clear."""

from __future__ import annotations

import json
import os
import uuid

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from store_helpers import (
    FREE_DIMS,
    SCHEMA,
    new_run,
    queries_run,
    sample_arrays,
    sample_rows,
    tiny_config,
)

from qgmg.store import SCHEMA_VERSION, Run, StoreError
from qgmg.store.schema import types_match


@pytest.fixture
def run(tmp_path) -> Run:
    return new_run(tmp_path)


@pytest.mark.parametrize("table", list(SCHEMA.tables))
def test_every_table_round_trips(run, table):
    rows = sample_rows(table, 5, run.dims, seed=1)
    rec = run.write_rows(table, "s0", rows[:3])
    run.write_rows(
        table, "s1", pa.Table.from_pylist(rows[3:], schema=SCHEMA.table(table).arrow_schema())
    )
    assert rec.rows == 3 and rec.path == f"{table}/s0.{rec.commit}.parquet"
    back = run.read_table(table)
    assert back.schema.equals(SCHEMA.table(table).arrow_schema(), check_metadata=False)
    assert back.to_pylist() == rows
    meta = pq.read_schema(run.path(rec.path)).metadata
    assert meta[b"qgmg.schema_version"] == b"4" and meta[b"qgmg.shard_id"] == b"s0"
    assert run.rows(table) == 5 and run.committed(table, "table") == {"s0", "s1"}


@pytest.mark.parametrize("group", list(SCHEMA.groups))
def test_every_array_group_round_trips(run, group):
    arrays = sample_arrays(group, run.dims, seed=2)
    rec = run.write_arrays(group, "a0", arrays)
    assert rec.rows == FREE_DIMS["N"] and rec.path == f"{group}/a0.{rec.commit}.zarr"
    back = run.read_arrays(group, "a0")
    assert set(back) == set(arrays)
    for name, arr in arrays.items():
        assert back[name].dtype == arr.dtype and np.array_equal(back[name], arr), name
    group_meta = json.loads(open(run.path(f"{rec.path}/zarr.json")).read())
    assert group_meta["attributes"]["qgmg.schema_version"] == SCHEMA_VERSION
    assert group_meta["zarr_format"] == 3


def test_arrays_are_compressed_and_chunked_along_samples(tmp_path):
    cfg = tiny_config()
    cfg["store"]["chunk_bytes"] = 4096
    run = Run.create(str(tmp_path / "r"), cfg, seed=0)
    arrays = sample_arrays("queries", run.dims, n=100)
    arrays["s1_pos"] = np.zeros_like(arrays["s1_pos"])  # compressible
    rec = run.write_arrays("queries", "a0", arrays)
    meta = json.loads(open(run.path(f"{rec.path}/s1_pos/zarr.json")).read())
    rows = 4096 // (7 * 3 * 4)  # samples per ~4 KiB chunk of float32 (P=7, 3)
    assert meta["chunk_grid"]["configuration"]["chunk_shape"] == [rows, 7, 3]
    assert any(c["name"] == "zstd" for c in meta["codecs"])
    assert rec.bytes < sum(a.nbytes for a in arrays.values())


def test_types_survive_duckdb(run):
    duckdb = pytest.importorskip("duckdb")
    con = duckdb.connect()
    for table in SCHEMA.tables:
        run.write_rows(table, "s0", sample_rows(table, 4, run.dims))
        con.register(table, run.dataset(table))
        out = con.sql(f"SELECT * FROM {table}").to_arrow_table()
        for f in SCHEMA.table(table).arrow_schema():
            assert types_match(out.schema.field(f.name).type, f.type), (table, f.name)
        assert out.to_pylist() == run.read_table(table).to_pylist()


def test_fsspec_uri_round_trips(tmp_path):
    uri = f"memory://qgmg-test-{uuid.uuid4().hex}/run"
    run = Run.create(uri, tiny_config(), seed=1)
    rows = sample_rows("eval", 3, run.dims)
    run.write_rows("eval", "e0", rows)
    arrays = sample_arrays("trajectories", run.dims)
    run.write_arrays("trajectories", "t0", arrays)
    again = Run.open(uri)
    assert again.read_table("eval").to_pylist() == rows
    assert np.array_equal(again.read_arrays("trajectories", "t0")["pos"], arrays["pos"])
    assert again.verify().ok and again.committed("trajectories") == {"t0"}


def test_load_query_returns_row_and_its_arrays(run):
    arrays = queries_run(run)
    q = run.load_query("t1-1")
    assert q["query_id"] == "t1-1" and q["array_shard"] == "t1" and q["t_window"] == 2
    assert np.array_equal(q["s1_pos"], arrays["t1"]["s1_pos"][1])
    assert np.array_equal(q["actions"], arrays["t1"]["actions"][1][:2])
    with pytest.raises(StoreError, match="no rows with query_id 'nope'"):
        run.load_query("nope")


def test_load_query_reads_only_its_samples_chunks_and_matches_the_whole_shard(
    tmp_path, monkeypatch
):
    cfg = tiny_config()
    cfg["store"]["chunk_bytes"] = 4096  # the least: 9 samples per chunk of the *_vel_hist arrays
    run = Run.create(str(tmp_path / "r"), cfg, seed=0)
    n = 40
    arrays = sample_arrays("queries", run.dims, seed=4, n=n)
    arrays["action_len"] = np.random.default_rng(4).integers(1, 5, n).astype(np.int32)
    arrays["sg_vel"] = np.zeros_like(arrays["sg_vel"])  # chunks of fill values are not written
    rec = run.write_arrays("queries", "t0", arrays)
    rows = sample_rows("queries", n, run.dims, prefix="q")
    for i, row in enumerate(rows):
        row.update(array_shard="t0", array_index=i)
    run.write_rows("queries", "t0", rows)
    whole = run.read_arrays("queries", "t0")
    chunks = [k for k in rec.files if "/c/" in k]
    assert len(chunks) > len(whole)  # the whole shard is more chunks than it has arrays
    read = []
    monkeypatch.setattr(run.backend, "read", lambda p, f=run.backend.read: read.append(p) or f(p))
    for i in range(n):
        read.clear()
        q = run.load_query(f"q{i}")
        for name, arr in whole.items():
            want = arr[i][: int(whole["action_len"][i])] if name == "actions" else arr[i]
            assert type(q[name]) is type(want) and q[name].dtype == want.dtype, name
            assert np.array_equal(q[name], want), (i, name)
        assert len([p for p in read if "/c/" in p]) <= len(whole)  # one chunk per array at most
    with pytest.raises(StoreError, match=r"array_index 40 outside shard 't0' \(N=40\)"):
        rows[0].update(query_id="late", array_index=n)
        run.write_rows("queries", "late", [rows[0]])
        run.load_query("late")


def test_load_query_of_a_shard_with_bad_metadata_sets_it_aside(run):
    import hashlib

    from qgmg.store.manifest import store_checksum

    queries_run(run)
    (rec,) = [r for r in run.shards("queries", "arrays") if r.shard_id == "t1"]
    key = "action_len/zarr.json"
    open(run.path(f"{rec.path}/{key}"), "wb").write(b"{}")  # no shape: not a Zarr array
    rec_file = run.path("manifest/arrays/queries/t1.json")
    meta = json.loads(open(rec_file).read())
    meta["files"][key] = hashlib.sha256(b"{}").hexdigest()  # the record agrees with the file
    meta["checksum"] = store_checksum(meta["files"])
    open(rec_file, "w").write(json.dumps(meta))
    with pytest.raises(StoreError, match=r"t1\.[0-9a-f]{16}\.zarr: not a readable Zarr.*set aside"):
        run.load_query("t1-0")
    assert run.committed("queries", "arrays") == {"t0"} and run.load_query("t0-1")


def test_read_table_filters_and_columns(run):
    queries_run(run)
    got = run.read_table(
        "queries", filters="array_shard = 't0' and t_window >= 2", columns=["query_id"]
    )
    assert got.column_names == ["query_id"] and sorted(got.column("query_id").to_pylist()) == [
        "t0-1",
        "t0-2",
    ]
    dnf = run.read_table("queries", filters=[("t_window", "==", 1)])
    assert sorted(dnf.column("query_id").to_pylist()) == ["t0-0", "t1-0"]
    expr = run.read_table("queries", filters=pc.field("split") == "test")
    assert set(expr.column("split").to_pylist()) <= {"test"}
    assert run.read_table("eval").num_rows == 0  # nothing written yet: empty, typed


def test_write_json_and_checkpoint_paths(run):
    path = run.write_json("progress.json", {"done": 3, "of": 10})
    assert run.read_json("progress.json") == {"done": 3, "of": 10}
    assert not [f for f in os.listdir(os.path.dirname(path)) if f.startswith(".tmp")]
    ckpt = run.path("models/dynamics/weights.bin")
    assert os.path.isdir(os.path.dirname(ckpt)) and ckpt.startswith(run.root)
    run.write_bytes("models/dynamics/weights.bin", b"\x00\x01")
    assert run.read_bytes("models/dynamics/weights.bin") == b"\x00\x01"
    with pytest.raises(StoreError, match="cannot write as JSON"):
        run.write_json("bad.json", {"x": float("nan")})


def test_clear_withdraws_every_shard_and_remove_deletes_free_files(run):
    run.write_rows("eval", "e0", sample_rows("eval", 2, run.dims))
    run.write_rows("eval", "e1", sample_rows("eval", 1, run.dims))
    run.write_json("stages/eval.json", {"done": True})
    assert run.clear("eval") == 2
    assert run.committed("eval") == set() and run.rows("eval") == 0
    assert run.read_table("eval").num_rows == 0
    assert run.remove("stages/eval.json") and not run.exists("stages/eval.json")
    assert not run.remove("stages/eval.json")
    with pytest.raises(StoreError, match="written only by the store"):
        run.remove("manifest")
    with pytest.raises(StoreError, match="unknown table"):
        run.clear("nope")
