"""Storms: a run written under a seeded schedule of faults, rerun until it completes, then
checked against a clean run of the same seed.

    python -m benchmarks.chaos --storms N [--workload store|generate] [--backend s3|local]
                               [--seed S] [--json]

A storm is one workload, driven by a *nemesis* that draws its schedule from the storm's seed:

- ``store``: a driver process that takes the run's lock and commits a fixed plan of shards
  (rows of ``queries`` and ``stage1``, arrays of ``queries``) through the store's own commit path,
  each shard's content derived from the run seed and its id, as a stage's workers do. The nemesis
  SIGKILLs the driver at random moments (also during the reruns that heal earlier kills) and, on
  S3, stops it (SIGSTOP) past the lock's stale time, lets a successor take the run over, then
  resumes it: it must find it lost the lock and stop writing. On a local folder it fills the disk
  mid-run (a small tmpfs where this process may mount one), then frees the space.
- ``generate``: the ``tiny`` preset's generation (interactions -> train_dynamics -> queries ->
  stage1 -> stage2, each stage boundary crossed) on a two-node Ray cluster on 127.0.0.1 (a head
  and one more node of one CPU each), whose nemesis kills Ray worker processes, the non-head
  node (started again for the rerun) and the driver, and stalls the driver past the lock.

On S3 every request of every process goes through ``tests/s3_proxy.py`` in front of moto, which
answers a seeded fraction with 503/500, resets connections mid-answer, holds answers past the
client's read timeout and drops answers to applied writes. Reruns continue until the driver
exits 0. The invariant (``check``): every table's and array group's content digest equals the
clean run's; ``verify`` finds no record naming missing or corrupt data; after ``verify --repair``
no data is left without a record; no query id appears twice in a table; ``failures/`` is empty.

``--json`` prints one line per storm, then last
``{"bench": "chaos", "storms": N, "faults": {kind: count}, "reruns": .., "mismatches": .., ...}``.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from unittest import mock

ROOT = Path(__file__).resolve().parents[1]
TESTS = ROOT / "tests"
BUCKET = "qgmg-storm"
SHARDS = 8  # the store workload's plan: shards per table
# The storm's client gives up on an answer after READ_TIMEOUT_S; the proxy's delayed answers
# come later than that, so each is a timeout and a retry.
READ_TIMEOUT_S, PROXY_DELAY_S = 1.0, 1.5
# The store workload's lock beats fast and goes stale soon, so a stall costs seconds, not minutes.
LOCK = {"store.lock_heartbeat_s": 0.3, "store.lock_stale_s": 2.0}
GENERATE_SETTINGS = ["ray.trainer_cpus=1", "ray.task_timeout_s=900", "train.max_epochs=2"]
GENERATE_LOCK = ["store.lock_heartbeat_s=1", "store.lock_stale_s=8"]
STAGES = ("interactions", "train_dynamics", "queries", "stage1", "stage2")


def _tests_path() -> None:
    if str(TESTS) not in sys.path:
        sys.path.insert(0, str(TESTS))


# --------------------------------------------------------------------------------------------
# the store workload: one driver process committing a fixed plan of shards
# --------------------------------------------------------------------------------------------


def store_config() -> dict[str, Any]:
    """The store workload's run config: the tiny preset with a fast, soon-stale lock."""
    from qgmg import config as C

    return C.to_dict(C.preset("tiny", overrides=LOCK))


def writer_main(uri: str, seed: int, shards: int, pause_s: float) -> int:
    """The store workload's driver: commit every planned shard not yet committed, then mark the
    run complete. Each shard's content comes from (seed, shard id) alone, as a stage's does."""
    _tests_path()
    from test_store import sample_arrays, sample_rows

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


# --------------------------------------------------------------------------------------------
# the invariant
# --------------------------------------------------------------------------------------------


