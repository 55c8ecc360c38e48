"""The dataset store: schemas, atomic shards, manifest, resume, reading, `qgmg info` / `query`."""

from __future__ import annotations

import json
import multiprocessing
import os
import subprocess
import sys
import textwrap
import uuid

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from qgmg import config as C
from qgmg.faults import CRASH_ENV, CRASH_EXIT
from qgmg.store import SCHEMA_VERSION, Run, StoreError, load_schema
from qgmg.store.schema import SchemaError, parse_type, schema_dir, types_match
from qgmg.store.where import WhereError, parse_where

SCHEMA = load_schema()
FREE_DIMS = {"N": 3, "P": 7, "T": 4, "M": 5, "R": 2, "L": 3}


# --------------------------------------------------------------------------------------------
# helpers: data that fits the declared schema, generated from it (so every column is covered)
# --------------------------------------------------------------------------------------------


def _cfg() -> dict:
    return C.to_dict(C.preset("tiny"))


@pytest.fixture
def run(tmp_path) -> Run:
    return Run.create(str(tmp_path / "run"), _cfg(), seed=3)


def _value(t: pa.DataType, path: tuple, checks: list, dims: dict, rng, i: int, name: str):
    here = [c for c in checks if c.path == path]
    if pa.types.is_list(t):
        length = next((dims[c.length] for c in here if c.length), int(rng.integers(0, 4)))
        allowed = next((c.allowed for c in here if c.allowed), None)
        below = next((dims[c.below] for c in here if c.below), None)
        out = []
        for j in range(length):
            if allowed is not None:
                out.append(allowed[int(rng.integers(len(allowed)))])
            elif below is not None:
                out.append(int(rng.integers(below)))
            else:
                out.append(_value(t.value_type, path + ("[]",), checks, dims, rng, j, name))
        return out
    if pa.types.is_struct(t):
        return {f.name: _value(f.type, path + (f.name,), checks, dims, rng, i, name) for f in t}
    allowed = next((c.allowed for c in here if c.allowed), None)
    if allowed is not None:
        return allowed[i % len(allowed)]
    if pa.types.is_string(t):
        return f"{name}-{i}"
    if pa.types.is_boolean(t):
        return bool(rng.integers(2))
    if pa.types.is_integer(t):
        return int(rng.integers(0, 100))
    if pa.types.is_floating(t):
        return float(rng.random())
    raise AssertionError(f"no generator for {t}")


def sample_rows(table: str, n: int, dims: dict, seed: int = 0, prefix: str = "q") -> list[dict]:
    spec = SCHEMA.table(table)
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        row = {}
        for c in spec.columns:
            if c.nullable and i % 3 == 2:
                row[c.name] = None
            else:
                row[c.name] = _value(c.arrow_type, (), list(c.checks), dims, rng, i, c.name)
        row[spec.key[0]] = f"{prefix}{i}"
        rows.append(row)
    return rows


def sample_arrays(group: str, dims: dict, seed: int = 0, n: int | None = None) -> dict:
    sizes = {**FREE_DIMS, **dims}
    if n is not None:
        sizes["N"] = n
    rng = np.random.default_rng(seed)
    out = {}
    for a in SCHEMA.group(group).arrays:
        shape = []
        for d in a.shape:
            if isinstance(d, int):
                shape.append(d)
            else:
                name, _, plus = d.partition("+")
                shape.append(sizes[name] + (int(plus) if plus else 0))
        dtype = np.dtype(a.dtype)
        if a.allowed is not None:
            arr = rng.choice(np.array(a.allowed), size=shape).astype(dtype)
        elif dtype.kind == "f":
            arr = rng.standard_normal(shape).astype(dtype)
        else:
            arr = rng.integers(0, 5, size=shape).astype(dtype)
        out[a.name] = arr
    return out


# --------------------------------------------------------------------------------------------
# schema files
# --------------------------------------------------------------------------------------------


def test_schema_declares_every_table_and_group_with_version():
    assert SCHEMA.version == SCHEMA_VERSION == 3
    assert list(SCHEMA.tables) == ["queries", "stage1", "stage2", "eval", "interactions"]
    assert list(SCHEMA.groups) == ["interactions", "queries", "trajectories"]
    for spec in SCHEMA.tables.values():
        meta = spec.arrow_schema().metadata
        assert meta[b"qgmg.schema_version"] == b"3"
    omega = SCHEMA.table("stage2").column("omega_star")
    assert omega.arrow_type == pa.list_(pa.int8())
    assert omega.checks[0].length == "K" and omega.checks[0].allowed == (0, 1)
    history = SCHEMA.table("stage2").column("history")
    assert history.checks[0].path == ("[]", "omega")


def test_readme_describes_every_column_and_array():
    readme = (schema_dir().parent / "README.md").read_text()
    for spec in SCHEMA.tables.values():
        for c in spec.columns:
            assert f"`{c.name}`" in readme, f"README lacks column {spec.name}.{c.name}"
    for spec in SCHEMA.groups.values():
        for a in spec.arrays:
            assert f"`{a.name}`" in readme, f"README lacks array {spec.name}/{a.name}"


