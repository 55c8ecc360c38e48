"""Stage 2 (Algorithm 1) against synthetic closed-loop costs, then with the real MPC episode."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math

import numpy as np
import pytest

from qgmg import config
from qgmg.optimize.stage2 import STOP_REASONS, Stage2Result, propose, stage2

K = 8


pytestmark = pytest.mark.usefixtures("one_torch_thread")


NEEDED = (1, 4, 6)  # the synthetic task fails without these segments at full resolution


def needed_cost(omega: np.ndarray) -> float:
    """0.05 m plus 0.1 m per needed segment missing, plus 1 mm per full segment (compute)."""
    missing = sum(1 for k in NEEDED if omega[k] == 0)
    return 0.05 + 0.1 * missing + 0.001 * int(omega.sum())


class NoisyCost:
    """A seeded noisy cost, to exercise c* updates and rejections in every order."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def __call__(self, omega: np.ndarray) -> float:
        return needed_cost(omega) + float(self.rng.normal(0.0, 0.01))


def cfg2(**kw) -> config.Stage2Config:
    return dataclasses.replace(config.Stage2Config(), **kw)


def check_invariants(res: Stage2Result, prior: np.ndarray, cfg: config.Stage2Config) -> None:
    """Everything Algorithm 1 promises, checked step by step from the history alone."""
    assert res.stop_reason in STOP_REASONS
    # One episode per distinct candidate: a repeat reuses its earlier cost.
    distinct = {step.omega.tobytes() for step in res.history}
    assert res.n_mpc == len(distinct) >= 1
    assert [s.reused for s in res.history].count(False) == res.n_mpc
    assert res.history[0].accepted and np.array_equal(res.history[0].omega, prior)
    assert res.omega_star.sum() <= prior.sum()
    assert np.all(res.omega_star <= prior)  # only ever zeroes segments of the prior
    best = math.inf
    star = prior.copy()
    k_max = cfg.k_max0
    run = 0  # rejections in a row
    for i, step in enumerate(res.history):
        if i > 0:
            removed = star - step.omega
            assert np.all(removed >= 0), "a candidate re-enabled a segment"
            assert 1 <= removed.sum() <= k_max, "a candidate zeroed more than K_max segments"
        best = min(best, step.cost)
        assert step.c_star == best
        if i > 0:
            assert step.accepted == (step.cost <= best + cfg.eps_tol)
        if step.accepted:
            star = step.omega.copy()
            k_max, run = min(k_max + 1, cfg.k_max_max), 0
        else:
            k_max, run = max(k_max - 1, cfg.k_max_min), run + 1
        assert step.k_max == k_max
        last = i == len(res.history) - 1
        stop = (not star.any()) or run >= cfg.i_grace or i + 1 >= cfg.max_iterations
        assert stop == last, f"step {i}: the stopping rule {'fired' if stop else 'did not fire'}"
    assert np.array_equal(res.omega_star, star)
    assert res.c_star == best
    # Each stop reason holds exactly when its rule fired, checked in Algorithm 1's order: all
    # zeros first, then grace (a stop by grace is "exhausted" exactly when the rejections that
    # ended it were all repeats), then the cap; stage 2 alone never stops as "infeasible".
    streak_reused = run > 0 and all(s.reused for s in res.history[-run:])
    grace = bool(star.any()) and run >= cfg.i_grace
    reason = {
        "all_zero": not star.any(),
        "grace": grace and not streak_reused,
        "exhausted": grace and streak_reused,
        "max_iterations": bool(star.any()) and not grace and len(res.history) >= cfg.max_iterations,
        "infeasible": False,
        "decided": False,  # the evidence rule's stops, never Algorithm 1's
        "budget": False,
    }
    assert set(reason) == set(STOP_REASONS)
    assert [r for r, holds in reason.items() if holds] == [res.stop_reason]


@pytest.mark.parametrize("seed", range(6))
def test_invariants_with_noisy_cost(seed):
    cfg = cfg2()
    prior = np.ones(K, dtype=np.int8)
    res = stage2(NoisyCost(seed), prior, cfg, seed=seed)
    check_invariants(res, prior, cfg)


