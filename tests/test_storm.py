"""Storms: the S3 client under a fault-injecting proxy, a driver that stalls past its lock, and
one short seeded storm on S3 and one on a local disk that fills up, each ending in a run whose
content digests equal a clean run's (``benchmarks/chaos.py`` runs many; ``docs/storm.md``).
"""

from __future__ import annotations

import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

pytest.importorskip("botocore")
pytest.importorskip("moto")

from s3_proxy import S3Proxy  # noqa: E402
from servers import S3Server  # noqa: E402

from qgmg import (
    config,  # noqa: E402
    records,  # noqa: E402
)
from qgmg.store import Run, StoreError  # noqa: E402
from qgmg.store.lock import LockLostError  # noqa: E402
from qgmg.store.objects import ObjectStore, client_settings  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
BUCKET = "qgmg-storm-test"


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    server = S3Server(tmp_path_factory.mktemp("s3")).start()
    try:
        server.bucket(BUCKET)
        yield server
    finally:
        server.stop()


@pytest.fixture
def proxy(s3, monkeypatch):
    """The proxy in front of moto, faults off until a test turns them on; this process's S3
    clients go through it and give up on an answer after one second."""
    px = S3Proxy(s3.endpoint, seed=5, rate=0.0, delay_s=1.5).start()
    for k, v in s3.env.items():
        monkeypatch.setenv(k, v)
    monkeypatch.setenv("AWS_ENDPOINT_URL", px.endpoint)
    monkeypatch.setenv("QGMG_S3_READ_TIMEOUT_S", "1")
    try:
        yield px
    finally:
        px.stop()


def _store(uri: str = f"s3://{BUCKET}/x") -> ObjectStore:
    import pyarrow.fs as pafs

    return ObjectStore.for_uri(uri, pafs.S3FileSystem(scheme="http"))


def _first_only(px: S3Proxy, kind: str) -> None:
    """Fault exactly the next request with ``kind``; forward every later one."""
    px.kinds, px.rate = (kind,), 1.0
    pick = px.pick

    def once(method: str):
        px.pick = lambda m: None
        return pick(method)

    px.pick = once


@pytest.mark.parametrize("kind", ["slowdown", "error", "reset", "delay", "drop"])
def test_a_faulted_conditional_put_is_retried_and_applied_once(proxy, kind):
    store = _store()
    path = f"{BUCKET}/keys/{uuid.uuid4().hex}"
    _first_only(proxy, kind)
    etag = store.create(path, b"mine")
    assert proxy.counts[kind] == 1
    # Applied once: a retry that found its own object (drop, reset, delay) is a success, not a
    # conflict, and the object is what we put.
    assert etag is not None and store.get(path) == (b"mine", etag)
    assert store.create(path, b"another writer") is None  # a real conflict still is one
    _first_only(proxy, kind)
    new = store.replace(path, b"mine, again", etag)
    assert new is not None and store.get(path) == (b"mine, again", new)


def test_a_get_whose_answer_is_cut_midway_is_read_again(proxy):
    # Found by a storm: botocore retries a request until its headers arrive, so a connection
    # reset while the body streamed escaped ObjectStore.get as an error (a driver died on it).
    store = _store()
    path = f"{BUCKET}/keys/{uuid.uuid4().hex}"
    store.put(path, b"x" * 5000)
    _first_only(proxy, "reset")
    assert store.get(path)[0] == b"x" * 5000 and proxy.counts["reset"] == 1


def test_the_retry_budget_is_bounded_and_the_error_names_the_object(proxy, monkeypatch):
    monkeypatch.setenv("QGMG_S3_MAX_ATTEMPTS", "2")
    store = _store()
    proxy.kinds, proxy.rate = ("slowdown",), 1.0
    t0 = time.monotonic()
    with pytest.raises(OSError, match=r"S3 PUT .*/keys/k failed.*SlowDown"):
        store.put(f"{BUCKET}/keys/k", b"x")
    assert proxy.counts["slowdown"] == 2 and time.monotonic() - t0 < 10


def test_a_bad_client_setting_is_one_clear_error(monkeypatch):
    monkeypatch.setenv("QGMG_S3_READ_TIMEOUT_S", "soon")
    with pytest.raises(StoreError, match=r"QGMG_S3_READ_TIMEOUT_S='soon': expected a positive"):
        client_settings()
    monkeypatch.setenv("QGMG_S3_READ_TIMEOUT_S", "2.5")
    assert client_settings()["read_timeout_s"] == 2.5


