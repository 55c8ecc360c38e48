"""Stage 2 decided by evidence: the paired sequential test and the ordered search."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from qgmg import config
from qgmg.optimize.evidence import EvidenceSearch
from qgmg.optimize.sequential import (
    ACCEPT,
    REJECT,
    PairedBound,
    betainc,
    decide,
    paired_bound,
    t_cdf,
    t_quantile,
)
from qgmg.optimize.stage2 import stage2_queries

K = 8
NEEDED = (1, 4, 6)  # removing one of these costs 10 mm
MARGINAL = (3,)  # removing this costs 2 mm: within eps_tol = 3 mm, but not by much


def cfg2(**kw) -> config.Stage2Config:
    base = dict(rule="evidence", eps_tol=0.003, r0=2, r_max=8, r_step=2, confidence=0.9)
    return dataclasses.replace(config.Stage2Config(), **{**base, **kw})


def true_cost(omega: np.ndarray, marginal: tuple[int, ...] = MARGINAL) -> float:
    """0.05 m, plus 10 mm per needed segment missing and 2 mm per marginal one missing."""
    missing = [k for k in range(K) if omega[k] == 0]
    needed = sum(k in NEEDED for k in missing)
    return 0.05 + 0.01 * needed + 0.002 * sum(k in marginal for k in missing)


class Episodes:
    """Synthetic episodes: the true cost plus noise of ``sd`` (m) per (omega, seed) draw, a
    share ``common`` of it the seed's alone (common random numbers pair it away)."""

    def __init__(
        self, seed: int, sd: float = 0.003, common: float = 0.5, marginal=MARGINAL
    ) -> None:
        self.seed, self.sd, self.common, self.marginal = seed, sd, common, marginal

    def cost(self, omega: np.ndarray, r: int) -> float:
        shared = np.random.default_rng([self.seed, r]).normal()
        own = np.random.default_rng([self.seed, r, *omega.tolist()]).normal()
        c = self.common
        return true_cost(omega, self.marginal) + self.sd * (
            math.sqrt(c) * shared + math.sqrt(1 - c) * own
        )

    def __call__(self, asks):
        return [(self.cost(np.asarray(om), r), 1.0) for _i, om, r in asks]


def run_search(episodes: Episodes, cfg: config.Stage2Config, prior=None, order=None):
    prior = np.ones(K, np.int8) if prior is None else prior
    order = np.arange(K) if order is None else order
    (label,) = stage2_queries(episodes, [prior], cfg, [0], [order])
    return label


# --------------------------------------------------------------------------------------------
# the t quantile and the bound
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("p", "df", "want"),
    [(0.9, 1, 3.0777), (0.9, 3, 1.6377), (0.95, 7, 1.8946), (0.8, 1, 1.3764), (0.975, 30, 2.0423)],
)
def test_t_quantile_matches_the_tables(p, df, want):
    assert t_quantile(p, df) == pytest.approx(want, abs=1e-4)
    assert t_cdf(t_quantile(p, df), df) == pytest.approx(p, abs=1e-10)
    assert t_quantile(1 - p, df) == pytest.approx(-want, abs=1e-4)  # symmetric


def test_betainc_edges_and_a_closed_form():
    assert betainc(2.0, 3.0, 0.0) == 0.0 and betainc(2.0, 3.0, 1.0) == 1.0
    assert betainc(1.0, 1.0, 0.3) == pytest.approx(0.3)  # I_x(1, 1) = x
    assert betainc(2.0, 1.0, 0.5) == pytest.approx(0.25)  # I_x(a, 1) = x^a
    with pytest.raises(ValueError, match="0 < p < 1"):
        t_quantile(1.0, 3)


def test_the_bound_takes_the_floor_and_needs_two_pairs():
    b = paired_bound(np.array([0.001, 0.001]), 0.9, sd_floor=0.002)
    # Two equal differences have no spread: the floor's 2 mm is the spread assumed.
    assert b.upper - b.mean == pytest.approx(t_quantile(0.9, 1) * 0.002 / math.sqrt(2))
    assert b.lower < b.mean < b.upper
    with pytest.raises(ValueError, match="at least 2"):
        paired_bound(np.array([0.0]), 0.9, 0.0)


