"""Integrity: missing, truncated and corrupt shards caught on read and set aside, verify and
repair, orphans, and a run folder treated as untrusted input."""

from __future__ import annotations

import json
import os

import numpy as np
import pyarrow.parquet as pq
import pytest
from store_helpers import (
    flip,
    new_run,
    record_file,
    rewrite_record,
    sample_arrays,
    sample_rows,
    store_cli,
)

from qgmg.store import Run, StoreError


@pytest.fixture
def run(tmp_path) -> Run:
    return new_run(tmp_path)


@pytest.fixture
def cli(monkeypatch):
    return store_cli(monkeypatch)


def test_parquet_file_of_another_version_is_refused(run):
    rec = run.write_rows("eval", "e0", sample_rows("eval", 2, run.dims))
    path = run.path(rec.path)
    table = pq.read_table(path)
    table = table.replace_schema_metadata({"qgmg.schema_version": "2"})
    pq.write_table(table, path)
    rewrite_record(run, "table", "eval", "e0", path)
    with pytest.raises(
        StoreError, match=r"e0\.[0-9a-f]{16}\.parquet: schema_version '2', the run's is 4"
    ):
        run.read_table("eval")


def test_read_arrays_subset_and_missing_data(run):
    arrays = sample_arrays("queries", run.dims)
    run.write_arrays("queries", "t0", arrays)
    rec = run.write_rows("eval", "e0", sample_rows("eval", 2, run.dims))
    part = run.read_arrays("queries", "t0", ["sg_pos", "action_len"])
    assert set(part) == {"sg_pos", "action_len"}
    assert np.array_equal(part["sg_pos"], arrays["sg_pos"])
    with pytest.raises(StoreError, match="no array 'nope'"):
        run.read_arrays("queries", "t0", ["nope"])
    # data deleted behind the store's back: not committed (a rerun redoes it), verify says so,
    # and a read says so too instead of silently leaving its rows out
    os.remove(run.path(rec.path))
    assert run.committed("eval") == set()
    problems = run.verify().problems
    assert [(p.shard_id, p.reason.split(":")[0]) for p in problems] == [("e0", "missing")]
    with pytest.raises(StoreError, match=r"table 'eval': 1 bad shard\(s\) set aside.*missing"):
        run.read_table("eval")
    assert run.read_table("eval").num_rows == 0 and run.verify().ok


def test_corruption_is_caught_on_read_set_aside_and_healed_by_a_rewrite(run):
    rec = run.write_rows("eval", "e0", sample_rows("eval", 3, run.dims))
    run.write_rows("eval", "e1", sample_rows("eval", 3, run.dims, prefix="r"))
    arec = run.write_arrays("interactions", "i0", sample_arrays("interactions", run.dims))
    # same-size single-bit flips: one in the Parquet file, one in a Zarr chunk
    path = run.path(rec.path)
    flip(path, rec.bytes // 2)
    chunk = next(k for k in arec.files if "/c/" in k and k.startswith("pos/"))
    flip(run.path(f"{arec.path}/{chunk}"), -1)
    report = run.verify()
    assert {(p.name, p.shard_id) for p in report.problems} == {
        ("eval", "e0"),
        ("interactions", "i0"),
    }
    assert report.checked == 3 and run.committed("eval") == {"e0", "e1"}  # verify changes nothing
    with pytest.raises(StoreError, match=r"pos/c/.*checksum mismatch.*set aside"):
        run.read_arrays("interactions", "i0")
    with pytest.raises(
        StoreError, match=r"e0\.[0-9a-f]{16}\.parquet: checksum mismatch.*set aside"
    ):
        run.read_table("eval")
    # set aside: no longer committed (a rerun redoes them), their records kept for inspection
    assert run.committed("eval") == {"e1"} and run.committed("interactions", "arrays") == set()
    kept = sorted(os.listdir(run.path("quarantine/manifest/tables/eval", mkdir=False)))
    assert len(kept) == 1 and kept[0].startswith("e0.json.")
    note = json.loads(open(run.path(f"quarantine/manifest/tables/eval/{kept[0]}")).read())
    assert "checksum mismatch" in note["reason"] and json.loads(note["content"])["shard_id"] == "e0"
    assert run.read_table("eval").num_rows == 3
    # the rerun rewrites the shard; the bad data is an orphan that --repair removes
    run.write_rows("eval", "e0", sample_rows("eval", 3, run.dims))
    assert run.committed("eval") == {"e0", "e1"} and run.read_table("eval").num_rows == 6
    report = run.verify()
    assert report.ok and path in report.orphans and len(report.orphans) == 2
    repaired = run.verify(repair=True)
    assert sorted(repaired.removed) == sorted(report.orphans) and not os.path.exists(path)
    assert run.verify().orphans == []


def test_parquet_page_checksums_catch_what_a_matching_record_would_miss(run):
    rec = run.write_rows("eval", "e0", sample_rows("eval", 3, run.dims))
    path = run.path(rec.path)
    col = pq.ParquetFile(path).metadata.row_group(0).column(0)
    flip(path, col.data_page_offset + col.total_compressed_size - 1)  # the first page's data
    rewrite_record(run, "table", "eval", "e0", path)  # the file sha256 now agrees
    with pytest.raises(StoreError, match="not a readable Parquet file.*CRC"):
        run.read_table("eval")


def test_truncated_shard_is_not_committed_and_verify_repair_sets_it_aside(run):
    rec = run.write_rows("stage1", "q0", sample_rows("stage1", 2, run.dims))
    run.write_rows("stage1", "q1", sample_rows("stage1", 2, run.dims, prefix="r"))
    path = run.path(rec.path)
    open(path, "r+b").truncate(100)
    assert run.committed("stage1") == {"q1"}  # a rerun redoes q0 instead of skipping it
    with pytest.raises(StoreError, match=r"100 bytes, the manifest recorded"):
        run.read_table("stage1")
    run.write_rows("stage1", "q0", sample_rows("stage1", 2, run.dims))
    assert run.committed("stage1") == {"q0", "q1"}
    open(run.path(run.shards("stage1")[0].path), "r+b").truncate(10)
    repaired = run.verify(repair=True)
    assert repaired.uncommitted == ["table:stage1/q0"] and run.verify().ok


@pytest.mark.parametrize("target", ["../victim", "ABS", "eval/e1.parquet", "eval/../../victim"])
def test_a_record_naming_a_path_outside_its_shard_deletes_nothing(run, tmp_path, target):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "precious.txt").write_text("keep me")
    run.write_rows("eval", "e0", sample_rows("eval", 2, run.dims))
    other = run.write_rows("eval", "e1", sample_rows("eval", 2, run.dims, prefix="r"))
    rec_file = record_file(run, "table", "eval", "e0")
    rec = json.loads(open(rec_file).read())
    rec["path"] = str(victim) if target == "ABS" else target
    if target == "eval/e1.parquet":
        rec["path"] = other.path  # another shard's data
    open(rec_file, "w").write(json.dumps(rec))
    with pytest.raises(StoreError, match=r"manifest record .*e0\.json: path .* is not this shard"):
        run.clear("eval")
    assert (victim / "precious.txt").read_text() == "keep me"
    assert os.path.exists(run.path(other.path))  # nothing at all was deleted
    with pytest.raises(StoreError, match=r"e0\.json.*--verify --repair"):
        run.read_table("eval")
    report = run.verify(repair=True)  # repair sets the record aside and carries on
    assert [p.shard_id for p in report.problems] == ["e0"] and (victim / "precious.txt").exists()
    assert run.committed("eval") == {"e1"} and run.read_table("eval").num_rows == 2