def digests(uri: str) -> dict[str, str]:
    """Content digest of every table and array group of a run (the store's own digest)."""
    from qgmg.store import Run

    run = Run.open(uri)
    out = {f"table:{t}": run.content_digest(t, "table") for t in run.schema.tables}
    out |= {f"arrays:{g}": run.content_digest(g, "arrays") for g in run.schema.groups}
    return out


def check(uri: str, clean: dict[str, str]) -> list[str]:
    """What is wrong with a finished run against a clean run's digests ([] if nothing)."""
    from qgmg.store import Run
    from qgmg.store import fs as sfs

    run = Run.open(uri)
    problems = []
    before = run.verify()
    problems += [f"record without its data: {p}" for p in before.problems]
    run.verify(repair=True)  # a killed writer's data without a record is removed here
    after = run.verify()
    problems += [f"orphan after repair: {p}" for p in after.orphans]
    problems += [f"problem after repair: {p}" for p in after.problems]
    got = digests(uri)
    problems += [
        f"{k}: digest {got.get(k)} != clean {v}" for k, v in clean.items() if got.get(k) != v
    ]
    for table in run.schema.tables:
        spec = run.schema.table(table)
        if "query_id" not in [c.name for c in spec.columns] or not run.shards(table):
            continue
        ids = run.read_table(table, columns=["query_id"]).column("query_id").to_pylist()
        if table != "eval" and len(ids) != len(set(ids)):
            problems.append(f"{table}: a query id appears twice")
    left = [i.path for i in sfs.list_dir(run.fs, sfs.join(run.root, "failures"))]
    problems += [f"failure record left: {p}" for p in left]
    return problems


# --------------------------------------------------------------------------------------------
# the nemesis
# --------------------------------------------------------------------------------------------


@dataclass
class Storm:
    """One storm's outcome: faults by kind (proxy and nemesis), reruns, what the check found."""

    seed: int
    workload: str
    backend: str
    faults: Counter = field(default_factory=Counter)
    reruns: int = 0
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    wall_s: float = 0.0

    def line(self) -> dict[str, Any]:
        return {
            "bench": "chaos_storm",
            "seed": self.seed,
            "workload": self.workload,
            "backend": self.backend,
            "faults": dict(sorted(self.faults.items())),
            "reruns": self.reruns,
            "mismatch": bool(self.problems),
            "problems": self.problems[:5],
            "notes": self.notes,
            "wall_s": round(self.wall_s, 1),
        }


def _start(cmd: list[str], env: dict[str, str], log: Path) -> subprocess.Popen:
    out = open(log, "ab")  # noqa: SIM115 (the child keeps it)
    out.write(f"\n=== {' '.join(cmd)}\n".encode())
    out.flush()
    return subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)


def _wait(proc: subprocess.Popen, seconds: float) -> bool:
    """Whether ``proc`` ended within ``seconds``."""
    try:
        proc.wait(timeout=seconds)
        return True
    except subprocess.TimeoutExpired:
        return False


def _kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL) if _own_group(proc) else proc.kill()
        proc.wait()


def _own_group(proc: subprocess.Popen) -> bool:
    try:
        return os.getpgid(proc.pid) == proc.pid
    except ProcessLookupError:
        return False


def _holding(proc: subprocess.Popen, log: Path, timeout_s: float = 120.0) -> bool:
    """Wait until the store workload's driver ``proc`` says it holds the lock (False: it ended
    first, refused or done)."""
    cue = f"storm writer {proc.pid} holds the lock"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        if cue in _tail(log, 4000):
            return True
        time.sleep(0.02)
    return False


