"""The one seed table (``qgmg.seeds.RULES``): each rule is the seed its stage draws from, and
the parts the card prints for it are the parts the seed is derived from."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from qgmg import config, seeds
from qgmg.seeds import derive

RUN_SEED = 7


class _Seen(Exception):
    """Raised by a stand-in for a stage's inner function, carrying what it was given."""


def _see(value):
    raise _Seen(value)


def _first_draw(rng: np.random.Generator) -> int:
    return int(rng.integers(1 << 62))


def _trajectory() -> tuple[int, int]:
    from qgmg.queries import trajectory_rng

    used = _first_draw(trajectory_rng(RUN_SEED, 3, "test"))
    return used, _first_draw(np.random.default_rng(derive(RUN_SEED, "test-trajectories", 3)))


def _interactions(monkeypatch) -> tuple[int, int]:
    from qgmg import interactions

    monkeypatch.setattr(
        interactions, "collect_interactions", lambda w, r, c, rng, n, **k: _see(rng)
    )
    with pytest.raises(_Seen) as seen:
        interactions.collect_shard(None, None, None, RUN_SEED, "i0", 2)
    used = _first_draw(seen.value.args[0])
    assert used == _first_draw(seeds.INTERACTIONS.rng(RUN_SEED, "i0"))
    # The shard's row records the same seed.
    row = interactions.shard_row("i0", {"actions": np.zeros((1, 2, 3))}, 0, RUN_SEED, 0.0)
    assert row["seed"] == derive(RUN_SEED, "interactions", "i0")
    return used, _first_draw(np.random.default_rng(derive(RUN_SEED, "interactions", "i0")))


def _stage1(monkeypatch) -> tuple[int, int]:
    from qgmg.optimize import stage1

    monkeypatch.setattr(stage1, "stage1", lambda query, dyn, cfg, seed, keep: _see(seed))
    cfg = config.preset("tiny", ["stage1.keep_contact=false"])
    with pytest.raises(_Seen) as seen:
        stage1.query_prior(SimpleNamespace(query_id="train-1-4"), None, None, cfg, RUN_SEED)
    return seen.value.args[0], derive(RUN_SEED, "stage1", "train-1-4")


def _stage2_mpc() -> tuple[list[int], list[int]]:
    from qgmg.optimize.stage2 import mpc_seeds

    want = [derive(RUN_SEED, "stage2-mpc", "train-1-4")]
    want += [derive(RUN_SEED, "stage2-mpc", "train-1-4", r) for r in (1, 2)]
    return mpc_seeds(RUN_SEED, "train-1-4", 3), want


def _stage2_candidates(monkeypatch) -> tuple[int, int]:
    from qgmg.optimize import stage2

    monkeypatch.setattr(stage2, "make_search", lambda prior, cfg, seed, order: _see(seed))
    query = SimpleNamespace(query_id="train-1-4")
    prior = np.ones(8, np.int8)
    with pytest.raises(_Seen) as seen:
        stage2.label_queries(None, [query], [prior], config.preset("tiny").stage2, RUN_SEED)
    return seen.value.args[0], derive(RUN_SEED, "stage2", "train-1-4")


def _evaluation() -> tuple[tuple[int, int], tuple[int, int]]:
    from qgmg.workers import Worker

    cfg = config.preset("tiny")
    generator = SimpleNamespace(plan_omega=lambda s, g, votes, keep, seed, steps: _see(seed))
    worker = SimpleNamespace(
        run=SimpleNamespace(seed=RUN_SEED), cfg=cfg, generator=lambda p: generator
    )
    query = SimpleNamespace(query_id="test-0-4", s1=None, sg=None)
    spec = Worker.episode_spec(worker, query, "full", np.ones(8, np.int8))
    sampled = Worker.episode_spec(worker, query, "generator")
    assert sampled.seed == spec.seed  # every method plans with the same MPPI noise
    with pytest.raises(_Seen) as seen:
        sampled.generator(None, None)
    mpc = spec.seed, derive(RUN_SEED, "eval-mpc", "test-0-4")
    return mpc, (seen.value.args[0], derive(RUN_SEED, "eval-generator", "test-0-4"))


def test_each_seed_rule_is_the_seed_its_stage_draws(monkeypatch):
    mpc, generator = _evaluation()
    used = {
        seeds.TRAJECTORY: _trajectory(),
        seeds.INTERACTIONS: _interactions(monkeypatch),
        seeds.STAGE1: _stage1(monkeypatch),
        seeds.STAGE2_MPC: _stage2_mpc(),
        seeds.STAGE2_CANDIDATES: _stage2_candidates(monkeypatch),
        seeds.EVAL_MPC: mpc,
        seeds.EVAL_GENERATOR: generator,
    }
    for rule, (got, want) in used.items():
        assert got == want, rule.what
    assert set(used) == {r for r in seeds.RULES if r.tag is not None}  # every derived rule
    # The rules give those same seeds.
    assert seeds.TRAJECTORY.seed(RUN_SEED, 3, stream="test") == derive(
        RUN_SEED, "test-trajectories", 3
    )
    assert seeds.STAGE2_MPC.seed(RUN_SEED, "q", 2) == derive(RUN_SEED, "stage2-mpc", "q", 2)
    assert seeds.EVAL_MPC.seed(RUN_SEED, "q") == derive(RUN_SEED, "eval-mpc", "q")


def test_the_parts_a_rule_prints_are_the_parts_its_seed_is_derived_from():
    assert [r.parts_text() for r in seeds.RULES if r.tag is not None] == [
        '"S-trajectories", i',
        '"interactions", shard id',
        '"stage1", query id',
        '"stage2-mpc", query id[, r]',
        '"stage2", query id',
        '"eval-mpc", query id',
        '"eval-generator", query id',
    ]
    assert seeds.TRAIN_DYNAMICS.parts_text() == "the run seed itself"
    with pytest.raises(ValueError, match="expected parts"):
        seeds.STAGE2_MPC.seed(RUN_SEED, "q", 1, 2)
    with pytest.raises(ValueError, match="stream"):
        seeds.TRAJECTORY.seed(RUN_SEED, 3)  # the stream names the tag
    with pytest.raises(ValueError, match="run seed itself"):
        seeds.TRAIN_GENERATOR.seed(RUN_SEED)
