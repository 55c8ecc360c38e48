"""One writer per run: a second driver is refused naming the holder; a dead one is taken over."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest
from store_helpers import new_run

from qgmg.store import Run


@pytest.fixture
def run(tmp_path) -> Run:
    return new_run(tmp_path)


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
