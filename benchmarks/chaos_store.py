"""The store workload's storm: a driver process that takes the run's lock and commits a fixed
plan of shards through the store's own commit path, under a nemesis that SIGKILLs it, stalls it
past its lock (S3) and fills its disk (a local tmpfs); see ``benchmarks.chaos``."""

from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any
from unittest import mock

from benchmarks.chaos_check import check, digests
from benchmarks.chaos_nemesis import (
    BUCKET,
    PROXY_DELAY_S,
    READ_TIMEOUT_S,
    ROOT,
    Storm,
    kill_process,
    log_tail,
    start_process,
    tests_path,
    wait_for,
)

SHARDS = 8  # the store workload's plan: shards per table
# The store workload's lock beats fast and goes stale soon, so a stall costs seconds, not minutes.
LOCK = {"store.lock_heartbeat_s": 0.3, "store.lock_stale_s": 2.0}


def store_config() -> dict[str, Any]:
    """The store workload's run config: the tiny preset with a fast, soon-stale lock."""
    from qgmg import config

    return config.to_dict(config.preset("tiny", overrides=LOCK))


def writer_main(uri: str, seed: int, shards: int, pause_s: float) -> int:
    """The store workload's driver: commit every planned shard not yet committed, then mark the
    run complete. Each shard's content comes from (seed, shard id) alone, as a stage's does."""
    tests_path()
    from store_helpers import sample_arrays, sample_rows

    from qgmg.store import Run

    run = Run.create(uri, store_config(), seed=seed)
    with run.lock():
        print(f"storm writer {os.getpid()} holds the lock", flush=True)  # the nemesis's cue
        done = {name: run.committed(name) for name in ("queries", "stage1")}
        for i in range(shards):
            sid = f"s{i:03d}"
            rows_seed = seed * 1000 + i
            if sid not in done["queries"]:
                rows = sample_rows("queries", 2, run.dims, seed=rows_seed, prefix=f"{sid}q")
                run.write_rows("queries", sid, rows)
                run.write_arrays("queries", sid, sample_arrays("queries", run.dims, rows_seed, 2))
            if sid not in done["stage1"]:
                rows = sample_rows("stage1", 2, run.dims, seed=rows_seed + 1, prefix=f"{sid}q")
                run.write_rows("stage1", sid, rows)
            time.sleep(pause_s)  # a stage's work between commits: windows for the nemesis
        run.write_json("stages/storm.json", {"complete": True, "committed": shards})
    return 0


def _writer_cmd(uri: str, seed: int, shards: int, pause_s: float) -> list[str]:
    return [
        sys.executable,
        "-m",
        "benchmarks.chaos",
        "--writer",
        uri,
        str(seed),
        str(shards),
        str(pause_s),
    ]


def _holding(proc: subprocess.Popen, log: Path, timeout_s: float = 120.0) -> bool:
    """Wait until the store workload's driver ``proc`` says it holds the lock (False: it ended
    first, refused or done)."""
    cue = f"storm writer {proc.pid} holds the lock"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        if cue in log_tail(log, 4000):
            return True
        time.sleep(0.02)
    return False


def run_store_storm(
    storm: Storm,
    uri: str,
    env: dict[str, str],
    log: Path,
    *,
    stall: bool,
    fill: Callable[[], Callable[[], None]] | None = None,
    events: int = 4,
    shards: int = SHARDS,
    kinds: list[str] | None = None,
    max_runs: int = 20,
) -> None:
    """Drive the store workload at ``uri`` to completion under ``events`` seeded faults (or the
    nemesis faults ``kinds``, in that order, at seeded moments)."""
    rng = random.Random(storm.seed)
    pool = ["kill", "kill"] + (["stall"] if stall else []) + (["fill"] if fill else [])
    kinds = kinds if kinds is not None else [rng.choice(pool) for _ in range(events)]
    pause = 0.15
    # Moments after the driver took the lock, spread over the time its writes take.
    span = shards * (pause + 0.1)
    # A full disk early in the writes: one that fills after the last write hits nothing.
    schedule = [(rng.uniform(0.05, 0.3 if k == "fill" else 0.9) * span, k) for k in kinds]
    cmd = _writer_cmd(uri, storm.seed, shards, pause)
    for attempt in range(max_runs):
        if attempt:
            storm.reruns += 1
        proc = start_process(cmd, env, log)
        if schedule and _holding(proc, log):
            at, kind = schedule.pop(0)
            if not wait_for(proc, at):
                storm.faults[kind] += 1
                if kind == "kill":
                    kill_process(proc)
                    if stall:  # on S3 the killed driver's lock must go stale first
                        time.sleep(LOCK["store.lock_stale_s"])
                elif kind == "stall":
                    _stall(storm, proc, cmd, env, log)
                else:
                    free = fill()
                    finished = wait_for(proc, 30)
                    storm.notes.append(f"disk full: writer exit {proc.returncode}")
                    if not finished:
                        kill_process(proc)
                    free()
                continue
        if wait_for(proc, 120) and proc.returncode == 0:
            return
        kill_process(proc)
    storm.problems.append(f"did not complete in {max_runs} runs: {log_tail(log, 800)}")