def test_finds_the_needed_segments():
    # A deterministic cost with a long grace period: every unneeded segment goes, none needed.
    cfg = cfg2(i_grace=12, max_iterations=80)
    prior = np.ones(K, dtype=np.int8)
    res = stage2(needed_cost, prior, cfg, seed=3)
    check_invariants(res, prior, cfg)
    assert res.stop_reason == "grace"
    assert tuple(np.flatnonzero(res.omega_star)) == NEEDED
    assert res.cost_star == pytest.approx(needed_cost(res.omega_star))


def test_same_seed_same_history():
    prior = np.array([1, 1, 0, 1, 1, 1, 0, 1], dtype=np.int8)
    runs = [stage2(NoisyCost(7), prior, cfg2(), seed=11) for _ in range(2)]
    a, b = ([(s.omega.tolist(), s.cost, s.accepted, s.k_max) for s in r.history] for r in runs)
    assert a == b
    other = stage2(NoisyCost(7), prior, cfg2(), seed=12)
    assert [s.omega.tolist() for s in other.history] != [s[0] for s in a]


def test_all_free_reaches_all_zero():
    # When nothing matters every candidate is accepted and the loop ends at omega = 0.
    cfg = cfg2()
    prior = np.ones(K, dtype=np.int8)
    res = stage2(lambda om: 0.1, prior, cfg, seed=0)
    check_invariants(res, prior, cfg)
    assert res.stop_reason == "all_zero" and not res.omega_star.any()
    assert all(s.accepted for s in res.history)


def test_all_zero_prior_is_evaluated_once():
    prior = np.zeros(K, dtype=np.int8)
    res = stage2(needed_cost, prior, cfg2(), seed=0)
    assert res.n_mpc == 1 and res.stop_reason == "all_zero"
    assert res.c_star == pytest.approx(needed_cost(prior))


def test_grace_stops_after_consecutive_rejections():
    # Every reduction fails: exactly 1 + i_grace episodes.
    cfg = cfg2(i_grace=4)
    prior = np.ones(K, dtype=np.int8)
    res = stage2(lambda om: 1.0 - 0.1 * om.sum(), prior, cfg, seed=5)
    check_invariants(res, prior, cfg)
    assert res.n_mpc == 1 + cfg.i_grace and res.stop_reason == "grace"
    assert np.array_equal(res.omega_star, prior)
    assert [s.k_max for s in res.history] == [3, 2, 1, 1, 1]


def test_a_repeated_candidate_reuses_its_cost_and_runs_no_episode():
    # A one-segment prior has one reduction; once it is rejected, every later draw repeats it.
    cfg = cfg2(i_grace=3, max_iterations=10)
    prior = np.zeros(K, dtype=np.int8)
    prior[2] = 1
    calls: list[bytes] = []

    def evaluate(om: np.ndarray) -> float:
        calls.append(om.tobytes())
        return 1.0 - om.sum()  # removing the segment costs 1 m: always rejected

    res = stage2(evaluate, prior, cfg, seed=0)
    check_invariants(res, prior, cfg)
    assert len(calls) == len(set(calls)) == res.n_mpc == 2
    assert [s.reused for s in res.history] == [False, False, True, True]
    assert all(s.cost == 1.0 and not s.accepted for s in res.history[1:])
    assert res.stop_reason == "grace" and np.array_equal(res.omega_star, prior)


FEW = np.array([1, 0, 0, 1, 1, 0, 0, 0], np.int8)  # of the needed segments, only 4