@pytest.mark.parametrize("key", ["../../etc/hostname", "/etc/hostname", "pos/../../x", "a\\b"])
def test_file_keys_outside_a_zarr_shard_are_refused_unread(run, key):
    run.write_arrays("interactions", "i0", sample_arrays("interactions", run.dims))
    rec_file = record_file(run, "arrays", "interactions", "i0")
    rec = json.loads(open(rec_file).read())
    rec["files"][key] = "0" * 64
    open(rec_file, "w").write(json.dumps(rec))
    with pytest.raises(StoreError, match="is not a relative path inside the shard"):
        run.read_arrays("interactions", "i0")
    problems = run.verify().problems
    assert len(problems) == 1 and "not a relative path inside the shard" in problems[0].reason


def test_a_corrupt_record_blocks_reads_until_repair_quarantines_it(run, cli, capsys):
    run.write_rows("stage1", "q0", sample_rows("stage1", 2, run.dims))
    run.write_rows("stage1", "q1", sample_rows("stage1", 2, run.dims, prefix="r"))
    rec_file = record_file(run, "table", "stage1", "q0")
    open(rec_file, "w").write('{"kind": "table", "na')
    with pytest.raises(StoreError, match=r"q0\.json is corrupt.*--verify --repair"):
        run.committed("stage1")
    assert cli(["info", run.uri, "--verify"]) == 1  # reported, not a crash
    assert "q0.json is corrupt" in capsys.readouterr().out
    assert cli(["info", run.uri, "--verify", "--repair"]) == 1
    assert "withdrawn: table:stage1/q0" in capsys.readouterr().out
    assert run.committed("stage1") == {"q1"}
    kept = os.listdir(run.path("quarantine/manifest/tables/stage1", mkdir=False))
    note = json.loads(open(run.path(f"quarantine/manifest/tables/stage1/{kept[0]}")).read())
    assert note["content"] == '{"kind": "table", "na' and "corrupt" in note["reason"]
    assert cli(["info", run.uri, "--verify"]) == 0


def test_leftover_temp_files_are_reported_and_repair_removes_them(run):
    run.write_rows("stage1", "q0", sample_rows("stage1", 2, run.dims))
    strays = [
        run.path("stage1/.tmp-q1.parquet-1-deadbeef"),
        run.path("manifest/tables/stage1/.tmp-q1.json-1-deadbeef"),
        run.path("models/dynamics/.tmp-best.pt-1-deadbeef"),
        run.path(".tmp-run.json-1-deadbeef"),
    ]
    for path in strays:
        open(path, "wb").write(b"partial")
    assert sorted(run.verify().orphans) == sorted(strays)
    assert sorted(run.verify(repair=True).removed) == sorted(strays)
    assert not any(os.path.exists(p) for p in strays) and run.verify().orphans == []
    assert run.committed("stage1") == {"q0"}
