"""Fan-out over Ray actors: completion, retries on worker death, recorded errors, progress."""

import io
import json
import os
import signal
import sys
import threading
from pathlib import Path

import pytest

from qgmg import orchestrate as O

ray = pytest.importorskip("ray")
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


@pytest.fixture(scope="module")
def ray_local():
    O.init_ray("local", num_cpus=2, object_store_gib=0.2)
    yield
    ray.shutdown()


def _pool(tmp_path, n=2):
    return O.make_pool(O.PoolSpec(Squarer, args=(str(tmp_path),), n_workers=n, num_cpus=1))


def test_every_item_completes_once(ray_local, tmp_path):
    pool = _pool(tmp_path)
    items = [(f"i{x}", {"x": x}) for x in range(10)]
    outs = O.fan_out(pool, "run", items, max_in_flight=3)
    assert sorted(o.item_id for o in outs) == sorted(i for i, _ in items)
    assert all(o.ok and o.attempts == 1 for o in outs)
    assert {o.result["x"] for o in outs} == set(range(10))


def test_a_worker_that_dies_mid_run_is_retried_without_duplicates(ray_local, tmp_path):
    pool = _pool(tmp_path)
    items = [(f"i{x}", {"x": x, "die": x in (2, 5)}) for x in range(8)]
    outs = O.fan_out(pool, "run", items, max_retries=2)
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
    outs = {o.item_id: o for o in O.fan_out(pool, "run", items, max_retries=2)}
    killer.join()
    assert killed == [pid], "item 0 never started on the pool's actor"
    assert sorted(outs) == ["i0", "i1", "i2", "i3"] and all(o.ok for o in outs.values())
    assert outs["i0"].attempts >= 2 and outs["i0"].result["pid"] != pid  # redone elsewhere
    assert ray.get(pool[0].pid.remote()) != pid


def test_an_item_that_raises_is_recorded_and_the_rest_completes(ray_local, tmp_path):
    pool = _pool(tmp_path)
    items = [(f"i{x}", {"x": x, "raise": x == 3}) for x in range(6)]
    outs = {o.item_id: o for o in O.fan_out(pool, "run", items)}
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
    outs = O.fan_out(pool, "run", items, timeout_s=4.0, max_retries=3, max_in_flight=1)
    outs = {o.item_id: o for o in outs}
    assert (tmp_path / "started-7").read_text() == str(pid)  # the first attempt ran, on pid
    assert outs["slow"].ok and outs["slow"].attempts >= 2
    assert outs["slow"].result["pid"] != pid  # its actor was killed and restarted
    assert outs["fast"].ok


def test_progress_without_a_terminal_prints_summaries_and_feeds_the_sink():
    snaps, stream = [], io.StringIO()
    p = O.Progress(5, "stage2", sink=snaps.append, every_s=0.0, tty=False, stream=stream)
    p.skip(2)
    p.update(True)
    p.update(False)
    last = p.close()
    assert last["done"] == 1 and last["failed"] == 1 and last["skipped"] == 2
    assert "[stage2] 3/5 done, 1 failed" in stream.getvalue()
    assert snaps[-1] == last


def test_fan_out_needs_workers():
    with pytest.raises(ValueError, match="at least one worker"):
        O.fan_out([], "run", [("a", 1)])
