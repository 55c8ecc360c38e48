"""Fan-out over Ray actors: completion, retries on worker death, recorded errors, progress."""

import io
import ipaddress
import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import ray

from qgmg import orchestrate
from qgmg.config import ConfigError
from qgmg.errors import run_guarded

ROOT = Path(__file__).resolve().parents[1]

# Workers cannot import this test module: ship its classes by value.
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])


class Squarer:
    """A toy worker: squares numbers; dies, raises or blocks on request (deaths and blocks are
    one-shot: only an item's first attempt)."""

    def __init__(self, marker_dir: str) -> None:
        self.marker_dir = Path(marker_dir)

    def pid(self, _payload=None) -> int:
        return os.getpid()

    def run(self, payload: dict) -> dict:
        x = payload["x"]
        if payload.get("die"):
            marker = self.marker_dir / f"died-{x}"
            if not marker.exists():  # only the first attempt dies
                marker.write_text("1")
                os._exit(1)
        if payload.get("raise"):
            raise ValueError(f"bad item {x}")
        if payload.get("block"):
            started = self.marker_dir / f"started-{x}"
            if not started.exists():  # the first attempt says it started, then never returns
                started.write_text(str(os.getpid()))
                _wait_for(self.marker_dir / f"release-{x}", 120.0)
                raise RuntimeError(f"item {x} was never stopped")
        out = self.marker_dir / f"result-{x}.json"  # tasks persist their own results
        out.write_text(json.dumps({"x": x, "y": x * x}))
        return {"x": x, "path": str(out), "pid": os.getpid()}


def _wait_for(path: Path, limit_s: float) -> bool:
    """Wait until ``path`` exists (True) or ``limit_s`` passes (False): the tests below wait on
    such markers, never on a timer that races the work."""
    import time

    deadline = time.monotonic() + limit_s
    while not path.exists():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


class BrokenWorker:
    """A worker whose constructor raises, like one asked for CUDA on a CPU node."""

    def __init__(self, marker_dir: str) -> None:
        Path(marker_dir, f"built-{os.getpid()}").write_text("1")
        raise ValueError("sim.arch=cuda, but this node has no CUDA device")

    def run(self, payload: dict) -> dict:
        return payload


def _train_on_a_bad_config() -> None:
    raise ConfigError("train.lr=2.0 is out of range: allowed [1e-07, 1.0]")


@pytest.fixture(scope="module")
def ray_local():
    orchestrate.init_ray("local", num_cpus=2, object_store_gib=0.2)
    yield
    ray.shutdown()


def _pool(tmp_path, n=2):
    return orchestrate.make_pool(
        orchestrate.PoolSpec(Squarer, args=(str(tmp_path),), n_workers=n, num_cpus=1)
    )


def test_every_item_completes_once(ray_local, tmp_path):
    pool = _pool(tmp_path)
    items = [(f"i{x}", {"x": x}) for x in range(10)]
    outs = orchestrate.fan_out(pool, "run", items, max_in_flight=3)
    assert sorted(o.item_id for o in outs) == sorted(i for i, _ in items)
    assert all(o.ok and o.attempts == 1 for o in outs)
    assert {o.result["x"] for o in outs} == set(range(10))


def test_a_worker_that_dies_mid_run_is_retried_without_duplicates(ray_local, tmp_path):
    pool = _pool(tmp_path)
    items = [(f"i{x}", {"x": x, "die": x in (2, 5)}) for x in range(8)]
    outs = orchestrate.fan_out(pool, "run", items, max_retries=2)
    assert len(outs) == 8 and len({o.item_id for o in outs}) == 8
    assert all(o.ok for o in outs)
    assert {o.item_id: o.attempts for o in outs}["i2"] >= 2
    assert len(list(tmp_path.glob("result-*.json"))) == 8