def test_type_strings_parse_and_reject_garbage():
    t, checks = parse_type("list<struct<a: int8, b: list<float64>>>")
    assert t == pa.list_(pa.struct([("a", pa.int8()), ("b", pa.list_(pa.float64()))]))
    assert checks == []
    for bad in ("list<int8", "lst<int8>", "struct<a int8>", "int8 int8", "struct<A: int8>"):
        with pytest.raises(SchemaError):
            parse_type(bad)


def test_schema_with_another_version_is_refused(tmp_path):
    d = tmp_path / "v3"
    (d / "tables").mkdir(parents=True)
    index = json.loads((schema_dir() / "index.json").read_text())
    index["schema_version"] = 4
    (d / "index.json").write_text(json.dumps(index))
    with pytest.raises(SchemaError, match="index.json: schema_version 4, expected 3"):
        load_schema(d)
    with pytest.raises(SchemaError, match="schema_version 4: this qgmg reads 1, 2, 3"):
        load_schema(version=4)


# --------------------------------------------------------------------------------------------
# round trips
# --------------------------------------------------------------------------------------------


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
    assert meta[b"qgmg.schema_version"] == b"3" and meta[b"qgmg.shard_id"] == b"s0"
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
    cfg = _cfg()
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


def test_run_json_holds_config_versions_seed_and_schema_version(run):
    meta = json.loads(open(run.path("run.json")).read())
    assert meta["schema_version"] == SCHEMA_VERSION and meta["seed"] == 3
    assert meta["config"] == _cfg() and meta["dims"] == {"K": 8, "H": 5}
    assert "pyarrow" in meta["versions"] and "zarr" in meta["versions"]
    assert "git" in meta and meta["schema_digest"].startswith("sha256:")
    again = Run.open(run.uri)
    assert again.config == run.config and again.seed == 3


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
    run = Run.create(uri, _cfg(), seed=1)
    rows = sample_rows("eval", 3, run.dims)
    run.write_rows("eval", "e0", rows)
    arrays = sample_arrays("trajectories", run.dims)
    run.write_arrays("trajectories", "t0", arrays)
    again = Run.open(uri)
    assert again.read_table("eval").to_pylist() == rows
    assert np.array_equal(again.read_arrays("trajectories", "t0")["pos"], arrays["pos"])
    assert again.verify().ok and again.committed("trajectories") == {"t0"}


# --------------------------------------------------------------------------------------------
# bad input: clear errors, nothing committed changes
# --------------------------------------------------------------------------------------------


def _stage2_row(k: int, **kw) -> dict:
    row = {
        "query_id": "q0",
        "omega_star": [1] * k,
        "c_star": 0.1,
        "history": [{"omega": [1] * k, "cost": 0.1, "accepted": True}],
        "feasible": True,
        "reason": None,
        "seeds": 1,
        "prior_cost": 0.1,
        "nothing_cost": 0.2,
        "stop_reason": "grace",
        "n_mpc": 2,
        "wall_s": 1.5,
        "traj_shard": None,
        "traj_index": None,
    }
    row.update(kw)
    return row


@pytest.mark.parametrize(
    "change, message",
    [
        ({"omega_star": [1] * 7}, r"column 'omega_star'.*7 values, expected K=8"),
        ({"omega_star": [1] * 7 + [2]}, r"column 'omega_star'.*value 2 not in \[0, 1\]"),
        (
            {"history": [{"omega": [0] * 9, "cost": 0.2, "accepted": False}]},
            r"history\[\]\.omega.*9 values, expected K=8",
        ),
        ({"c_star": "cheap"}, r"column 'c_star'"),
        ({"n_mpc": 1.5}, r"column 'n_mpc': expected int32, got double"),
        ({"n_mpc": 300.0}, r"column 'n_mpc'"),
        ({"query_id": None}, r"column 'query_id': null at row 0"),
        ({"history": [{"omega": [1] * 8, "cost": 0.1}]}, r"column 'history\[\]'.*struct fields"),
        ({"surprise": 1}, r"unknown columns \['surprise'\]"),
        ({"stop_reason": "tired"}, r"stop_reason.*value 'tired' not in"),
    ],
)
def test_bad_rows_are_refused_naming_the_column(run, change, message):
    good = _stage2_row(8, c_star=0.5)
    rec = run.write_rows("stage2", "q0", [good])
    before = open(run.path(rec.path), "rb").read()
    with pytest.raises(StoreError, match=message):
        run.write_rows("stage2", "q0", [_stage2_row(8, **change)])
    assert open(run.path(rec.path), "rb").read() == before
    assert run.read_table("stage2").to_pylist() == [good]
    assert not [p for p in os.listdir(os.path.join(run.root, "stage2")) if p.startswith(".tmp")]