def _tail(log: Path, n: int = 3000) -> str:
    try:
        return log.read_text(errors="replace")[-n:]
    except OSError:
        return ""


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
    schedule = [(rng.uniform(0.05, 0.9) * span, kind) for kind in kinds]
    cmd = _writer_cmd(uri, storm.seed, shards, pause)
    for attempt in range(max_runs):
        if attempt:
            storm.reruns += 1
        proc = _start(cmd, env, log)
        if schedule and _holding(proc, log):
            at, kind = schedule.pop(0)
            if not _wait(proc, at):
                storm.faults[kind] += 1
                if kind == "kill":
                    _kill(proc)
                    if stall:  # on S3 the killed driver's lock must go stale first
                        time.sleep(LOCK["store.lock_stale_s"])
                elif kind == "stall":
                    _stall(storm, proc, cmd, env, log)
                else:
                    free = fill()
                    finished = _wait(proc, 30)
                    storm.notes.append(f"disk full: writer exit {proc.returncode}")
                    if not finished:
                        _kill(proc)
                    free()
                continue
        if _wait(proc, 120) and proc.returncode == 0:
            return
        _kill(proc)
    storm.problems.append(f"did not complete in {max_runs} runs: {_tail(log, 800)}")


def _stall(storm: Storm, proc: subprocess.Popen, cmd: list[str], env, log: Path) -> None:
    """Stop the driver past its lock's stale time, let a successor take the run, resume the
    first: it must stop with 'lost the run's lock' (or find the run taken) and write nothing."""
    os.kill(proc.pid, signal.SIGSTOP)
    time.sleep(LOCK["store.lock_stale_s"] + 0.5)
    successor = _start(cmd, env, log)
    if _holding(successor, log):  # the successor took the stale lock over: now resume the first
        time.sleep(0.3)
    else:
        storm.notes.append(f"the successor ended with {successor.returncode} before the lock")
    os.kill(proc.pid, signal.SIGCONT)
    ended = _wait(proc, 30)
    if not ended:
        _kill(proc)
        storm.problems.append("a resumed driver that lost its lock kept running")
    elif "lost the run's lock" in _tail(log, 20000):
        storm.faults["lock_lost_noticed"] += 1
    else:  # stopped before it took the lock, or after its last write: nothing to notice
        storm.notes.append(f"the stalled driver ended with {proc.returncode}, its lock unlost")
    if not _wait(successor, 120) or successor.returncode != 0:
        _kill(successor)  # the next run of the loop heals it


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
    _tests_path()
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
        mounted = _mount_tmpfs(folder, "64m")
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


def _mount_tmpfs(folder: Path, size: str) -> bool:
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


# --------------------------------------------------------------------------------------------
# the generate workload: a tiny generation on a two-node Ray cluster
# --------------------------------------------------------------------------------------------


def _generate_cmd(uri: str, seed: int, address: str, stale: bool) -> list[str]:
    cmd = [sys.executable, str(ROOT / "jobs" / "generate.py"), "--preset", "tiny", "--out", uri]
    cmd += ["--address", address, "--set", f"seed={seed}"]
    for setting in GENERATE_SETTINGS + GENERATE_LOCK:
        cmd += ["--set", setting]
    return cmd


def generate_clean(seed: int, work: Path, cache: dict) -> dict[str, str]:
    """The digests of a clean tiny generation of ``seed`` (local Ray, local folder), made once
    per seed and reused."""
    key = ("generate", seed)
    if key not in cache:
        folder = work / f"clean-{seed}"
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        cmd = _generate_cmd(str(folder), seed, "local", False)
        for _ in range(3):  # no faults injected; a rerun only resumes what a slow item missed
            done = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True)
            if done.returncode == 0:
                break
        else:
            raise RuntimeError(f"the clean generation failed: {done.stdout[-2000:]}")
        cache[key] = digests(str(folder))
        shutil.rmtree(folder, ignore_errors=True)
    return cache[key]


def _workers_of(base: Path) -> list[int]:
    """Pids of the Ray worker processes of a cluster (its actors and tasks): children of its
    nodes' raylets that Ray named ``ray::...`` (its agents aside)."""
    procs: dict[int, tuple[int, str]] = {}
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            ppid = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        procs[int(pid)] = (ppid, cmd)
    raylets = {p for p, (_, cmd) in procs.items() if "raylet/raylet" in cmd and str(base) in cmd}
    return sorted(
        p
        for p, (ppid, cmd) in procs.items()
        if ppid in raylets and cmd.startswith("ray::") and "Agent" not in cmd
    )