def test_a_driver_stalled_past_its_lock_stops_writing_and_leaves_the_successor_alone(proxy):
    # A beat that never comes (as in a stopped process), a stale time of one second.
    overrides = {"store.lock_heartbeat_s": 3600.0, "store.lock_stale_s": 1.0}
    cfg = config.to_dict(config.preset("tiny", overrides=overrides))
    run = Run.create(f"s3://{BUCKET}/runs/{uuid.uuid4().hex[:8]}", cfg, seed=1)
    lock_path = f"{run.root}/lock.json"
    with pytest.raises(LockLostError, match="lost the run's lock"):
        with run.lock():
            run.write_json("stages/a.json", {"n": 1})  # held: writes go through
            time.sleep(1.2)  # stalled past the stale time: a successor takes the lock over
            got = run.objects.get(lock_path)
            successor = b'{"host": "other", "pid": 2, "heartbeat": 0, "token": "t2"}\n'
            assert run.objects.replace(lock_path, successor, got[1]) is not None
            run.write_json("stages/b.json", {"n": 2})  # the first write after it stops
    assert run.read_json("stages/a.json") == {"n": 1} and not run.exists("stages/b.json")
    assert run.objects.get(lock_path)[0] == successor  # not released from under its holder


@pytest.mark.slow
def test_a_seeded_storm_on_s3_ends_in_the_clean_runs_digests(tmp_path):
    from benchmarks.chaos_store import store_storm

    storm = store_storm(11, "s3", tmp_path, {}, rate=0.05, shards=4, kinds=["kill", "stall"])
    assert not storm.problems, (storm.problems, storm.notes)
    assert storm.faults["kill"] == 1 and storm.faults["stall"] == 1, storm.faults
    assert storm.faults["lock_lost_noticed"] == 1, storm.notes  # it stopped, the run went on
    assert sum(v for k, v in storm.faults.items() if k.startswith("s3_")) > 0


@pytest.mark.slow
def test_a_seeded_storm_on_a_local_disk_that_fills_up_ends_in_the_clean_runs_digests(tmp_path):
    from benchmarks.chaos_store import mount_tmpfs, store_storm

    probe = tmp_path / "probe"
    probe.mkdir()
    if not mount_tmpfs(probe, "1m"):
        pytest.skip("cannot mount a tmpfs here (needs root and mount rights): no full disk")
    subprocess.run(["umount", "-l", str(probe)], check=True)
    storm = store_storm(12, "local", tmp_path, {}, shards=4, kinds=["kill", "fill"])
    assert not storm.problems, (storm.problems, storm.notes)
    assert storm.faults["kill"] == 1 and storm.faults["fill"] == 1, storm.faults
    assert any("disk full: writer exit" in n and not n.endswith(" 0") for n in storm.notes), (
        storm.notes
    )


@pytest.mark.slow
@pytest.mark.storm
def test_a_generation_storm_on_two_nodes_over_s3_ends_in_the_clean_runs_digests(tmp_path):
    # The whole tiny generation on a two-node cluster through the faulting proxy, with a worker,
    # the non-head node and the driver killed and the driver stalled past its lock: minutes, so
    # `make test-storm` runs it and `make test` leaves it to the benchmark (benchmarks.chaos).
    from benchmarks.chaos_generate import generate_storm

    storm = generate_storm(7, "s3", tmp_path, {})
    assert not storm.problems, (storm.problems, storm.notes)
    # The first fault comes 8-45 s into a generation that takes minutes, so at least it fires;
    # the rest fire until a rerun completes first (their moments are wall-clock).
    assert sum(storm.faults[k] for k in ("worker", "node", "driver", "stall")) >= 1, storm.faults
    assert sum(v for k, v in storm.faults.items() if k.startswith("s3_")) > 0, storm.faults


def test_a_rewritten_interaction_shard_keeps_the_interactions_tables_content(tmp_path):
    from store_helpers import sample_arrays

    run = Run.create(str(tmp_path / "run"), config.to_dict(config.preset("tiny")), seed=1)
    arrays = sample_arrays("interactions", run.dims, seed=3)

    def write_shard() -> str:  # as Worker.interactions writes one shard: arrays, then its row
        run.write_arrays("interactions", "i00000", arrays)
        row = records.interactions_row("i00000", 2, 2, 0, seed=7, wall_s=0.5)
        run.write_rows("interactions", "i00000", [row])
        return run.content_digest("interactions", "table")

    assert write_shard() == write_shard()  # a healed shard: same content, same digest