def test_missing_column_and_wrong_table_dtype_are_refused(run):
    row = _stage2_row(8)
    del row["c_star"]
    with pytest.raises(StoreError, match=r"missing columns \['c_star'\]"):
        run.write_rows("stage2", "q0", [row])
    table = pa.Table.from_pylist([_stage2_row(8)])
    table = table.set_column(2, "c_star", pa.array(["0.1"]))
    with pytest.raises(StoreError, match="column 'c_star': expected double, got string"):
        run.write_rows("stage2", "q0", table)
    with pytest.raises(StoreError, match="split.*value 'val' not in"):
        rows = sample_rows("queries", 1, run.dims)
        rows[0]["split"] = "val"
        run.write_rows("queries", "q0", rows)
    assert run.committed("stage2") == set() and run.committed("queries", "table") == set()


def test_bad_arrays_are_refused(run):
    good = sample_arrays("interactions", run.dims)
    cases = [
        ({k: v for k, v in good.items() if k != "actions"}, "missing array 'actions'"),
        ({**good, "extra": good["particles"]}, r"unknown arrays \['extra'\]"),
        ({**good, "omega": np.ones((3, 4, 9), np.int8)}, r"'omega'.*size 9, expected K = 8"),
        ({**good, "omega": np.full((3, 4, 8), 3, np.int8)}, r"'omega': value 3 not in"),
        ({**good, "pos": good["pos"][:, :, :2]}, r"'pos'.*axis 2 has size 2, expected M = 5"),
        ({**good, "particles": good["particles"].astype(float)}, r"'particles': dtype float64"),
        ({**good, "ee_pos": good["ee_pos"][None]}, r"'ee_pos': shape .* has 4 dims"),
    ]
    for arrays, message in cases:
        with pytest.raises(StoreError, match=message):
            run.write_arrays("interactions", "a0", arrays)
    assert run.committed("interactions", "arrays") == set()
    ok = {**good, "omega": good["omega"].astype(np.int64), "pos": good["pos"].astype(float)}
    run.write_arrays("interactions", "a0", ok)
    back = run.read_arrays("interactions", "a0")
    assert back["omega"].dtype == np.int8 and back["pos"].dtype == np.float32


def test_unknown_names_and_bad_ids_are_refused(run):
    with pytest.raises(StoreError, match="unknown table 'nope'; tables are: queries"):
        run.read_table("nope")
    with pytest.raises(StoreError, match="unknown array group 'nope'"):
        run.write_arrays("nope", "a", {})
    with pytest.raises(StoreError, match="unknown table or array group 'nope'"):
        run.committed("nope")
    with pytest.raises(StoreError, match="has no column 'nope'"):
        run.read_table("eval", columns=["nope"])
    for bad in ("../x", "a/b", "", ".hidden"):
        with pytest.raises(ValueError, match="bad shard id"):
            run.write_rows("eval", bad, sample_rows("eval", 1, run.dims))
    for bad in ("../x", "/abs", "manifest/x.json", "run.json", "eval/s0.parquet"):
        with pytest.raises(StoreError, match="bad run path"):
            run.write_json(bad, {})


def test_run_of_another_schema_version_or_config_is_refused(tmp_path, run):
    with pytest.raises(FileNotFoundError, match="no run.json"):
        Run.open(str(tmp_path / "empty"))
    other = _cfg()
    other["tree"]["n_segments"] = 6
    with pytest.raises(StoreError, match="another config .*tree.n_segments"):
        Run.create(run.uri, other, seed=3)
    with pytest.raises(StoreError, match="seed 3, not 4"):
        Run.create(run.uri, _cfg(), seed=4)
    with pytest.raises(StoreError, match="exist_ok=False"):
        Run.create(run.uri, _cfg(), seed=3, exist_ok=False)
    assert Run.create(run.uri, _cfg(), seed=3).seed == 3
    more_cpus = _cfg()
    more_cpus["ray"]["num_cpus"] = 64  # how to compute, not what: resuming is fine
    assert Run.create(run.uri, more_cpus, seed=3).config["ray"]["num_cpus"] == 2
    meta = json.loads(open(run.path("run.json")).read())
    meta["schema_version"] = 4
    open(run.path("run.json"), "w").write(json.dumps(meta))
    with pytest.raises(StoreError, match=r"run.json: schema_version 4, this qgmg reads 1, 2, 3"):
        Run.open(run.uri)


def test_parquet_file_of_another_version_is_refused(run):
    rec = run.write_rows("eval", "e0", sample_rows("eval", 2, run.dims))
    path = run.path(rec.path)
    table = pq.read_table(path)
    table = table.replace_schema_metadata({"qgmg.schema_version": "2"})
    pq.write_table(table, path)
    _rewrite_record(run, "table", "eval", "e0", path)
    with pytest.raises(
        StoreError, match=r"e0\.[0-9a-f]{16}\.parquet: schema_version '2', the run's is 3"
    ):
        run.read_table("eval")


