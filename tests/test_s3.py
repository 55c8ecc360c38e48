"""Runs on S3: a moto S3 server on 127.0.0.1 (started and stopped here), commits without rename."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import threading
import time
import uuid

import numpy as np
import pyarrow as pa
import pytest

pytest.importorskip("botocore")
pytest.importorskip("moto")

from servers import S3Server  # noqa: E402
from store_helpers import CRASH_SCRIPT, SCHEMA, sample_arrays, sample_rows  # noqa: E402

from qgmg import config  # noqa: E402
from qgmg.faults import CRASH_ENV, CRASH_EXIT  # noqa: E402
from qgmg.store import Run, StoreError  # noqa: E402
from qgmg.store.lock import RunLock, RunLockedError  # noqa: E402
from qgmg.store.manifest import INDEX_FILE, record_path  # noqa: E402
from qgmg.store.objects import ObjectStore  # noqa: E402

BUCKET = "qgmg-test"
TESTS = os.path.dirname(os.path.abspath(__file__))


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """The S3 server, its bucket, and this process's environment pointing at it."""
    server = S3Server(tmp_path_factory.mktemp("s3")).start()
    saved = {k: os.environ.get(k) for k in server.env}
    os.environ.update(server.env)
    try:
        server.bucket(BUCKET)
        yield server
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        server.stop()


@pytest.fixture
def run(s3) -> Run:
    return Run.create(f"s3://{BUCKET}/runs/{uuid.uuid4().hex[:10]}", _cfg(), seed=3)


def _cfg() -> dict:
    return config.to_dict(config.preset("tiny"))


def _keys(s3, prefix: str) -> list[str]:
    resp = s3.client().list_objects_v2(Bucket=BUCKET, Prefix=prefix)
    return sorted(o["Key"] for o in resp.get("Contents", ()))


def _prefix(run: Run) -> str:
    return run.root.split("/", 1)[1] + "/"


# --------------------------------------------------------------------------------------------
# the server itself
# --------------------------------------------------------------------------------------------


def test_the_server_does_conditional_puts_atomically(s3):
    store = ObjectStore(s3.client(), "s3-test")
    path = f"{BUCKET}/raw/{uuid.uuid4().hex}"
    etag = store.create(path, b"one")
    assert etag and store.create(path, b"two") is None and store.get(path) == (b"one", etag)
    assert store.replace(path, b"three", '"0123"') is None  # not the ETag it has
    new = store.replace(path, b"three", etag)
    assert new and new != etag and store.get(path)[0] == b"three"
    assert store.replace(path, b"four", etag) is None  # the old ETag no longer holds
    assert not store.delete(path, etag) and store.delete(path, new) and store.get(path) is None
    assert store.replace(path, b"five", new) is None  # gone: nothing to match
    # Racing creators of one key, each with its own connection: exactly one wins, every time.
    stores = [ObjectStore(s3.client(), "s3-test") for _ in range(8)]
    for _ in range(5):
        key, wins = f"{BUCKET}/raw/{uuid.uuid4().hex}", []
        barrier = threading.Barrier(8)

        def create(i: int, key=key, wins=wins, barrier=barrier) -> None:
            barrier.wait()
            if stores[i].create(key, f"writer {i}".encode()) is not None:
                wins.append(i)

        threads = [threading.Thread(target=create, args=(i,)) for i in range(8)]
        [t.start() for t in threads]
        [t.join() for t in threads]
        assert len(wins) == 1 and store.get(key)[0] == f"writer {wins[0]}".encode()


# --------------------------------------------------------------------------------------------
# round trips
# --------------------------------------------------------------------------------------------