def _stall(storm: Storm, proc: subprocess.Popen, cmd: list[str], env, log: Path) -> None:
    """Stop the driver past its lock's stale time, let a successor take the run, resume the
    first: it must stop with 'lost the run's lock' (or find the run taken) and write nothing."""
    os.kill(proc.pid, signal.SIGSTOP)
    time.sleep(LOCK["store.lock_stale_s"] + 0.5)
    successor = start_process(cmd, env, log)
    if _holding(successor, log):  # the successor took the stale lock over: now resume the first
        time.sleep(0.3)
    else:
        storm.notes.append(f"the successor ended with {successor.returncode} before the lock")
    os.kill(proc.pid, signal.SIGCONT)
    ended = wait_for(proc, 30)
    if not ended:
        kill_process(proc)
        storm.problems.append("a resumed driver that lost its lock kept running")
    elif "lost the run's lock" in log_tail(log, 20000):
        storm.faults["lock_lost_noticed"] += 1
    else:  # stopped before it took the lock, or after its last write: nothing to notice
        storm.notes.append(f"the stalled driver ended with {proc.returncode}, its lock unlost")
    if not wait_for(successor, 120) or successor.returncode != 0:
        kill_process(successor)  # the next run of the loop heals it


def clean_digests(seed: int, shards: int, work: Path, cache: dict) -> dict[str, str]:
    """The digests of the store workload's clean run (no faults) for a seed, made once per seed
    and reused (content digests do not depend on the backend that holds the content)."""
    key = ("store", seed, shards)
    if key not in cache:
        folder = work / f"clean-{seed}"
        cmd = _writer_cmd(str(folder), seed, shards, 0.0)
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        subprocess.run(cmd, env=env, cwd=ROOT, check=True, capture_output=True, timeout=300)
        cache[key] = digests(str(folder))
        shutil.rmtree(folder, ignore_errors=True)
    return cache[key]


def store_storm(
    seed: int,
    backend: str,
    work: Path,
    clean_cache: dict,
    *,
    rate: float = 0.05,
    events: int = 4,
    shards: int = SHARDS,
    kinds: list[str] | None = None,
) -> Storm:
    """One store-workload storm on ``backend`` ('s3' or 'local') under ``work``."""
    tests_path()
    t0 = time.perf_counter()
    storm = Storm(seed, "store", backend)
    work.mkdir(parents=True, exist_ok=True)
    log = work / "storm.log"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    clean = clean_digests(seed, shards, work, clean_cache)
    opts = {"events": events, "shards": shards, "kinds": kinds}
    if backend == "s3":
        from s3_proxy import S3Proxy
        from servers import S3Server

        s3 = S3Server(work / "s3").start()
        proxy = None
        try:
            s3.bucket(BUCKET)
            proxy = S3Proxy(s3.endpoint, seed, rate, delay_s=PROXY_DELAY_S).start()
            storm_env = {**env, **s3.env, "AWS_ENDPOINT_URL": proxy.endpoint}
            storm_env["QGMG_S3_READ_TIMEOUT_S"] = str(READ_TIMEOUT_S)
            uri = f"s3://{BUCKET}/storm-{seed}"
            run_store_storm(storm, uri, storm_env, log, stall=True, **opts)
            proxy.enabled = False
            storm.faults.update({f"s3_{k}": v for k, v in proxy.counts.items()})
            with mock.patch.dict(os.environ, s3.env):  # this process reads the run too
                storm.problems += check(uri, clean)
        finally:
            if proxy is not None:
                proxy.stop()
            s3.stop()
    else:
        folder = work / "disk"
        folder.mkdir(exist_ok=True)
        fill = None
        mounted = mount_tmpfs(folder, "64m")
        if mounted:
            fill = lambda: _fill(folder)  # noqa: E731
        else:
            storm.notes.append("no tmpfs (mount refused): the full-disk fault was left out")
            if kinds:
                opts["kinds"] = [k for k in kinds if k != "fill"]
        try:
            uri = str(folder / "run")
            run_store_storm(storm, uri, env, log, stall=False, fill=fill, **opts)
            storm.problems += check(uri, clean)
        finally:
            if mounted:
                subprocess.run(["umount", "-l", str(folder)], capture_output=True)
    storm.wall_s = time.perf_counter() - t0
    return storm


def mount_tmpfs(folder: Path, size: str) -> bool:
    """Mount a tmpfs of ``size`` at ``folder``; False where this process may not."""
    if not shutil.which("mount") or (hasattr(os, "geteuid") and os.geteuid() != 0):
        return False
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)], capture_output=True
    )
    return done.returncode == 0


def _fill(folder: Path) -> Callable[[], None]:
    """Fill the file system of ``folder`` to the last byte; returns what frees the space."""
    ballast = folder / "ballast"
    with open(ballast, "wb", buffering=0) as f:
        block = b"\0" * (1 << 20)
        try:
            while True:
                f.write(block)
                f.flush()
        except OSError:
            pass
        try:
            while True:  # the last partial megabyte, so not even a record fits
                f.write(b"\0" * 4096)
                f.flush()
        except OSError:
            pass
    return lambda: ballast.unlink(missing_ok=True)