def _rewrite_record(run, kind, name, shard_id, data_path):
    """Make the manifest agree with a file changed behind the store's back."""
    import hashlib

    rec_path = run.path(
        f"manifest/{'tables' if kind == 'table' else 'arrays'}/{name}/{shard_id}.json"
    )
    rec = json.loads(open(rec_path).read())
    data = open(data_path, "rb").read()
    rec["bytes"], rec["checksum"] = len(data), "sha256:" + hashlib.sha256(data).hexdigest()
    open(rec_path, "w").write(json.dumps(rec))


# --------------------------------------------------------------------------------------------
# reruns, corruption, resume
# --------------------------------------------------------------------------------------------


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


def test_rerun_of_a_shard_replaces_it(run):
    run.write_rows("stage1", "s0", sample_rows("stage1", 3, run.dims, seed=1))
    second = sample_rows("stage1", 2, run.dims, seed=2)
    run.write_rows("stage1", "s0", second)
    assert run.read_table("stage1").to_pylist() == second
    run.write_arrays("queries", "t0", sample_arrays("queries", run.dims, seed=1, n=5))
    arrays = sample_arrays("queries", run.dims, seed=2, n=2)
    run.write_arrays("queries", "t0", arrays)
    back = run.read_arrays("queries", "t0")
    assert back["s1_pos"].shape[0] == 2 and np.array_equal(back["s1_pos"], arrays["s1_pos"])
    assert len(os.listdir(os.path.join(run.root, "manifest/arrays/queries"))) == 1
    report = run.verify()
    assert report.ok and report.orphans == [] and report.checked == 2


def _flip(path: str, where: int) -> None:
    data = bytearray(open(path, "rb").read())
    data[where] ^= 0x01
    open(path, "wb").write(bytes(data))


def test_corruption_is_caught_on_read_set_aside_and_healed_by_a_rewrite(run):
    rec = run.write_rows("eval", "e0", sample_rows("eval", 3, run.dims))
    run.write_rows("eval", "e1", sample_rows("eval", 3, run.dims, prefix="r"))
    arec = run.write_arrays("interactions", "i0", sample_arrays("interactions", run.dims))
    # same-size single-bit flips: one in the Parquet file, one in a Zarr chunk
    path = run.path(rec.path)
    _flip(path, rec.bytes // 2)
    chunk = next(k for k in arec.files if "/c/" in k and k.startswith("pos/"))
    _flip(run.path(f"{arec.path}/{chunk}"), -1)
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
    _flip(path, col.data_page_offset + col.total_compressed_size - 1)  # the first page's data
    _rewrite_record(run, "table", "eval", "e0", path)  # the file sha256 now agrees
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


def test_resume_skips_exactly_the_committed_shards(run):
    wanted = [f"q{i}" for i in range(6)]
    for sid in ("q1", "q4"):
        run.write_rows("stage1", sid, sample_rows("stage1", 1, run.dims, prefix=sid))
    # a half-written shard (temp file only) does not count
    open(run.path("stage1/.tmp-q2.parquet-1-deadbeef"), "wb").write(b"partial")
    done = run.committed("stage1")
    assert done == {"q1", "q4"}
    written = []
    for sid in wanted:
        if sid not in done:
            run.write_rows("stage1", sid, sample_rows("stage1", 1, run.dims, prefix=sid))
            written.append(sid)
    assert written == ["q0", "q2", "q3", "q5"] and run.committed("stage1") == set(wanted)
    # queries needs both rows and arrays of a shard to count
    run.write_arrays("queries", "t0", sample_arrays("queries", run.dims))
    run.write_arrays("queries", "t1", sample_arrays("queries", run.dims))
    run.write_rows("queries", "t0", sample_rows("queries", 2, run.dims))
    assert run.committed("queries") == {"t0"}
    assert run.committed("queries", "arrays") == {"t0", "t1"}


# --------------------------------------------------------------------------------------------
# crashes and concurrency (real processes)
# --------------------------------------------------------------------------------------------

CRASH_SCRIPT = textwrap.dedent(
    """
    import sys, numpy as np
    sys.path.insert(0, {tests!r})
    from test_store import sample_arrays, sample_rows
    from qgmg.store import Run
    run = Run.open({uri!r})
    if {kind!r} == "table":
        run.write_rows("eval", "e0", sample_rows("eval", 2, run.dims, seed=9))
    else:
        run.write_arrays("trajectories", "t0", sample_arrays("trajectories", run.dims, seed=9))
    """
)


@pytest.mark.parametrize("kind", ["table", "arrays"])
def test_killed_writer_leaves_no_visible_partial_data(run, kind):
    name, sid = ("eval", "e0") if kind == "table" else ("trajectories", "t0")
    old = None
    if kind == "table":  # a committed shard that a crashed rewrite must leave intact
        old = sample_rows("eval", 3, run.dims)
        run.write_rows("eval", "e0", old)
    for point in ("before_rename", "before_record"):
        code = CRASH_SCRIPT.format(tests=os.path.dirname(__file__), uri=run.uri, kind=kind)
        env = {**os.environ, CRASH_ENV: point}
        proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True)
        assert proc.returncode == CRASH_EXIT, proc.stderr.decode()[-2000:]
        # at either point the old shard (if any) is still the visible one, whole
        if old is not None:
            assert run.read_table("eval").to_pylist() == old
            assert run.committed(name) == {sid}
        else:
            assert run.committed(name) == set()
            with pytest.raises(StoreError, match="no committed shard"):
                run.read_arrays(name, sid)
        _assert_manifest_names_only_present_data(run)
        orphans = run.verify().orphans  # a temp name before the rename, a data key after it
        tmp = [p for p in orphans if ".tmp-" in p]
        assert len(tmp) == 1 if point == "before_rename" else len(orphans) == 2
    # a rerun in this process commits it
    if kind == "table":
        run.write_rows("eval", "e0", sample_rows("eval", 2, run.dims, seed=9))
        assert run.read_table("eval").num_rows == 2
    else:
        run.write_arrays("trajectories", "t0", sample_arrays("trajectories", run.dims))
    assert run.committed(name) == {sid} and run.verify().ok
    assert len(run.verify(repair=True).removed) == 2 and run.verify().orphans == []


