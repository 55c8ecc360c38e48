"""A tiny generation on a two-node Ray cluster writing to S3, one node killed mid-stage.

Both the cluster (a head and one more node, separate ``ray start`` processes on 127.0.0.1, each
with one CPU, so a pool of two workers has one on each) and the S3 server are started here and
stopped again. The first run loses a node during stage 1; the rerun finishes on the head alone,
and the run holds every planned shard exactly once.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("botocore")
pytest.importorskip("moto")

from servers import RayCluster, S3Server, ray_token  # noqa: E402

from qgmg.store import Run  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
STAGES = ["interactions", "train_dynamics", "queries", "stage1", "stage2"]
# Lean: the tiny preset; a trainer that fits one node's CPU; a hung call gives up in a minute.
SETTINGS = ["ray.trainer_cpus=1", "ray.task_timeout_s=60", "train.max_epochs=2"]


LIMIT_S = 900  # seconds each generation may take


@pytest.fixture
def cluster(tmp_path, monkeypatch):
    s3 = S3Server(tmp_path / "s3").start()
    for k, v in s3.env.items():  # this process reads the run too
        monkeypatch.setenv(k, v)
    s3.bucket("qgmg-nodes")
    nodes = RayCluster("nodes", {**s3.env, **ray_token(tmp_path / "ray")})
    try:
        nodes.add_node(1, head=True)
        nodes.add_node(1)
        yield nodes, s3
    finally:
        nodes.stop()
        s3.stop()


def _generate(nodes: RayCluster, uri: str) -> list[str]:
    cmd = [sys.executable, str(ROOT / "jobs" / "generate.py"), "--preset", "tiny"]
    cmd += ["--out", uri, "--address", nodes.address]
    for s in SETTINGS:
        cmd += ["--set", s]
    return cmd


@pytest.mark.slow
def test_two_node_generation_to_s3_survives_a_killed_node_and_a_rerun_completes(cluster):
    nodes, _s3 = cluster
    uri = "s3://qgmg-nodes/runs/gen"
    first = subprocess.Popen(
        _generate(nodes, uri),
        env=nodes.env,
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    log: list[str] = []
    killed = threading.Event()

    def watch() -> None:
        for line in first.stdout:
            log.append(line)
            if "[stage1] running" in line and not killed.is_set():
                time.sleep(2)  # its items are in flight on both nodes
                nodes.kill_node(nodes.nodes[1])
                killed.set()

    reader = threading.Thread(target=watch, daemon=True)
    reader.start()
    # Generous limits: on 2 loaded cores (three test processes, another cluster beside it) the
    # two one-CPU nodes take several minutes; a hang still fails, with the driver's log.
    try:
        first.wait(timeout=LIMIT_S)
    except subprocess.TimeoutExpired:
        pytest.fail(f"the first run did not end in {LIMIT_S} s:\n" + "".join(log)[-4000:])
    finally:
        if first.poll() is None:
            first.kill()
        reader.join(timeout=10)
    text = "".join(log)
    assert killed.is_set(), text[-4000:]
    # Before the kill both nodes wrote shards: each record names its writer's node.
    run = Run.open(uri)
    writers = {r.writer for r in run.shards("interactions", "arrays")}
    writers |= {r.writer for r in run.shards("queries", "arrays")}
    assert len(writers) == 2 and None not in writers, (writers, text[-4000:])

    # The stage went on without the node (its items retried on the head) or stopped naming
    # them; either way the rerun finishes the run and redoes nothing that was committed.
    again = subprocess.run(
        _generate(nodes, uri),
        env=nodes.env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=LIMIT_S,
    )
    assert again.returncode == 0, (again.stdout + again.stderr)[-4000:]
    if first.returncode == 0:
        assert "[stage1] done" in text and again.stdout.count("up to date, skipped") == 5
    run = Run.open(uri)
    for stage in STAGES:
        mark = run.read_json(f"stages/{stage}.json")
        assert mark["complete"] and mark["committed"] == mark["planned"], (stage, mark)
    assert run.committed("interactions") == {"i00000", "i00001"}
    for table in ("queries", "stage1", "stage2"):
        ids = run.read_table(table, columns=["query_id"]).column("query_id").to_pylist()
        assert ids and len(ids) == len(set(ids)), (table, ids)  # nothing lost or duplicated
    stage1 = set(run.read_table("stage1").column("query_id").to_pylist())
    stage2 = set(run.read_table("stage2").column("query_id").to_pylist())
    queries = run.read_table("queries").to_pylist()
    train = {q["query_id"] for q in queries if q["split"] == "train"}
    assert stage1 == stage2 == train
    assert run.stamp("models/dynamics/best.pt") is not None  # the checkpoint lives in S3
    report = run.verify()
    assert report.ok, report.problems