def test_every_table_and_array_group_round_trips_through_s3(s3, run):
    assert run.objects is not None
    for table in SCHEMA.tables:
        rows = sample_rows(table, 5, run.dims, seed=1)
        rec = run.write_rows(table, "s0", rows[:3])
        run.write_rows(
            table, "s1", pa.Table.from_pylist(rows[3:], schema=SCHEMA.table(table).arrow_schema())
        )
        assert rec.path == f"{table}/s0.{rec.commit}.parquet"
        assert run.read_table(table).to_pylist() == rows, table
    for group in SCHEMA.groups:
        arrays = sample_arrays(group, run.dims, seed=2)
        run.write_arrays(group, "a0", arrays)
        back = run.read_arrays(group, "a0")
        for name, arr in arrays.items():
            assert back[name].dtype == arr.dtype and np.array_equal(back[name], arr), name
    again = Run.open(run.uri)  # a fresh reader sees it all, from listings
    assert again.committed("queries") == set()  # rows s0, s1 but arrays a0: not both
    assert again.committed("stage1") == {"s0", "s1"} and again.verify().ok
    keys = _keys(s3, _prefix(run))
    assert not [k for k in keys if k.endswith("/")]  # no folder markers: objects only
    assert f"{_prefix(run)}{record_path('table', 'eval', 's0')}" in keys


def test_endpoint_and_scheme_in_the_uri_serve_without_the_environment(s3, monkeypatch):
    monkeypatch.delenv("AWS_ENDPOINT_URL")
    host = s3.endpoint.removeprefix("http://")
    uri = f"s3://{BUCKET}/runs/{uuid.uuid4().hex[:10]}?endpoint_override={host}&scheme=http"
    run = Run.create(uri, _cfg(), seed=1)
    run.write_rows("stage1", "q0", sample_rows("stage1", 2, run.dims))
    assert Run.open(uri).read_table("stage1").num_rows == 2
    assert run.objects.client.meta.endpoint_url == s3.endpoint


def test_a_rewrite_replaces_the_shard_and_deletes_the_old_data(s3, run):
    first = run.write_rows("eval", "e0", sample_rows("eval", 3, run.dims, seed=1))
    second = run.write_rows("eval", "e0", sample_rows("eval", 2, run.dims, seed=2))
    assert first.commit != second.commit and run.read_table("eval").num_rows == 2
    data = [k for k in _keys(s3, _prefix(run)) if k.startswith(f"{_prefix(run)}eval/")]
    assert data == [f"{_prefix(run)}{second.path}"]
    run.write_arrays("trajectories", "t0", sample_arrays("trajectories", run.dims))
    run.write_arrays("trajectories", "t01", sample_arrays("trajectories", run.dims))
    assert run.clear("eval") == 1 and run.clear("trajectories") == 2
    left = [k for k in _keys(s3, _prefix(run)) if "eval" in k or "trajectories" in k]
    assert left == [] and run.committed("eval") == set()
    run.write_bytes("models/a/best.pt", b"1")
    run.write_bytes("models/ab.pt", b"2")  # shares a prefix with the folder, not its contents
    assert run.remove("models/a") and not run.exists("models/a") and run.exists("models/ab.pt")


@pytest.mark.parametrize("kind", ["table", "arrays"])
def test_a_crash_between_data_and_record_leaves_no_visible_shard_and_a_rerun_heals(s3, run, kind):
    name, sid = ("eval", "e0") if kind == "table" else ("trajectories", "t0")
    old = sample_rows("eval", 3, run.dims) if kind == "table" else None
    if old is not None:  # a committed shard that a crashed rewrite must leave intact
        run.write_rows("eval", "e0", old)
    code = CRASH_SCRIPT.format(tests=TESTS, uri=run.uri, kind=kind)
    env = {**os.environ, CRASH_ENV: "before_record"}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True)
    assert proc.returncode == CRASH_EXIT, proc.stderr.decode()[-2000:]
    reader = Run.open(run.uri)
    if old is not None:
        assert reader.read_table("eval").to_pylist() == old and reader.committed(name) == {sid}
    else:
        assert reader.committed(name) == set()
        with pytest.raises(StoreError, match="no committed shard"):
            reader.read_arrays(name, sid)
    (orphan,) = reader.verify().orphans  # the crashed write's data, named by no record
    assert f"/{name}/{sid}." in orphan
    if kind == "table":
        run.write_rows("eval", "e0", sample_rows("eval", 2, run.dims, seed=9))
        assert reader.read_table("eval").num_rows == 2
    else:
        run.write_arrays("trajectories", "t0", sample_arrays("trajectories", run.dims, seed=9))
        assert reader.read_arrays("trajectories", "t0")
    report = reader.verify(repair=True)
    assert report.ok and report.removed == [orphan] and reader.verify().orphans == []