def _assert_manifest_names_only_present_data(run):
    for kind, names in (("table", SCHEMA.tables), ("arrays", SCHEMA.groups)):
        for name in names:
            d = os.path.join(run.root, "manifest", "tables" if kind == "table" else "arrays", name)
            for f in os.listdir(d) if os.path.isdir(d) else []:
                rec = json.loads(open(os.path.join(d, f)).read())
                assert os.path.exists(run.path(rec["path"])), rec


def _concurrent_writer(uri: str, cfg: dict, worker: int) -> list[str]:
    run = Run.create(uri, cfg, seed=3)  # every worker races to create the same run
    ids = []
    for j in range(3):
        sid = f"w{worker}-{j}"
        run.write_rows("stage1", sid, sample_rows("stage1", 2, run.dims, prefix=f"{sid}-"))
        ids.append(sid)
    run.write_arrays("interactions", f"w{worker}", sample_arrays("interactions", run.dims))
    return ids


def test_concurrent_writers_lose_nothing(tmp_path):
    uri = str(tmp_path / "run")
    ctx = multiprocessing.get_context("spawn")
    n = 4
    with ctx.Pool(n) as pool:
        results = pool.starmap(_concurrent_writer, [(uri, _cfg(), w) for w in range(n)])
    run = Run.open(uri)
    expected = {sid for ids in results for sid in ids}
    assert len(expected) == 3 * n and run.committed("stage1") == expected
    assert run.committed("interactions", "arrays") == {f"w{w}" for w in range(n)}
    table = run.read_table("stage1")
    assert table.num_rows == 2 * 3 * n
    assert pc.count_distinct(table.column("query_id")).as_py() == 2 * 3 * n
    report = run.verify()
    assert report.ok and report.orphans == []


# --------------------------------------------------------------------------------------------
# query views
# --------------------------------------------------------------------------------------------


def _queries_run(run) -> dict:
    """Two query shards with arrays, and stage 2 for some of the queries."""
    arrays = {}
    for s, n in (("t0", 3), ("t1", 2)):
        arrs = sample_arrays("queries", run.dims, seed=n, n=n)
        arrs["action_len"] = np.arange(1, n + 1, dtype=np.int32)
        run.write_arrays("queries", s, arrs)
        rows = sample_rows("queries", n, run.dims, prefix=f"{s}-")
        for i, row in enumerate(rows):
            row.update(array_shard=s, array_index=i, t_window=i + 1)
        run.write_rows("queries", s, rows)
        arrays[s] = arrs
    for qid, k in (("t0-1", 0), ("t1-0", 1)):
        run.write_rows("stage2", qid, [_stage2_row(8, query_id=qid, omega_star=[k] * 8)])
    return arrays


def test_load_query_returns_row_and_its_arrays(run):
    arrays = _queries_run(run)
    q = run.load_query("t1-1")
    assert q["query_id"] == "t1-1" and q["array_shard"] == "t1" and q["t_window"] == 2
    assert np.array_equal(q["s1_pos"], arrays["t1"]["s1_pos"][1])
    assert np.array_equal(q["actions"], arrays["t1"]["actions"][1][:2])
    with pytest.raises(StoreError, match="no rows with query_id 'nope'"):
        run.load_query("nope")


