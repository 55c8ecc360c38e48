"""The generate workload's storm: the ``tiny`` preset's generation on a two-node Ray cluster on
127.0.0.1, under a nemesis that kills Ray worker processes, the non-head node and the driver,
and (on S3) stalls the driver past its lock; see ``benchmarks.chaos``."""

from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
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

GENERATE_SETTINGS = ["ray.trainer_cpus=1", "ray.task_timeout_s=900", "train.max_epochs=2"]
GENERATE_LOCK = ["store.lock_heartbeat_s=1", "store.lock_stale_s=8"]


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
    tests_path()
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
            proc = start_process(cmd, cluster.env, log)
            while schedule:
                at, kind = schedule[0]
                if wait_for(proc, at):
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
                    kill_process(proc)
                elif kind == "stall":
                    _stall_driver(storm, proc, cmd, cluster.env, log)
                storm.faults[kind] += 1
                if proc.poll() is not None:
                    break
            if proc.poll() is None and not wait_for(proc, 900):
                kill_process(proc)
            if proc.returncode == 0:
                break
            if backend == "s3":  # a killed driver's lock goes stale before a rerun gets it
                time.sleep(float(GENERATE_LOCK[1].split("=")[1]))
        else:
            storm.problems.append(f"did not complete in {max_runs} runs: {log_tail(log, 800)}")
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
    successor = start_process(cmd, env, side)
    deadline = time.monotonic() + 300
    while successor.poll() is None and time.monotonic() < deadline:
        text = log_tail(side, 20000)
        if "] running" in text or "up to date" in text:  # it holds the lock (run_stages)
            break
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGCONT)
    if not wait_for(proc, 600):
        kill_process(proc)
        storm.problems.append("a resumed driver that lost its lock kept running")
    elif "lost the run's lock" in log_tail(log, 20000):
        storm.faults["lock_lost_noticed"] += 1
    else:
        storm.notes.append(f"the stalled driver ended with {proc.returncode}, its lock unlost")
    if not wait_for(successor, 900):
        kill_process(successor)