# --------------------------------------------------------------------------------------------
# two writers of one shard
# --------------------------------------------------------------------------------------------


def _race(uri: str, n: int, write) -> list:
    """``write(run, i)`` by ``n`` writers at once, each its own Run, all of them having read the
    shard's record as it stood before any of them put theirs (so the store alone decides)."""
    barrier = threading.Barrier(n)
    results: list = [None] * n

    def writer(i: int) -> None:
        run = Run.open(uri)
        get, waited = run.objects.get, set()

        def get_then_wait(path: str):
            got = get(path)
            if "/manifest/" in path and not path.endswith(INDEX_FILE) and path not in waited:
                waited.add(path)  # the commit's read of the record, not a loser's reread
                barrier.wait(timeout=30)  # everyone has read the record: now put
            return got

        run.objects.get = get_then_wait
        try:
            results[i] = write(run, i)
        except Exception as e:  # the test asserts on it
            results[i] = e

    threads = [threading.Thread(target=writer, args=(i,)) for i in range(n)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    return results


def test_two_writers_of_one_shard_one_record_wins_and_readers_see_one_whole_shard(s3, run):
    n = 4
    for round_ in range(2):  # the first creates the record, the second replaces it
        seeds = [10 * round_ + i for i in range(n)]

        def write(r: Run, i: int, seeds=seeds):
            arrays = sample_arrays("interactions", r.dims, seed=seeds[i])
            rows = sample_rows("stage1", 2, r.dims, seed=seeds[i])
            return r.write_arrays("interactions", "i0", arrays), r.write_rows("stage1", "q0", rows)

        results = _race(run.uri, n, write)
        assert not [r for r in results if isinstance(r, Exception)], results
        for kind in (0, 1):  # every writer returns the one record that won
            assert len({r[kind].commit for r in results}) == 1
        (rec,) = run.shards("interactions", "arrays")
        assert rec.commit == results[0][0].commit
        back = run.read_arrays("interactions", "i0")
        matches = [
            s
            for s in seeds
            if np.array_equal(back["pos"], sample_arrays("interactions", run.dims, seed=s)["pos"])
        ]
        assert len(matches) == 1  # one whole write, not a mix
        table = run.read_table("stage1").to_pylist()
        assert table in [sample_rows("stage1", 2, run.dims, seed=s) for s in seeds]
        report = run.verify()  # the losers deleted their data, the winner its predecessor's
        assert report.ok and report.orphans == []


# --------------------------------------------------------------------------------------------
# listing at scale: the manifest index
# --------------------------------------------------------------------------------------------


def _counting(run: Run) -> list[str]:
    seen: list[str] = []
    get = run.objects.get

    def counted(path: str):
        seen.append(path)
        return get(path)

    run.objects.get = counted
    return seen


def test_a_compacted_index_spares_one_request_per_record(s3, run):
    rows = sample_rows("stage1", 30, run.dims)
    for i, row in enumerate(rows):
        run.write_rows("stage1", f"q{i:02d}", [row])
    with run.lock():  # the holder compacts when it lets go
        pass
    reader = Run.open(run.uri)
    gets = _counting(reader)
    assert len(reader.shards("stage1")) == 30
    assert gets == [f"{run.root}/manifest/tables/stage1/{INDEX_FILE}"]  # one GET, not 30
    run.write_rows("stage1", "q03", [rows[0]])  # newer than the index
    run.write_rows("stage1", "q99", [rows[1]])
    fresh = Run.open(run.uri)
    gets = _counting(fresh)
    assert len(fresh.shards("stage1")) == 31
    assert sorted(p.rsplit("/", 1)[1] for p in gets) == [INDEX_FILE, "q03.json", "q99.json"]
    assert fresh.read_table("stage1").num_rows == 31 and run.compact() == 1
    assert run.compact() == 0  # nothing changed since


def test_the_index_is_untrusted_input(s3, run):
    run.write_rows("stage1", "q0", sample_rows("stage1", 1, run.dims))
    assert run.compact() == 1
    folder = f"{run.root}/manifest/tables/stage1"
    index = json.loads(run.objects.get(f"{folder}/{INDEX_FILE}")[0])
    index["records"]["q0.json"][1]["path"] = "../../victim.parquet"  # stamp still matches
    run.objects.put(f"{folder}/{INDEX_FILE}", json.dumps(index).encode())
    with pytest.raises(StoreError, match="is not this shard's data path"):
        Run.open(run.uri).shards("stage1")
    run.objects.put(f"{folder}/{INDEX_FILE}", b"{not json")  # a broken index is ignored
    assert [r.shard_id for r in Run.open(run.uri).shards("stage1")] == ["q0"]


# --------------------------------------------------------------------------------------------
# the run's lock on S3
# --------------------------------------------------------------------------------------------


_HOLD_SCRIPT = textwrap.dedent(
    """
    import time
    from qgmg.store import Run
    Run.open({uri!r}).lock().acquire()
    print("held", flush=True)
    time.sleep(60)
    """
)


def _lock(run: Run, **kw) -> RunLock:
    return RunLock(run.fs, run.root, run.uri, objects=run.objects, **kw)


def test_the_lock_on_s3_refuses_a_second_driver_and_takes_over_a_stale_one(s3, run):
    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLD_SCRIPT.format(uri=run.uri)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(RunLockedError, match=rf"pid {holder.pid}, since .* heartbeat"):
            run.lock().acquire()
    finally:
        holder.kill()
        holder.wait()
    # Killed: its lock stays until its heartbeat is stale, then one of two takers wins it.
    path = f"{run.root}/lock.json"
    stale = json.loads(run.objects.get(path)[0])
    stale["heartbeat"] = time.time() - 3600
    run.objects.put(path, json.dumps(stale).encode())
    takers = [_lock(run) for _ in range(2)]
    barrier = threading.Barrier(2)
    outcomes: list = []

    def take(lock: RunLock) -> None:
        get, waited = lock.objects.get, []

        def get_then_wait(p: str):
            got = get(p)
            if not waited:  # the read that judges the lock, not a loser's reread
                waited.append(p)
                barrier.wait(timeout=30)  # both judged the same stale lock
            return got

        lock.objects = ObjectStore(run.objects.client, run.uri)
        lock.objects.get = get_then_wait
        try:
            release, _me = lock._acquire_conditional()
            outcomes.append(("won", lock, release))
        except RunLockedError as e:
            outcomes.append(("lost", str(e), None))

    threads = [threading.Thread(target=take, args=(t,)) for t in takers]
    [t.start() for t in threads]
    [t.join() for t in threads]
    assert sorted(o[0] for o in outcomes) == ["lost", "won"], outcomes
    winner = next(o for o in outcomes if o[0] == "won")
    assert winner[1].took_over["pid"] == holder.pid
    assert "took the run's lock first" in next(o[1] for o in outcomes if o[0] == "lost")
    winner[2]()
    assert run.objects.get(path) is None  # released


def test_a_driver_that_lost_its_lock_stops_beating_and_leaves_its_successor_alone(s3, run):
    lock = _lock(run, heartbeat_s=0.1)
    release, me = lock._acquire_conditional()
    path = f"{run.root}/lock.json"
    first = json.loads(run.objects.get(path)[0])["heartbeat"]
    time.sleep(0.5)
    assert json.loads(run.objects.get(path)[0])["heartbeat"] > first  # it beats
    successor = {"host": "other", "pid": 1, "started": "now", "token": "t", "heartbeat": 0}
    run.objects.put(path, json.dumps(successor).encode())  # taken over behind its back
    time.sleep(0.5)
    release()
    assert json.loads(run.objects.get(path)[0]) == successor


# --------------------------------------------------------------------------------------------
# files written by path: checkpoints, plots
# --------------------------------------------------------------------------------------------


def test_local_dir_round_trips_files_through_the_run_even_when_the_block_raises(s3, run):
    with run.local_dir("models/dynamics") as out:
        (out / "last.pt").write_bytes(b"epoch 1")
        (out / "plots").mkdir()
        (out / "plots" / "loss.png").write_bytes(b"png")
        (out / "best.pt.tmp").write_bytes(b"half")  # a writer's temp file stays behind
    assert run.read_bytes("models/dynamics/last.pt") == b"epoch 1"
    assert run.read_bytes("models/dynamics/plots/loss.png") == b"png"
    assert not run.exists("models/dynamics/best.pt.tmp")
    stamp = run.stamp("models/dynamics/last.pt")
    with pytest.raises(RuntimeError, match="trainer died"):
        with run.local_dir("models/dynamics") as out:
            assert (out / "last.pt").read_bytes() == b"epoch 1"  # resumes from what is there
            (out / "last.pt").write_bytes(b"epoch 2")
            raise RuntimeError("trainer died")
    assert run.read_bytes("models/dynamics/last.pt") == b"epoch 2"  # kept for the resume
    assert run.stamp("models/dynamics/last.pt") not in (None, stamp)
    assert run.stamp("models/nothing.pt") is None
    with run.local_file("models/dynamics/last.pt") as path:
        assert path.read_bytes() == b"epoch 2"
    with pytest.raises(FileNotFoundError):
        with run.local_file("models/nothing.pt"):
            pass


# --------------------------------------------------------------------------------------------
# qgmg info / query over an S3 run
# --------------------------------------------------------------------------------------------


@pytest.fixture
def cli(monkeypatch):
    import qgmg.cli

    monkeypatch.setattr(qgmg.cli, "COMMAND_MODULES", ("qgmg.store.commands",))
    return qgmg.cli.main


def test_qgmg_info_and_query_over_an_s3_run(s3, run, cli, capsys):
    pytest.importorskip("duckdb")
    rows = sample_rows("eval", 4, run.dims, seed=5)
    run.write_rows("eval", "e0", rows[:2])
    run.write_rows("eval", "e1", rows[2:])
    assert cli(["info", run.uri, "--verify"]) == 0
    out = capsys.readouterr().out
    assert f"run       {run.uri}" in out and "verify: 2 shards checked, 0 bad" in out
    assert next(ln for ln in out.splitlines() if ln.startswith("eval ")).split()[1:3] == ["2", "4"]
    assert cli(["query", run.uri, "SELECT count(*) AS n, max(final_cost) AS m FROM eval"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[2].split() == ["4", f"{max(r['final_cost'] for r in rows):.6g}"]
    assert cli(["query", run.uri, "--table", "eval", "--where", "query_id = 'q1'"]) == 0
    assert "(1 row)" in capsys.readouterr().out
    # DuckDB reads only what the store hands it: it may not reach S3 (or files) itself.
    assert cli(["query", run.uri, f"SELECT * FROM read_parquet('{run.uri}/eval/*.parquet')"]) == 2


def test_records_say_who_wrote_them_and_local_runs_keep_their_own_folders(tmp_path):
    run = Run.create(str(tmp_path / "run"), _cfg(), seed=1)
    with pytest.raises(StoreError, match="bad writer"):
        run.writer = "not a name!"
    run.writer = "0f3a" * 14  # a Ray node id
    rec = run.write_rows("stage1", "q0", sample_rows("stage1", 1, run.dims))
    assert rec.writer == "0f3a" * 14 and Run.open(run.uri).shards("stage1")[0].writer == rec.writer
    with run.local_dir("models/dynamics") as out:  # a local run's folder is the folder itself
        assert out == tmp_path / "run" / "models" / "dynamics"
        (out / "best.pt").write_bytes(b"w")
    stamp = run.stamp("models/dynamics/best.pt")
    with run.local_file("models/dynamics/best.pt") as path:
        assert path == out / "best.pt"
    time.sleep(0.01)
    (out / "best.pt").write_bytes(b"w2")
    assert run.stamp("models/dynamics/best.pt") != stamp and run.compact() == 0