def generate_storm(
    seed: int,
    backend: str,
    work: Path,
    clean_cache: dict,
    *,
    rate: float = 0.05,
    events: int = 6,
    max_runs: int = 25,
) -> Storm:
    """One storm over a tiny generation on a two-node cluster: seeded kills of workers, of the
    non-head node and of the driver, and (on S3) a driver stalled past its lock."""
    _tests_path()
    from s3_proxy import S3Proxy
    from servers import RayCluster, S3Server, ray_token

    t0 = time.perf_counter()
    storm = Storm(seed, "generate", backend)
    work.mkdir(parents=True, exist_ok=True)
    log = work / "storm.log"
    clean = generate_clean(seed, work, clean_cache)
    rng = random.Random(seed)
    pool = ["worker", "worker", "node", "driver"] + (["stall"] if backend == "s3" else [])
    # Every kind once, in a seeded order, then seeded extras: each storm has each fault.
    kinds = rng.sample(pool, len(pool)) + [rng.choice(pool) for _ in range(events - len(pool))]
    schedule = [(rng.uniform(8.0, 45.0), kind) for kind in kinds]
    env = {"PYTHONPATH": str(ROOT)}
    s3 = proxy = None
    if backend == "s3":
        s3 = S3Server(work / "s3").start()
        s3.bucket(BUCKET)
        proxy = S3Proxy(s3.endpoint, seed, rate, delay_s=PROXY_DELAY_S).start()
        env |= {**s3.env, "AWS_ENDPOINT_URL": proxy.endpoint}
        env["QGMG_S3_READ_TIMEOUT_S"] = str(READ_TIMEOUT_S)
        uri = f"s3://{BUCKET}/gen-{seed}"
    else:
        uri = str(work / "run")
    cluster = RayCluster(f"storm{seed}", {**env, **ray_token(work / "ray")})
    try:
        cluster.add_node(1, head=True)
        extra = cluster.add_node(1)
        cmd = _generate_cmd(uri, seed, cluster.address, True)
        for attempt in range(max_runs):
            if attempt:
                storm.reruns += 1
            if extra is None:  # a lost node comes back (a spot node replaced) for the rerun
                extra = cluster.add_node(1)
            proc = _start(cmd, cluster.env, log)
            while schedule:
                at, kind = schedule[0]
                if _wait(proc, at):
                    break  # ended before this fault's moment: the fault waits for the rerun
                schedule.pop(0)
                _note(log, f"nemesis: {kind} at {at:.1f} s into driver {proc.pid}")
                if kind == "worker":
                    pids = _workers_of(cluster.base)
                    if not pids:
                        continue
                    victim = rng.choice(pids)
                    _note(log, f"nemesis: SIGKILL worker {victim}: {_cmdline(victim)[:160]}")
                    _kill_pid(victim)
                elif kind == "node":
                    cluster.kill_node(extra)
                    extra = None
                elif kind == "driver":
                    _kill(proc)
                elif kind == "stall":
                    _stall_driver(storm, proc, cmd, cluster.env, log)
                storm.faults[kind] += 1
                if proc.poll() is not None:
                    break
            if proc.poll() is None and not _wait(proc, 900):
                _kill(proc)
            if proc.returncode == 0:
                break
            if backend == "s3":  # a killed driver's lock goes stale before a rerun gets it
                time.sleep(float(GENERATE_LOCK[1].split("=")[1]))
        else:
            storm.problems.append(f"did not complete in {max_runs} runs: {_tail(log, 800)}")
        if proxy is not None:
            proxy.enabled = False
            storm.faults.update({f"s3_{k}": v for k, v in proxy.counts.items()})
        with mock.patch.dict(os.environ, s3.env if s3 is not None else {}):
            if not storm.problems:
                storm.problems += check(uri, clean)
    finally:
        cluster.stop()
        if proxy is not None:
            proxy.stop()
        if s3 is not None:
            s3.stop()
    storm.wall_s = time.perf_counter() - t0
    return storm