def test_a_sigkilled_actor_restarts_and_the_run_finishes(ray_local, tmp_path):
    pool = _pool(tmp_path, n=1)
    pid = ray.get(pool[0].pid.remote())
    items = [(f"i{x}", {"x": x, "block": x == 0}) for x in range(4)]
    killed = []

    def kill_once_item_0_runs() -> None:  # the event: item 0 says it started, then it is killed
        if _wait_for(tmp_path / "started-0", 60.0):
            killed.append(int((tmp_path / "started-0").read_text()))
            os.kill(killed[0], signal.SIGKILL)

    killer = threading.Thread(target=kill_once_item_0_runs)
    killer.start()
    outs = {o.item_id: o for o in orchestrate.fan_out(pool, "run", items, max_retries=2)}
    killer.join()
    assert killed == [pid], "item 0 never started on the pool's actor"
    assert sorted(outs) == ["i0", "i1", "i2", "i3"] and all(o.ok for o in outs.values())
    assert outs["i0"].attempts >= 2 and outs["i0"].result["pid"] != pid  # redone elsewhere
    assert ray.get(pool[0].pid.remote()) != pid


def test_an_item_that_raises_is_recorded_and_the_rest_completes(ray_local, tmp_path):
    pool = _pool(tmp_path)
    items = [(f"i{x}", {"x": x, "raise": x == 3}) for x in range(6)]
    outs = {o.item_id: o for o in orchestrate.fan_out(pool, "run", items)}
    assert (
        not outs["i3"].ok and "ValueError" in outs["i3"].error and "bad item 3" in outs["i3"].error
    )
    assert outs["i3"].attempts == 1
    assert all(outs[f"i{x}"].ok for x in (0, 1, 2, 4, 5))


def test_a_task_past_its_timeout_is_retried(ray_local, tmp_path):
    pool = _pool(tmp_path, n=1)
    pid = ray.get(pool[0].pid.remote())
    # The first attempt at "slow" blocks until it is killed: only the timeout can end it. One
    # call in flight, so "fast" does not queue behind it with its own clock running. The retry's
    # clock starts at resubmission, while the killed actor may still be restarting (seconds on
    # a loaded machine): three retries leave room for that.
    items = [("slow", {"x": 7, "block": True}), ("fast", {"x": 8})]
    outs = orchestrate.fan_out(pool, "run", items, timeout_s=4.0, max_retries=3, max_in_flight=1)
    outs = {o.item_id: o for o in outs}
    assert (tmp_path / "started-7").read_text() == str(pid)  # the first attempt ran, on pid
    assert outs["slow"].ok and outs["slow"].attempts >= 2
    assert outs["slow"].result["pid"] != pid  # its actor was killed and restarted
    assert outs["fast"].ok


def test_progress_without_a_terminal_prints_summaries_and_feeds_the_sink():
    snaps, stream = [], io.StringIO()
    p = orchestrate.Progress(5, "stage2", sink=snaps.append, every_s=0.0, tty=False, stream=stream)
    p.skip(2)
    p.update(True)
    p.update(False)
    last = p.close()
    assert last["done"] == 1 and last["failed"] == 1 and last["skipped"] == 2
    assert "[stage2] 3/5 done, 1 failed" in stream.getvalue()
    assert snaps[-1] == last


def test_fan_out_needs_workers():
    with pytest.raises(ValueError, match="at least one worker"):
        orchestrate.fan_out([], "run", [("a", 1)])


def test_a_worker_whose_constructor_raises_fails_the_call_with_that_error(ray_local, tmp_path):
    pool = orchestrate.make_pool(
        orchestrate.PoolSpec(
            BrokenWorker, args=(str(tmp_path),), n_workers=2, num_cpus=1, max_restarts=3
        )
    )
    items = [(f"i{x}", {"x": x}) for x in range(20)]
    with pytest.raises(orchestrate.WorkerStartError) as err:
        orchestrate.fan_out(pool, "run", items, max_retries=3)
    assert "ValueError: sim.arch=cuda, but this node has no CUDA device" in str(err.value)
    assert "Traceback" not in str(err.value) and "File " not in str(err.value)
    # Ray never restarted a worker whose constructor raised: each was built once.
    assert len(list(tmp_path.glob("built-*"))) <= 2