def test_decide_accepts_rejects_and_stays_open():
    eps = 0.003
    assert decide(PairedBound(2, 0.0, -0.002, 0.002), eps, final=False) == ACCEPT
    assert decide(PairedBound(2, 0.01, 0.004, 0.016), eps, final=False) == REJECT
    assert decide(PairedBound(2, 0.002, -0.001, 0.005), eps, final=False) is None
    assert decide(PairedBound(8, 0.002, -0.001, 0.005), eps, final=True) == REJECT


# --------------------------------------------------------------------------------------------
# the search
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(5))
def test_needed_segments_are_kept_and_free_ones_removed(seed):
    label = run_search(Episodes(seed), cfg2())
    res = label.result
    assert res.stop_reason == "decided"
    assert all(res.omega_star[k] == 1 for k in NEEDED)  # a 10 mm removal is never accepted
    # The label is within eps_tol of the prior in truth, and most free segments went (a free
    # removal after the marginal one is judged with 2 of the 3 mm already spent).
    assert true_cost(res.omega_star) - true_cost(np.ones(K, np.int8)) <= 0.003
    free = [k for k in range(K) if k not in NEEDED + MARGINAL]
    assert sum(res.omega_star[k] == 0 for k in free) >= len(free) - 1
    # No candidate is judged twice.
    tried = [s.omega.tobytes() for s in res.history]
    assert len(set(tried)) == len(tried)
    # Every acceptance was decided by its bound, on paired episodes, against the reference.
    for step in res.history[1:]:
        assert (step.upper <= 0.003) == step.accepted or step.episodes == 8
        assert 2 <= step.episodes <= 8
    # Every episode is kept: the reference's first, each candidate's on the reference's seeds.
    eps = label.episodes
    assert len(eps) == res.n_mpc and eps[0].reference and eps[1].reference
    ref_seeds = [e.seed_index for e in eps if e.reference]
    assert ref_seeds == list(range(len(ref_seeds))) == list(range(res.n_seeds))
    assert max(e.seed_index for e in eps if not e.reference) < len(ref_seeds)


def test_the_search_follows_the_order_in_growing_groups():
    order = np.array([7, 0, 2, 5, 3, 1, 4, 6])  # the free segments first, the needed last
    label = run_search(Episodes(0, sd=0.0005), cfg2(k_max0=2, k_max_max=4), order=order)
    first, second = (s.omega for s in label.result.history[1:3])
    assert np.flatnonzero(first == 0).tolist() == [0, 7]  # the order's first two
    assert first[[1, 2, 3, 4, 5, 6]].all()
    assert np.flatnonzero(second == 0).tolist() == [0, 2, 3, 5, 7]  # then a group of three
    # A segment decided "kept" is never proposed again; a rejected group is halved first.
    kept = [s for s in label.result.history[1:] if not s.accepted]
    assert kept and all(s.omega.sum() < K for s in kept)


def test_the_prior_bounds_the_label_and_zero_segments_stay_zero():
    prior = np.array([1, 1, 0, 1, 1, 0, 1, 1], np.int8)
    res = run_search(Episodes(1), cfg2(), prior=prior).result
    assert np.all(res.omega_star <= prior)
    assert all(np.all(s.omega <= prior) for s in res.history)


def test_the_budget_stops_the_search_and_keeps_the_undecided():
    res = run_search(Episodes(2), cfg2(max_episodes=6)).result
    assert res.stop_reason == "budget" and res.n_mpc <= 6 + 8
    assert res.omega_star.sum() >= K - 2  # one decision at most: at most one group removed


def test_a_failed_candidate_episode_is_a_rejection():
    def failing(asks):
        return [(math.inf if om[0] == 0 else 0.05, 1.0) for _i, om, _r in asks]

    res = run_search(failing, cfg2()).result
    assert res.omega_star[0] == 1 and res.stop_reason == "decided"


def test_same_inputs_same_label():
    a, b = run_search(Episodes(3), cfg2()), run_search(Episodes(3), cfg2())
    assert [s.omega.tolist() for s in a.result.history] == [
        s.omega.tolist() for s in b.result.history
    ]
    assert [(e.omega.tolist(), e.seed_index, e.cost) for e in a.episodes] == [
        (e.omega.tolist(), e.seed_index, e.cost) for e in b.episodes
    ]


