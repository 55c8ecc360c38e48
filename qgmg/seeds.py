"""Seeds derived from the run seed and an item's id, so a retried task computes the same result.

``RULES`` is the one table of how each stage's random things are seeded: the stages draw their
seeds through its rules, and the dataset card (``qgmg.card``) prints it.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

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


@dataclass(frozen=True)
class SeedRule:
    """How one kind of random thing is seeded: ``derive(run_seed, tag, *item)``, its ``tag`` a
    fixed word (``{stream}`` filled with the query stream's name) and ``item`` the parts that
    name the one thing (a name in brackets may be left out: the first of a series)."""

    what: str  # what draws from the seed, as the card says it
    tag: str | None  # None: no derived seed; the stage seeds from the run seed itself
    item: tuple[str, ...] = ()  # the item's parts after the tag, by name

    def seed(self, run_seed: int, *item: str | int, stream: str | None = None) -> int:
        """The seed of the item named by ``item`` (its parts in ``self.item``'s order)."""
        if self.tag is None:
            raise ValueError(f"{self.what}: seeded by the run seed itself, not derived")
        optional = sum(p.startswith("[") for p in self.item)
        if not len(self.item) - optional <= len(item) <= len(self.item):
            raise ValueError(f"{self.what}: expected parts {self.item}, got {item!r}")
        if ("{stream}" in self.tag) != (stream is not None):
            raise ValueError(f"{self.what}: a stream goes with the tag {self.tag!r} alone")
        return derive(run_seed, self.tag.format(stream=stream), *item)

    def rng(
        self, run_seed: int, *item: str | int, stream: str | None = None
    ) -> np.random.Generator:
        """A numpy Generator seeded by ``seed``."""
        return np.random.default_rng(self.seed(run_seed, *item, stream=stream))

    def parts_text(self) -> str:
        """The seed's parts as the card prints them, e.g. ``"stage2-mpc", query id[, r]``."""
        if self.tag is None:
            return "the run seed itself"
        text = '"' + self.tag.replace("{stream}", "S") + '"'
        for part in self.item:
            text += f"[, {part[1:-1]}]" if part.startswith("[") else f", {part}"
        return text


TRAJECTORY = SeedRule("query trajectory i of stream S", "{stream}-trajectories", ("i",))
INTERACTIONS = SeedRule("interaction shard", "interactions", ("shard id",))
STAGE1 = SeedRule("stage 1 (CMA-ES) of a query", "stage1", ("query id",))
# Seed r = 0 names no r: it is the one seed a single episode per candidate always used.
STAGE2_MPC = SeedRule("stage 2 MPPI noise, seed r of a query", "stage2-mpc", ("query id", "[r]"))
STAGE2_CANDIDATES = SeedRule(
    "stage 2 candidates of a query (the paper rule's draws; the evidence rule's removal order "
    "when none is given)",
    "stage2",
    ("query id",),
)
EVAL_MPC = SeedRule("evaluation MPPI noise of a query", "eval-mpc", ("query id",))
EVAL_GENERATOR = SeedRule("evaluation generator sample of a query", "eval-generator", ("query id",))
# The trainers are one task each: their split, initial weights and batches draw from generators
# seeded by the run seed (config ``seed``) itself, each with a fixed offset of its own.
TRAIN_DYNAMICS = SeedRule("dynamics training: split, initial weights, batches", None)
TRAIN_GENERATOR = SeedRule("generator training: split, initial weights, batches, samples", None)

RULES: tuple[SeedRule, ...] = (
    TRAJECTORY,
    INTERACTIONS,
    STAGE1,
    STAGE2_MPC,
    STAGE2_CANDIDATES,
    EVAL_MPC,
    EVAL_GENERATOR,
    TRAIN_DYNAMICS,
    TRAIN_GENERATOR,
)