def test_a_user_error_raised_in_a_ray_task_is_one_line(ray_local):
    """A trainer runs as a Ray task: its ConfigError comes back wrapped in a RayTaskError that
    also is-a ConfigError, whose text is the whole remote traceback."""
    ref = ray.remote(_train_on_a_bad_config).remote()
    stream = io.StringIO()
    assert run_guarded(lambda: ray.get(ref), "train_dynamics", stream=stream) == 2
    assert stream.getvalue() == (
        "train_dynamics: error: train.lr=2.0 is out of range: allowed [1e-07, 1.0]\n"
    )


def _listening_sockets(pids: set[int]) -> list[tuple[int, str]]:
    """(pid, address) of every listening TCP socket (IPv4 and IPv6) the given processes hold."""
    inodes: dict[str, int] = {}
    for pid in pids:
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
                if target.startswith("socket:["):
                    inodes[target[8:-1]] = pid
        except OSError:  # the process ended, or its fds are not ours to read
            continue
    found = []
    for table, width in (("/proc/net/tcp", 4), ("/proc/net/tcp6", 16)):
        if not os.path.exists(table):
            continue
        for line in Path(table).read_text().splitlines()[1:]:
            cols = line.split()
            local, state, inode = cols[1], cols[3], cols[9]
            if state != "0A" or inode not in inodes:  # 0A: TCP_LISTEN
                continue
            raw = bytes.fromhex(local.split(":")[0])
            # The kernel prints each 32-bit word of the address in host (little-endian) order.
            addr = b"".join(raw[i : i + 4][::-1] for i in range(0, width, 4))
            found.append((inodes[inode], str(ipaddress.ip_address(addr))))
    return found


def _descendants(root: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                ppid = int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry))
    out, todo = set(), [root]
    while todo:
        pid = todo.pop()
        out.add(pid)
        todo.extend(children.get(pid, []))
    return out


def _is_loopback(text: str) -> bool:
    addr = ipaddress.ip_address(text)
    mapped = getattr(addr, "ipv4_mapped", None)  # ::ffff:127.0.0.1 on a dual-stack socket
    return addr.is_loopback or (mapped is not None and mapped.is_loopback)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_local_ray_listens_on_loopback_only(ray_local, tmp_path):
    """GCS, raylet, object manager, agents, the driver and every worker: nothing on 0.0.0.0/::."""
    pool = _pool(tmp_path)
    workers = set(ray.get([a.pid.remote() for a in pool]))
    pids = _descendants(os.getpid())
    assert workers <= pids  # the workers are this process's Ray's
    sockets = _listening_sockets(pids)
    assert {pid for pid, _ in sockets} & workers, sockets  # the workers' own servers were seen
    assert len(sockets) >= 5, sockets
    assert [s for s in sockets if not _is_loopback(s[1])] == []


def test_local_ray_writes_nothing_to_the_home_directory(tmp_path):
    """A fresh machine: no token anywhere, an empty HOME; Ray starts, runs a task, and leaves
    HOME as it found it (a bare ray.init writes ~/.ray/auth_token)."""
    home = tmp_path / "home"
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    env.update(HOME=str(home), PYTHONPATH=str(ROOT))
    code = (
        "import ray\n"
        "from qgmg import orchestrate\n"
        "orchestrate.init_ray('local', num_cpus=1, object_store_gib=0.1)\n"
        "print('task', ray.get(ray.remote(lambda: 41 + 1).remote()))\n"
        "ray.shutdown()\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "task 42" in proc.stdout
    assert sorted(str(p.relative_to(home)) for p in home.rglob("*")) == []
