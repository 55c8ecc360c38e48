"""A small LRU cache of decoded shards, and the run handle each process opens for itself.

A torch ``DataLoader`` with workers copies the dataset into each worker (by fork or by pickle);
file-system handles and S3 clients must not be shared across processes, so the ``Run`` and the
cache are opened lazily and keyed by the process id: a worker that finds another pid's handles
drops them and opens its own. Every read goes through ``Run.read_arrays``, so checksums are
checked and a corrupt shard is set aside (quarantined) as on every other read.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from typing import Any

import numpy as np

from qgmg.store import Run, StoreError


class DatasetError(StoreError):
    """A dataset over a run cannot give what was asked: one line naming the run (and shard)."""


class RunHandle:
    """The run at ``uri``, opened once per process (a fork or a pickle reopens it)."""

    def __init__(self, run: Run | str):
        self.uri = run.uri if isinstance(run, Run) else str(run)
        self._pid = os.getpid()
        self._run: Run | None = run if isinstance(run, Run) else None

    def get(self) -> Run:
        """This process's ``Run`` (opened on first use)."""
        if self._run is None or self._pid != os.getpid():
            self._run, self._pid = Run.open(self.uri), os.getpid()
        return self._run

    def __getstate__(self) -> dict[str, Any]:
        return {"uri": self.uri}  # handles never travel to another process

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.uri, self._pid, self._run = state["uri"], os.getpid(), None


class ShardCache:
    """The ``capacity`` most recently used shards of one array group, decoded (LRU).

    ``capacity`` None keeps every shard read (a trainer that draws from all of them at random).
    Entries are keyed by shard id and commit, so a rewritten shard is read afresh.
    """

    def __init__(
        self, handle: RunHandle, group: str, names: list[str] | None, capacity: int | None
    ):
        if capacity is not None and capacity < 1:
            raise ValueError(f"a shard cache needs capacity >= 1 (or None), got {capacity}")
        self.handle, self.group, self.names, self.capacity = handle, group, names, capacity
        self._pid = os.getpid()
        self._lru: OrderedDict[tuple[str, str | None], dict[str, np.ndarray]] = OrderedDict()
        self.reads = 0  # shards decoded by this process (a benchmark's and a test's figure)

    def get(self, shard_id: str, commit: str | None = None) -> dict[str, np.ndarray]:
        """The shard's arrays; DatasetError naming the run and the shard if it cannot be read
        (a corrupt one is set aside by the store as it says so)."""
        if self._pid != os.getpid():  # a forked worker: its parent's entries are not its own
            self._lru.clear()
            self._pid, self.reads = os.getpid(), 0
        key = (shard_id, commit)
        hit = self._lru.get(key)
        if hit is not None:
            self._lru.move_to_end(key)
            return hit
        run = self.handle.get()
        try:
            arrays = run.read_arrays(self.group, shard_id, self.names)
        except StoreError as e:
            msg = str(e).replace("\n", " ")
            raise DatasetError(f"{run.uri}: {self.group} shard {shard_id!r}: {msg}") from None
        self.reads += 1
        self._lru[key] = arrays
        while self.capacity is not None and len(self._lru) > self.capacity:
            self._lru.popitem(last=False)
        return arrays

    def clear(self) -> None:
        """Drop every entry (``worker_init_fn`` may call it; a new pid does it anyway)."""
        self._lru.clear()

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_lru"] = OrderedDict()  # decoded arrays stay in the process that read them
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._pid, self.reads = os.getpid(), 0