def test_a_full_round_admits_queries_as_others_finish_and_no_label_changes():
    # Continuous batching: with round_episodes, a query starts once the round has room, so no
    # round is much larger than asked and later queries fill the rounds that early ones leave.
    rng = np.random.default_rng(5)
    priors = [rng.integers(0, 2, K).astype(np.int8) | (np.arange(K) == 1) for _ in range(6)]
    episodes = [Episodes(10 + i) for i in range(6)]
    orders = [rng.permutation(K) for _ in range(6)]

    def labels(room):
        rounds = []

        def run(asks):
            rounds.append(len(asks))
            return [episodes[i]([(i, om, r)])[0] for i, om, r in asks]

        out = stage2_queries(run, priors, cfg2(), list(range(6)), orders, round_episodes=room)
        return out, rounds

    at_once, wide = labels(None)
    filled, narrow = labels(5)
    assert wide[0] == 6 * cfg2().r0  # every query's reference in the first round
    assert narrow[0] == 3 * cfg2().r0  # queries admitted while the round had under 5
    assert len(narrow) > len(wide) and sum(narrow) == sum(wide)
    for a, b in zip(at_once, filled, strict=True):
        assert np.array_equal(a.result.omega_star, b.result.omega_star)
        assert [(e.omega.tolist(), e.seed_index, e.cost) for e in a.episodes] == [
            (e.omega.tolist(), e.seed_index, e.cost) for e in b.episodes
        ]
    with pytest.raises(ValueError, match="round_episodes"):
        stage2_queries(episodes[0], priors[:1], cfg2(), [0], orders[:1], round_episodes=0)


def test_labels_repeat_under_other_seeds_where_the_paper_rule_does_not():
    # The point of the rule: stage 2 run again with independent MPPI seeds gives the same label.
    # One episode's noise here is as wide as eps_tol (3 mm SD), as measured on the local preset;
    # no removal is borderline (each costs 0 or 10 mm), so a label that differs is noise's.
    paper = dataclasses.replace(cfg2(), rule="paper", max_iterations=30, i_grace=3)

    def exact(cfg) -> float:
        same = 0
        for q in range(12):
            a, b = (
                run_search(Episodes(seed + q, marginal=()), cfg).result.omega_star
                for seed in (100, 500)
            )
            same += int(np.array_equal(a, b))
        return same / 12

    evidence, algorithm1 = exact(cfg2()), exact(paper)
    assert evidence >= 0.75 and evidence > algorithm1 + 0.5


def test_bad_settings_and_orders_are_refused():
    with pytest.raises(ValueError, match="permutation"):
        EvidenceSearch(np.ones(K, np.int8), np.arange(K - 1), cfg2())
    with pytest.raises(ValueError, match="r0 <= r_max"):
        EvidenceSearch(np.ones(K, np.int8), np.arange(K), cfg2(r0=4, r_max=3))
    with pytest.raises(config.ConfigError, match="r0 <= r_max"):
        config.override(config.preset("tiny"), ["stage2.r0=6", "stage2.r_max=4"])
    search = EvidenceSearch(np.ones(K, np.int8), np.arange(K), cfg2())
    search.ask()
    with pytest.raises(ValueError, match="needs 2 costs"):
        search.tell([0.05])


def test_removal_order_puts_the_contact_segment_last_and_the_unmoved_first():
    from qgmg.queries import Query, contact_omega, removal_order
    from qgmg.sim.state import State
    from qgmg.sim.tree import make_tree

    cfg = config.preset("tiny")
    tree = make_tree(cfg.tree)
    p, h = tree.n_particles, cfg.sim.velocity_history
    pos = np.asarray(tree.rest, np.float32)[None]
    ee = pos[0, int(np.argmax(tree.segment == 0))] + np.array([-0.02, 0.0, 0.0], np.float32)

    def state(x):
        zeros = np.zeros((1, p, 3))
        return State(x, zeros, ee[None], np.zeros((1, h, 3)), np.zeros((1, p, h, 3)))

    moved = pos.copy()
    last = tree.n_segments - 1
    moved[0, np.asarray(tree.segment) == last] += 0.05  # only the last segment moves
    q = Query("train-0-4", 0, 4, state(pos), state(moved), np.zeros((4, 3)), (last,), "", 0, 0)
    order = removal_order(tree, cfg, q)
    contact = int(np.argmax(contact_omega(tree, cfg, pos[0], ee)))
    assert sorted(order.tolist()) == list(range(tree.n_segments))
    assert order[-1] == contact
    if contact != last:
        assert order[-2] == last  # the moved segment is the most important after the contact