def test_training_view_joins_queries_with_omega_star(run):
    _queries_run(run)
    view = run.training_view()
    rows = {r["query_id"]: r for r in view.to_pylist()}
    assert set(rows) == {"t0-1", "t1-0"}
    assert rows["t0-1"]["omega_star"] == [0] * 8 and rows["t1-0"]["omega_star"] == [1] * 8
    assert rows["t0-1"]["array_shard"] == "t0" and "c_star" in rows["t0-1"]
    assert view.schema.field("omega_star").type == pa.list_(pa.int8())
    run.write_rows("stage2", "again", [_stage2_row(8, query_id="t0-1")])
    with pytest.raises(StoreError, match="more than one row for query_id 't0-1'"):
        run.training_view()


def test_read_table_filters_and_columns(run):
    _queries_run(run)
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


def test_where_parser_matches_python_and_evaluates_nothing():
    table = pa.table({"a": [1, 2, 3, None], "s": ["x", "y", "z", "x"], "f": [0.5, 1.5, 2.5, 3.5]})
    cases = {
        "a > 1 and s != 'z'": [1],
        "a = 1 or f >= 2.5": [0, 2, 3],
        "not (a in (1, 2))": [2],
        "s not in ('x')": [1, 2],
        "a is null": [3],
        'a is not null and (s = "y" or f < 1)': [0, 1],
        "F > 1 OR s = 'x'": None,
    }
    for text, rows in cases.items():
        if rows is None:
            with pytest.raises(WhereError, match="unknown column 'F'"):
                parse_where(text, table.column_names)
            continue
        mask = table.filter(parse_where(text, table.column_names))
        idx = table.append_column("i", pa.array(range(4))).filter(
            parse_where(text, table.column_names)
        )
        assert idx.column("i").to_pylist() == rows, text
        assert mask.num_rows == len(rows)
    for bad in ("__import__('os').system('true')", "a >", "a = 1 and", "a == b", "(a = 1", "a ; 1"):
        with pytest.raises(WhereError):
            parse_where(bad, ["a", "b"])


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


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


@pytest.fixture
def cli(monkeypatch):
    """qgmg.cli.main with only this part's commands (other parts' modules load on their own)."""
    import qgmg.cli

    monkeypatch.setattr(qgmg.cli, "COMMAND_MODULES", ("qgmg.store.commands",))
    return qgmg.cli.main


def _eval_run(run):
    rows = []
    for i, (method, cost) in enumerate([("full", 0.01), ("full", 0.03), ("minimal", 0.2)]):
        rows.append(
            {
                "query_id": f"q{i}",
                "method": method,
                "omega": [1] * 8 if method == "full" else [0] * 8,
                "final_cost": cost,
                "nothing_cost": 0.3,
                "planning_s": 1.0 + i,
                "generator_s": 0.0,
                "episode_s": 2.0 + i,
                "episode": f"q{i}--{method}",
                "planned_alone": True,
                "n_vertices": 48 if method == "full" else 8,
                "traj_shard": None,
                "traj_index": None,
            }
        )
    run.write_rows("eval", "e0", rows[:2])
    run.write_rows("eval", "e1", rows[2:])


def test_qgmg_info_prints_what_the_run_holds(run, cli, capsys):
    _eval_run(run)
    run.write_arrays("interactions", "i0", sample_arrays("interactions", run.dims))
    assert cli(["info", run.uri, "--verify"]) == 0
    out = capsys.readouterr().out
    assert "schema    v3" in out and "preset=tiny" in out and "K=8" in out
    assert "eval.planned_alone: 3 true / 0 false" in out  # boolean columns counted
    line = next(ln for ln in out.splitlines() if ln.startswith("eval "))
    assert line.split()[1:3] == ["2", "3"]  # shards, rows
    line = next(ln for ln in out.splitlines() if ln.startswith("interactions ") and "KiB" in ln)
    assert "verify: 3 shards checked, 0 bad" in out and line
    path = run.path(next(r.path for r in run.shards("eval") if r.shard_id == "e1"))
    open(path, "r+b").write(b"XXXX")
    assert cli(["info", run.uri, "--verify"]) == 1
    out = capsys.readouterr().out
    assert "BAD table eval/e1: checksum mismatch" in out
    assert "eval: not counted" in out  # the summary still prints, the bad table named