def test_a_grace_stop_with_only_repeats_left_is_exhausted():
    # From FEW, needed_cost accepts dropping 0 and 3 and rejects dropping 4. With seed 0 the
    # all-zero candidate is tried (and rejected) early; once omega* = {4}, its one reduction is
    # that repeat, so the grace period runs out on repeats alone: "exhausted".
    cfg = cfg2()
    res = stage2(needed_cost, FEW, cfg, seed=0)
    check_invariants(res, FEW, cfg)
    assert res.stop_reason == "exhausted" and tuple(np.flatnonzero(res.omega_star)) == (4,)
    assert [s.reused for s in res.history[-cfg.i_grace :]] == [True] * cfg.i_grace
    assert res.n_mpc == 4 and len(res.history) == 7
    # With seed 6 the all-zero candidate is first drawn (untried) after omega* = {4}: the
    # rejections that end it include an untried candidate, so it is a plain "grace".
    res = stage2(needed_cost, FEW, cfg, seed=6)
    check_invariants(res, FEW, cfg)
    assert res.stop_reason == "grace"
    assert [s.reused for s in res.history[-cfg.i_grace :]] == [False, True, True]


def _digest(res: Stage2Result) -> str:
    """Every bit of Algorithm 1's outcome but the stop reason and the wall time."""
    steps = [
        [s.omega.tolist(), float(s.cost).hex(), s.accepted, s.reused, s.k_max, s.c_star.hex()]
        for s in res.history
    ]
    out = [steps, res.omega_star.tolist(), res.c_star.hex(), res.cost_star.hex(), res.n_mpc]
    return hashlib.sha256(json.dumps(out).encode()).hexdigest()[:16]


# (cost, prior, config changes, seed) -> (digest, stop reason). The digests were taken before the
# stop reason "exhausted" existed (it was "grace" then): a label only, the run is unchanged.
PINNED = [
    ("noisy0", "ones", {}, 0, "727a3286647ed1bb", "grace"),
    ("noisy1", "ones", {}, 1, "dc09c9b07a8e32cf", "grace"),
    ("noisy2", "ones", {"redraws": 0, "i_grace": 4}, 2, "688c7ed0cd5025b6", "grace"),
    ("needed", "ones", {"i_grace": 12, "max_iterations": 80}, 3, "7feac3199540497a", "grace"),
    ("needed", "few", {}, 0, "aadf33a1af3f374b", "exhausted"),
    ("needed", "few", {}, 6, "c1baa7ad187f6c41", "grace"),
    (
        "noisy0",
        "ones",
        {"max_iterations": 5, "i_grace": 50},
        0,
        "66e91758628525d0",
        "max_iterations",
    ),
    ("free", "ones", {}, 0, "4148ebe83df43dc7", "all_zero"),
]


@pytest.mark.parametrize("cost, prior, change, seed, digest, reason", PINNED)
def test_histories_are_pinned(cost, prior, change, seed, digest, reason):
    evaluate = {
        "needed": needed_cost,
        "free": lambda om: 0.1,
        **{f"noisy{i}": NoisyCost(i) for i in range(3)},
    }[cost]
    omega = np.ones(K, np.int8) if prior == "ones" else FEW
    res = stage2(evaluate, omega, cfg2(**change), seed=seed)
    assert (_digest(res), res.stop_reason) == (digest, reason)
    check_invariants(res, omega, cfg2(**change))


def test_max_iterations_caps_the_episodes():
    cfg = cfg2(max_iterations=2, i_grace=50)
    res = stage2(NoisyCost(0), np.ones(K, dtype=np.int8), cfg, seed=0)
    assert res.n_mpc == 2 and res.stop_reason == "max_iterations"
    check_invariants(res, np.ones(K, dtype=np.int8), cfg)


def test_failed_episodes_are_rejected():
    # NaN (an unstable episode) ranks like inf: never accepted after the first, never c*.
    def cost(om):
        return math.nan if om[0] == 0 else needed_cost(om)

    cfg = cfg2(i_grace=6, max_iterations=40)
    prior = np.ones(K, dtype=np.int8)
    res = stage2(cost, prior, cfg, seed=2)
    check_invariants(res, prior, cfg)
    assert res.omega_star[0] == 1
    assert all(not s.accepted for s in res.history if math.isinf(s.cost))
    assert math.isfinite(res.c_star)


