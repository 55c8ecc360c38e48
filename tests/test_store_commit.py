"""The commit protocol: reruns replace a shard, resume skips what is committed, killed and
concurrent writers (real processes) leave nothing partial visible and lose nothing."""

from __future__ import annotations

import json
import multiprocessing
import os
import subprocess
import sys

import numpy as np
import pyarrow.compute as pc
import pytest
from store_helpers import CRASH_SCRIPT, SCHEMA, new_run, sample_arrays, sample_rows, tiny_config

from qgmg.faults import CRASH_ENV, CRASH_EXIT
from qgmg.store import Run, StoreError


@pytest.fixture
def run(tmp_path) -> Run:
    return new_run(tmp_path)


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
        results = pool.starmap(_concurrent_writer, [(uri, tiny_config(), w) for w in range(n)])
    run = Run.open(uri)
    expected = {sid for ids in results for sid in ids}
    assert len(expected) == 3 * n and run.committed("stage1") == expected
    assert run.committed("interactions", "arrays") == {f"w{w}" for w in range(n)}
    table = run.read_table("stage1")
    assert table.num_rows == 2 * 3 * n
    assert pc.count_distinct(table.column("query_id")).as_py() == 2 * 3 * n
    report = run.verify()
    assert report.ok and report.orphans == []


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
