"""Seeds derived from the run seed and an item's id, so a retried task computes the same result."""

from __future__ import annotations

import zlib

import numpy as np


def derive(run_seed: int, *parts: str | int) -> int:
    """A 31-bit seed for the item named by ``parts`` (e.g. ``derive(seed, "stage2", query_id)``)."""
    words = [int(run_seed) & 0xFFFFFFFF]
    for p in parts:
        words.append(zlib.crc32(str(p).encode()) if isinstance(p, str) else int(p) & 0xFFFFFFFF)
    return int(np.random.SeedSequence(words).generate_state(1)[0] & 0x7FFFFFFF)


def rng(run_seed: int, *parts: str | int) -> np.random.Generator:
    """A numpy Generator seeded by ``derive(run_seed, *parts)``."""
    return np.random.default_rng(derive(run_seed, *parts))
