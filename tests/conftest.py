"""Shared fixtures: Taichi initialised once per test process, small configs."""

import pytest

from qgmg import config as C


@pytest.fixture(scope="session")
def taichi():
    """Taichi on the CPU with one thread (tests must not depend on thread count)."""
    from qgmg.sim.runtime import init_taichi

    return init_taichi("cpu", threads=1)


@pytest.fixture(scope="session")
def tiny_cfg() -> C.Config:
    return C.preset("tiny")


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch thread for a module: on a shared 2-core machine a second thread only waits
    (and torch's pool can stall for seconds), and results must not depend on thread count."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
