"""Shared fixtures: Taichi initialised once per test process, small configs.

The suite writes nothing to the home directory: Taichi's kernel cache and matplotlib's font
cache (``~/.cache`` by default) go to ``.pytest_cache/home-caches`` in the checkout, kept between
runs so kernels stay compiled, and Taichi's version check (a network call at import that notes
its answer in ``~/.cache/taichi``) is off. Set before any test module imports Taichi; Ray
workers and subprocesses inherit them.
"""

import os
from pathlib import Path

import pytest

from qgmg import config

_CACHES = Path(__file__).resolve().parents[1] / ".pytest_cache" / "home-caches"
os.environ.setdefault("XDG_CACHE_HOME", str(_CACHES))
os.environ.setdefault("MPLCONFIGDIR", str(_CACHES / "matplotlib"))
os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")


@pytest.fixture(scope="session")
def taichi():
    """Taichi on the CPU with one thread (tests must not depend on thread count)."""
    from qgmg.sim.runtime import init_taichi

    return init_taichi("cpu", threads=1)


_COMPILE = """
import numpy as np
from qgmg import config
from qgmg.sim.runtime import init_taichi, shutdown_taichi
from qgmg.sim.tree import make_tree
from qgmg.sim.world import World
init_taichi("cpu", 1)
cfg = config.preset("tiny")
World(make_tree(cfg.tree), cfg.sim, batch=1).step(np.zeros((1, 3), np.float32))
shutdown_taichi()
"""


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels():
    """The world's kernels compiled once, first, into Taichi's disk cache, by a process that
    ends cleanly (Taichi writes the cache only then): every later process (this one, Ray
    workers, job subprocesses) loads them instead of each compiling them for about a minute.

    Under pytest-xdist every worker process runs this: a file lock lets the first one compile
    while the others wait, then load what it wrote instead of writing the same cache at once."""
    import fcntl
    import subprocess
    import sys

    _CACHES.mkdir(parents=True, exist_ok=True)
    with open(_CACHES / "compile.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        subprocess.run([sys.executable, "-c", _COMPILE], check=True, capture_output=True)


@pytest.fixture(scope="session")
def tiny_cfg() -> config.Config:
    return config.preset("tiny")


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch thread for a module: on a shared 2-core machine a second thread only waits
    (and torch's pool can stall for seconds), and results must not depend on thread count."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# The longest test files (seconds alone on a 2-core machine), in the order `make test`'s
# worker processes take them: the Ray-cluster and pipeline files start at once, one a worker,
# and the others work through the rest beside them.
_LONG_FILES = (
    "test_multinode.py",  # ~150: a two-node cluster and S3, a node killed, a rerun
    "test_pipeline.py",  # ~330: a whole tiny run, then reruns and a killed driver
    "test_jobs.py",  # ~35: `ray start --head` and a submitted job
    "test_train_dynamics.py",  # ~80: a model trained until it beats constant velocity
)


def pytest_collection_modifyitems(session, config, items):
    """The long files first (``_LONG_FILES``), the rest in their usual order: spread over
    worker processes file by file, the long ones then end alongside the short ones."""
    rank = {name: i for i, name in enumerate(_LONG_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