def _note(log: Path, text: str) -> None:
    with open(log, "a") as f:
        f.write(f"{time.strftime('%H:%M:%S')} {text}\n")


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return "?"


def _kill_pid(pid: int) -> None:
    try:
        os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def _stall_driver(storm: Storm, proc: subprocess.Popen, cmd: list[str], env, log: Path) -> None:
    """Stop the generation's driver past its lock's stale time, start a successor, resume the
    first: it must stop (lost lock) while the successor goes on; the successor is then left to
    the storm's loop as its driver."""
    stale = float(GENERATE_LOCK[1].split("=")[1])
    os.kill(proc.pid, signal.SIGSTOP)
    time.sleep(stale + 1.0)
    side = log.with_name(f"successor-{proc.pid}.log")
    successor = _start(cmd, env, side)
    deadline = time.monotonic() + 300
    while successor.poll() is None and time.monotonic() < deadline:
        text = _tail(side, 20000)
        if "] running" in text or "up to date" in text:  # it holds the lock (run_stages)
            break
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGCONT)
    if not _wait(proc, 600):
        _kill(proc)
        storm.problems.append("a resumed driver that lost its lock kept running")
    elif "lost the run's lock" in _tail(log, 20000):
        storm.faults["lock_lost_noticed"] += 1
    else:
        storm.notes.append(f"the stalled driver ended with {proc.returncode}, its lock unlost")
    if not _wait(successor, 900):
        _kill(successor)


# --------------------------------------------------------------------------------------------
# entry point
# --------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.chaos", description=__doc__.splitlines()[0]
    )
    parser.add_argument(
        "--storms", type=int, default=3, help="storms to run (seeds seed..seed+N-1)"
    )
    parser.add_argument("--workload", choices=("store", "generate"), default="store")
    parser.add_argument("--backend", choices=("s3", "local", "both"), default="both")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--rate", type=float, default=0.05, help="fraction of S3 requests faulted")
    parser.add_argument("--json", action="store_true")
    parser.add_argument(
        "--writer", nargs=4, metavar=("URI", "SEED", "SHARDS", "PAUSE"), help=argparse.SUPPRESS
    )
    args = parser.parse_args(argv)
    if args.writer:
        uri, seed, shards, pause = args.writer
        return writer_main(uri, int(seed), int(shards), float(pause))
    if args.storms < 1:
        parser.error(f"--storms must be at least 1, got {args.storms}")
    backends = ("s3", "local") if args.backend == "both" else (args.backend,)
    t0 = time.perf_counter()
    faults: Counter = Counter()
    reruns = mismatches = 0
    clean: dict = {}
    work = Path(tempfile.mkdtemp(prefix="qgmg-chaos-"))
    try:
        for i in range(args.storms):
            seed = args.seed + i
            backend = backends[i % len(backends)]
            if args.workload == "store":
                storm = store_storm(seed, backend, work / f"storm{i}", clean, rate=args.rate)
            else:
                storm = generate_storm(seed, backend, work / f"storm{i}", clean, rate=args.rate)
            faults.update(storm.faults)
            reruns += storm.reruns
            mismatches += bool(storm.problems)
            if args.json:
                print(json.dumps(storm.line()), flush=True)
            else:
                verdict = f"MISMATCH {storm.problems[:3]}" if storm.problems else "same digests"
                print(
                    f"storm {seed} ({backend}): {dict(storm.faults)}, {storm.reruns} reruns, "
                    f"{verdict}",
                    flush=True,
                )
    finally:
        shutil.rmtree(work, ignore_errors=True)
    summary = {
        "bench": "chaos",
        "storms": args.storms,
        "faults": dict(sorted(faults.items())),
        "reruns": reruns,
        "mismatches": mismatches,
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    print(json.dumps(summary) if args.json else summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