def test_propose_avoids_tried_candidates():
    rng = np.random.default_rng(0)
    star = np.array([1, 1, 0, 0], dtype=np.int8)
    tried = {np.array([0, 1, 0, 0], np.int8).tobytes(), np.array([0, 0, 0, 0], np.int8).tobytes()}
    for _ in range(20):
        cand = propose(star, 2, rng, tried, redraws=32)
        assert cand.tolist() == [1, 0, 0, 0]
    with pytest.raises(ValueError, match="all zeros"):
        propose(np.zeros(4, np.int8), 2, rng)


@pytest.mark.parametrize(
    "prior, match",
    [
        (np.array([1, 2, 0]), r"values in \{0,1\}"),
        (np.ones((2, 4), np.int8), r"\(K,\) 0/1 vector"),
        (np.array([0.5, 1.0]), "dtype"),
    ],
)
def test_bad_prior_raises(prior, match):
    with pytest.raises(ValueError, match=match):
        stage2(needed_cost, prior, cfg2(), seed=0)


def test_stage2_with_the_real_episode_on_the_tiny_preset(taichi):
    # Stage 2 as the pipeline runs it (``label_queries`` around the workers' lockstep): an
    # untrained tiny GNN plans, the Taichi world executes, the task cost decides.
    import torch

    from qgmg.graph import make_resolution
    from qgmg.models.dynamics import DynamicsModel
    from qgmg.models.gnn_dynamics import GNNDynamics
    from qgmg.optimize.stage2 import label_queries, mpc_seeds
    from qgmg.planning.episode import EpisodeSpec
    from qgmg.queries import sample_queries
    from qgmg.sim.tree import make_tree
    from qgmg.sim.world import World
    from qgmg.workers import run_lockstep

    cfg = config.override(
        config.preset("tiny"),
        ["stage2.rule=paper", "stage2.repeats=2", "stage2.max_iterations=2"],
    )
    tree = make_tree(cfg.tree)
    worlds: dict[int, World] = {}

    def world(batch: int) -> World:  # one World per batch size, as a worker keeps them
        if batch not in worlds:
            worlds[batch] = World(tree, cfg.sim, batch)
        return worlds[batch]

    query = sample_queries(world(1), cfg, 0, [0, 1]).queries[0]
    torch.manual_seed(0)
    model = DynamicsModel(cfg.model, cfg.graph, tree.n_segments, cfg.sim.velocity_history)
    model.target_norm.set(np.zeros(3), np.full(3, 1e-4))
    dyn = GNNDynamics(model, make_resolution(tree, cfg.graph), cfg.sim, tree, device="cpu")
    asked: list[int] = []

    def run(specs: list) -> list:
        asked.append(len(specs))
        return run_lockstep(world, dyn, specs, cfg.plan, cfg.ray.lockstep_episodes)

    prior = np.ones(tree.n_segments, dtype=np.int8)
    s2 = cfg.stage2
    (label,) = label_queries(run, [query], [prior], s2, run_seed=5)
    res = label.result
    assert not s2.require_progress and label.feasible  # the tiny preset labels every query
    # PaperSearch counts every candidate's R episodes; Algorithm 1's own invariants hold for
    # its distinct candidates.
    check_invariants(dataclasses.replace(res, n_mpc=res.n_mpc // s2.repeats), prior, s2)
    assert res.n_mpc <= s2.max_iterations * s2.repeats and np.isfinite(res.c_star)
    assert asked == [s2.repeats] * (res.n_mpc // s2.repeats)  # a round: one candidate's R
    assert len(label.episodes) == res.n_mpc and label.seeds == tuple(
        mpc_seeds(5, query.query_id, 2)
    )
    # A candidate's cost is the mean over R episodes on the query's common MPPI seeds, the
    # do-nothing cost theirs; run again, they give the same figures.
    seeds = mpc_seeds(5, query.query_id, s2.repeats)
    assert len(set(seeds)) == s2.repeats
    again = run([EpisodeSpec(query.s1, query.sg, prior, seed=sd) for sd in seeds])
    assert label.prior_cost == res.history[0].cost == float(np.mean([e.final_cost for e in again]))
    assert label.nothing_cost == again[0].nothing_cost == again[1].nothing_cost
    assert not np.array_equal(again[0].actions, again[1].actions)  # two draws, not one twice
    assert label.reason is None


# --------------------------------------------------------------------------------------------
# many queries side by side, and labels that mean what they say
# --------------------------------------------------------------------------------------------


def test_queries_side_by_side_label_as_each_query_alone():
    """Algorithm 1 run for many queries in rounds (all their next candidates in one call)
    labels every query exactly as running it alone does: its candidates come from its own seed
    and its costs only from its own episodes."""
    from qgmg.optimize.stage2 import stage2_queries

    rng = np.random.default_rng(3)
    priors = [rng.integers(0, 2, K).astype(np.int8) for _ in range(6)]
    priors[0] = np.ones(K, np.int8)
    costs = [NoisyCost(seed=i) for i in range(6)]  # one noise stream per query, in its order
    alone = [stage2(NoisyCost(seed=i), p, cfg2(), seed=100 + i) for i, p in enumerate(priors)]
    rounds = []

    def run_candidates(asks):  # (query, omega, seed index): R = 1, one episode per candidate
        rounds.append(len(asks))
        return [(costs[i](om), 1.0) for i, om, _r in asks]  # doing nothing costs 1 m: feasible

    labels = stage2_queries(run_candidates, priors, cfg2(), [100 + i for i in range(6)])
    assert max(rounds) == 6 and sum(rounds) == sum(r.n_mpc for r in alone)
    for lab, ref in zip(labels, alone, strict=True):
        assert lab.feasible and lab.reason is None
        assert np.array_equal(lab.result.omega_star, ref.omega_star)
        assert [s.cost for s in lab.result.history] == [s.cost for s in ref.history]
        assert lab.prior_cost == ref.history[0].cost and lab.nothing_cost == 1.0


def test_a_query_no_plan_beats_doing_nothing_on_is_infeasible_not_labelled():
    from qgmg.optimize.stage2 import feasibility, stage2_queries

    cfg = cfg2(require_progress=True, progress_margin=0.002)
    prior = np.ones(K, np.int8)
    # Query 0: MPC at the prior ends at 0.05 m, doing nothing at 0.30 m: a label. Query 1: the
    # prior ends at 0.299 m, within the margin of doing nothing: no plan helps.
    nothing = [0.30, 0.30]

    def run_candidates(asks):
        return [(needed_cost(om) + (0.0 if i == 0 else 0.241), nothing[i]) for i, om, _r in asks]

    ok, bad = stage2_queries(run_candidates, [prior, prior], cfg, [0, 1])
    assert ok.feasible and all(ok.result.omega_star[k] == 1 for k in NEEDED)
    assert not bad.feasible and bad.result.stop_reason == "infeasible"
    assert len(bad.result.history) == 1 and np.array_equal(bad.result.omega_star, prior)
    assert "0.2990 m" in bad.reason and "do-nothing cost 0.3000 m" in bad.reason
    assert feasibility(0.2979, 0.30, cfg) is None and feasibility(math.inf, 0.30, cfg)
    assert feasibility(0.5, 0.30, cfg2()) is None  # the paper's procedure labels every query


def test_the_common_mppi_seeds_keep_the_single_episode_seed_first():
    # Labels stored with R = 1 planned with derive(seed, "stage2-mpc", q): R > 1 keeps that
    # seed first and adds R - 1 of its own, every one distinct and the same on every call.
    from qgmg.optimize.stage2 import mpc_seeds
    from qgmg.seeds import derive

    one, three = mpc_seeds(5, "train-3-7", 1), mpc_seeds(5, "train-3-7", 3)
    assert one == [derive(5, "stage2-mpc", "train-3-7")] == three[:1]
    assert three[1:] == [derive(5, "stage2-mpc", "train-3-7", r) for r in (1, 2)]
    assert len(set(three)) == 3 and mpc_seeds(5, "train-3-7", 3) == three
    assert mpc_seeds(5, "train-3-8", 3)[0] != three[0]  # each query draws its own