def test_qgmg_query_sql_and_table_modes(run, cli, capsys, tmp_path):
    pytest.importorskip("duckdb")
    _eval_run(run)
    sql = "SELECT method, avg(final_cost) AS cost FROM eval GROUP BY method ORDER BY method"
    assert cli(["query", run.uri, sql]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["method", "cost"]
    assert lines[2].split() == ["full", "0.02"] and lines[3].split() == ["minimal", "0.2"]
    assert lines[-1] == "(2 rows)"
    argv = ["query", run.uri, "--table", "eval", "--where", "final_cost < 0.1"]
    assert cli(argv + ["--columns", "query_id,omega"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["query_id", "omega"] and lines[2].split() == [
        "q0",
        "[1,1,1,1,1,1,1,1]",
    ]
    csv_path, pq_path = tmp_path / "out.csv", tmp_path / "out.parquet"
    assert cli(argv + ["--out", str(csv_path)]) == 0
    text = csv_path.read_text().splitlines()
    assert len(text) == 3 and text[0].startswith('"query_id","method","omega"')
    assert cli(["query", run.uri, "SELECT * FROM eval", "--out", str(pq_path)]) == 0
    assert pq.read_table(pq_path).num_rows == 3
    capsys.readouterr()
    assert cli(["query", run.uri, "SELECT * FROM nope"]) == 2
    err = capsys.readouterr().err
    assert "nope does not exist" in err and "tables: queries, stage1" in err
    assert cli(["query", run.uri, "--table", "nope"]) == 2
    assert "unknown table 'nope'" in capsys.readouterr().err
    assert cli(["query", run.uri, "SELECT * FROM read_csv('/etc/passwd')"]) == 2


def test_qgmg_query_without_duckdb_says_how_to_get_it(run, cli, capsys, monkeypatch):
    _eval_run(run)
    monkeypatch.setitem(sys.modules, "duckdb", None)
    assert cli(["query", run.uri, "SELECT 1"]) == 2
    assert "pip install 'qgmg[query]'" in capsys.readouterr().err
    assert cli(["query", run.uri, "--table", "eval", "--where", "method = 'minimal'"]) == 0
    assert "(1 row)" in capsys.readouterr().out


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


# --------------------------------------------------------------------------------------------
# a run folder is untrusted input
# --------------------------------------------------------------------------------------------


def _record_file(run, kind, name, shard_id) -> str:
    return run.path(f"manifest/{'tables' if kind == 'table' else 'arrays'}/{name}/{shard_id}.json")


@pytest.mark.parametrize("target", ["../victim", "ABS", "eval/e1.parquet", "eval/../../victim"])
def test_a_record_naming_a_path_outside_its_shard_deletes_nothing(run, tmp_path, target):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "precious.txt").write_text("keep me")
    run.write_rows("eval", "e0", sample_rows("eval", 2, run.dims))
    other = run.write_rows("eval", "e1", sample_rows("eval", 2, run.dims, prefix="r"))
    rec_file = _record_file(run, "table", "eval", "e0")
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
    rec_file = _record_file(run, "arrays", "interactions", "i0")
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
    rec_file = _record_file(run, "table", "stage1", "q0")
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


# --------------------------------------------------------------------------------------------
# one writer per run
# --------------------------------------------------------------------------------------------

_HOLD_SCRIPT = textwrap.dedent(
    """
    import os, sys, time
    from qgmg.store import Run
    run = Run.open({uri!r})
    lock = run.lock()
    lock.acquire()
    print("held", flush=True)
    if {die!r}:
        os._exit(9)  # a driver killed while holding the run
    time.sleep(60)
    """
)


def _hold(run, die: bool) -> subprocess.Popen:
    code = _HOLD_SCRIPT.format(uri=run.uri, die=die)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_driver_is_refused_naming_the_holder(run):
    from qgmg.store.lock import RunLockedError

    holder = _hold(run, die=False)
    try:
        with pytest.raises(
            RunLockedError, match=rf"held by another driver \(host .*, pid {holder.pid}, since"
        ):
            run.lock().acquire()
        with pytest.raises(RunLockedError):
            run.verify(repair=True)  # repair never races a writer
    finally:
        holder.kill()
        holder.wait()
    with run.lock() as lock:  # its holder is gone: taken over at once
        assert lock.took_over["pid"] == holder.pid
        with run.lock():  # the same process may nest
            pass
        assert Run.open(run.uri).lock().holder()["pid"] == os.getpid()
    assert run.lock().holder() is None  # released


def test_a_lock_whose_holder_died_is_taken_over(run):
    dead = _hold(run, die=True)
    dead.wait()
    with run.lock() as lock:
        assert lock.took_over["pid"] == dead.pid


def _create_with_seed(uri: str, cfg: dict, seed: int) -> str:
    try:
        Run.create(uri, cfg, seed=seed)
        return "created"
    except StoreError as e:
        return str(e)


def test_racing_creates_of_one_run_with_different_seeds_leave_exactly_one(tmp_path):
    ctx = multiprocessing.get_context("spawn")
    for attempt in range(3):
        uri = str(tmp_path / f"run{attempt}")
        with ctx.Pool(4) as pool:
            results = pool.starmap(_create_with_seed, [(uri, _cfg(), s) for s in range(4)])
        winner = Run.open(uri).seed
        assert results[winner] == "created", results
        losers = [r for s, r in enumerate(results) if s != winner]
        assert all(f"existing run has seed {winner}" in r for r in losers), results


def _rewrite_one_shard(uri: str, worker: int, n: int) -> int:
    run = Run.open(uri)
    for j in range(n):
        run.write_arrays("interactions", "i0", sample_arrays("interactions", run.dims, seed=j))
    return worker


def test_writers_of_one_zarr_shard_never_fail_and_one_consistent_shard_wins(run):
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(4) as pool:
        assert sorted(pool.starmap(_rewrite_one_shard, [(run.uri, w, 30) for w in range(4)])) == [
            0,
            1,
            2,
            3,
        ]
    (rec,) = run.shards("interactions", "arrays")
    back = run.read_arrays("interactions", "i0")
    seeds = [
        j
        for j in range(30)
        if np.array_equal(back["pos"], sample_arrays("interactions", run.dims, seed=j)["pos"])
    ]
    assert len(seeds) == 1  # one whole write, not a mix of two
    report = run.verify(repair=True)  # losers' data, if any, is an orphan: removed
    assert report.ok and run.verify().orphans == [] and run.read_arrays("interactions", "i0")


# --------------------------------------------------------------------------------------------
# runs of schema v1 (written by an earlier qgmg) stay readable
# --------------------------------------------------------------------------------------------


def _old_run(tmp_path, name: str) -> Run:
    """A copy of the stored run ``tests/data/<name>`` (written by an earlier qgmg)."""
    import shutil

    src = os.path.join(os.path.dirname(__file__), "data", name)
    return Run.open(str(shutil.copytree(src, tmp_path / name)))


@pytest.fixture
def v1_run(tmp_path) -> Run:
    return _old_run(tmp_path, "run_v1")


def test_a_v1_run_reads_with_its_own_schema(v1_run, cli, capsys):
    from qgmg.evaluate import shared_episodes

    assert v1_run.version == 1 and v1_run.read_only and v1_run.verify().ok
    eval_rows = v1_run.read_table("eval").to_pylist()
    assert "episode" not in eval_rows[0] and len(eval_rows) == 2  # v1 rows, as they were
    assert shared_episodes(eval_rows) == {"minimal": "full"}  # named by traj_shard in v1
    stage2 = v1_run.read_table("stage2")
    assert "feasible" not in stage2.column_names
    assert v1_run.training_view().num_rows == stage2.num_rows  # every v1 row is a label
    assert v1_run.read_arrays("queries", "a0")["s1_pos"].shape[0] == 2
    assert cli(["info", v1_run.uri, "--verify"]) == 0
    assert "schema    v1" in capsys.readouterr().out
    assert cli(["query", v1_run.uri, "SELECT count(*) AS n FROM eval"]) == 0


def test_a_v1_run_is_never_written(v1_run):
    with pytest.raises(StoreError, match=r"schema v1, which this qgmg reads but does not write"):
        v1_run.write_rows("stage1", "s9", sample_rows("stage1", 1, v1_run.dims))
    with pytest.raises(StoreError, match="does not write"):
        v1_run.clear("eval")
    with pytest.raises(StoreError, match="does not write"):
        Run.create(v1_run.uri, v1_run.config, seed=v1_run.seed)  # no resuming into it either
    assert v1_run.committed("eval") == {"s0"}


# --------------------------------------------------------------------------------------------
# runs of schema v2 (written by the qgmg before stop reasons and three query streams)
# --------------------------------------------------------------------------------------------


@pytest.fixture
def v2_run(tmp_path) -> Run:
    return _old_run(tmp_path, "run_v2")


def test_a_v2_run_reads_with_its_own_schema(v2_run, cli, capsys):
    assert v2_run.version == 2 and v2_run.read_only and v2_run.verify().ok
    stage2 = v2_run.read_table("stage2")
    assert "stop_reason" not in stage2.column_names and "feasible" in stage2.column_names
    assert stage2.column("feasible").to_pylist() == [True, False]
    view = v2_run.training_view()  # the feasible rows only, as v2 wrote them
    assert view.column("query_id").to_pylist() == ["q0"]
    assert view.column("omega_star").to_pylist() == [[0, 1, 0, 0, 1, 1, 0, 0]]
    assert set(v2_run.read_table("queries").column("split").to_pylist()) == {"train", "test"}
    assert v2_run.load_query("q1")["actions"].shape == (4, 3)
    assert len(v2_run.read_table("eval", filters="method = 'full'")) == 1
    assert cli(["info", v2_run.uri, "--verify"]) == 0
    out = capsys.readouterr().out
    assert "schema    v2" in out and "stage2.feasible: 1 true / 1 false" in out
    assert "stop reasons" not in out  # v2 has no stop_reason column
    assert cli(["query", v2_run.uri, "SELECT count(*) AS n FROM stage2"]) == 0


def test_a_v2_run_is_never_written(v2_run):
    with pytest.raises(StoreError, match=r"schema v2, which this qgmg reads but does not write"):
        row = _stage2_row(8)
        del row["stop_reason"]  # a row as v2 declares it: refused all the same
        v2_run.write_rows("stage2", "s9", [row])
    with pytest.raises(StoreError, match="does not write"):
        Run.create(v2_run.uri, v2_run.config, seed=v2_run.seed)  # no resuming into it either
    assert v2_run.committed("stage2") == {"s0"}
