"""Fault injection for tests: the only place where a normal run can be made to fail on purpose.

Two switches, both read from the environment and inert when unset:

- ``QGMG_FAULT_DIR``: a folder of one-shot markers that make a worker's unit of work fail
  (``item_fault``): ``die-<item>`` kills the worker process at its first attempt at that item,
  ``raise-<item>`` makes every attempt raise, and ``hold-<item>`` makes an attempt wait, after
  writing ``holding-<item>``, until the test removes the ``hold-`` marker (so a test can act while
  an item is known to be in progress instead of guessing with a timer).
- ``QGMG_STORE_CRASH``: the name of a point in the store's commit sequence where the writing
  process exits (``crash_point``), to show that a crash there leaves no visible partial data.

Standard library only: the store and the workers import it.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

FAULT_ENV = "QGMG_FAULT_DIR"
CRASH_ENV = "QGMG_STORE_CRASH"
DIE_EXIT = 17  # exit status of a worker killed by a ``die-`` marker
CRASH_EXIT = 86  # exit status of a process stopped at a store crash point
HOLD_POLL_S = 0.05
HOLD_LIMIT_S = 600.0  # a forgotten hold marker must not hang a test run for ever


def item_fault(item_id: str) -> None:
    """Die, raise or hold for ``item_id`` as the markers in ``$QGMG_FAULT_DIR`` say; else no-op."""
    root = os.environ.get(FAULT_ENV)
    if not root:
        return
    folder = Path(root)
    die, fail, hold = (folder / f"{kind}-{item_id}" for kind in ("die", "raise", "hold"))
    if die.exists():
        die.unlink()
        os._exit(DIE_EXIT)
    if fail.exists():
        raise RuntimeError(f"injected failure for {item_id}")
    if hold.exists():
        (folder / f"holding-{item_id}").write_text(str(os.getpid()))
        deadline = time.monotonic() + HOLD_LIMIT_S
        while hold.exists():
            if time.monotonic() > deadline:
                raise RuntimeError(f"injected hold for {item_id} was never released")
            time.sleep(HOLD_POLL_S)


def crash_point(name: str) -> None:
    """Exit the process at once (no cleanup) if ``$QGMG_STORE_CRASH`` names this point."""
    if os.environ.get(CRASH_ENV) == name:
        os._exit(CRASH_EXIT)
