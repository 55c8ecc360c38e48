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
