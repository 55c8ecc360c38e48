"""Stage 1 (CMA-ES on dynamics accuracy): the search on synthetic batched costs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from qgmg import config
from qgmg.optimize.stage1 import binarize, cmaes_omega

K = 8


pytestmark = pytest.mark.usefixtures("one_torch_thread")


class CountingCost:
    """A batched cost of binary resolutions that records every call it gets."""

    def __init__(self, fn) -> None:
        self.fn = fn
        self.calls: list[np.ndarray] = []

    def __call__(self, omegas: np.ndarray) -> np.ndarray:
        assert omegas.dtype == np.int8 and omegas.ndim == 2 and omegas.shape[1] == K
        self.calls.append(omegas.copy())
        return np.array([self.fn(o) for o in omegas])


def paper_cfg(**kw) -> config.Stage1Config:
    return dataclasses.replace(config.Stage1Config(), **kw)


def test_binarize_threshold():
    om = binarize(np.array([0.0, 0.49, 0.5, 0.51, 1.0]), 0.5)
    assert om.dtype == np.int8 and om.tolist() == [0, 0, 1, 1, 1]


def test_finds_a_known_optimum():
    # Cost: 0.1 per segment that differs from the target; the L1 term (0.005 each) is too small
    # to outweigh a mismatch, so the optimum is the target itself.
    target = np.array([1, 0, 1, 1, 0, 0, 1, 0], dtype=np.int8)
    cost = CountingCost(lambda o: 0.1 * float(np.sum(o != target)))
    res = cmaes_omega(cost, K, paper_cfg(), seed=0)
    assert res.omega_prior.tolist() == target.tolist()
    assert res.best_cost == 0.0
    assert res.best_objective == pytest.approx(0.005 * res.omega_continuous.sum())
    assert res.trace[-1] <= res.trace[0]


def test_population_is_one_batched_call_per_generation():
    cost = CountingCost(lambda o: float(np.sum(o * np.arange(K))))
    cfg = paper_cfg(max_generations=12)
    res = cmaes_omega(cost, K, cfg, seed=1)
    assert res.n_batched_calls == len(cost.calls) <= res.generations
    assert res.n_evaluations == cfg.popsize * res.generations
    seen = set()
    for rows in cost.calls:
        assert 1 <= len(rows) <= cfg.popsize
        keys = [r.tobytes() for r in rows]
        assert len(set(keys)) == len(keys), "a call repeated a resolution"
        assert not seen & set(keys), "a resolution was rolled out twice"
        seen |= set(keys)
    assert res.n_rollouts == len(seen)


def test_l1_drives_unneeded_segments_to_zero():
    # Only segments 2 and 5 affect the cost; the rest are free and only |omega|_1 sees them.
    needed = [2, 5]
    cost = CountingCost(lambda o: 0.2 * float(sum(1 - o[k] for k in needed)))
    res = cmaes_omega(cost, K, paper_cfg(), seed=2)
    assert np.flatnonzero(res.omega_prior).tolist() == needed
    free = [k for k in range(K) if k not in needed]
    assert np.all(res.omega_continuous[free] < 0.5)


def test_kept_segments_are_in_every_candidate_and_the_prior():
    # Where no segment matters the L1 term collapses everything, except what is kept: that
    # stays at full resolution in every scored omega and in the prior.
    keep = np.zeros(K, np.int8)
    keep[5] = 1
    free = cmaes_omega(CountingCost(lambda o: 0.0), K, paper_cfg(), seed=0)
    assert free.omega_prior.tolist() == [0] * K
    cost = CountingCost(lambda o: 0.0)
    res = cmaes_omega(cost, K, paper_cfg(), seed=0, keep=keep)
    assert (np.concatenate(cost.calls)[:, 5] == 1).all()
    assert res.omega_prior.tolist() == keep.tolist()
    with pytest.raises(ValueError, match="keep must be"):
        cmaes_omega(cost, K, paper_cfg(), seed=0, keep=np.ones(3, np.int8))


def test_seeded_and_leaves_global_numpy_alone():
    def fn(o):
        return float(np.sum(o * (np.arange(K) % 3)))

    np.random.seed(123)
    state = np.random.get_state()[1].copy()
    a = cmaes_omega(CountingCost(fn), K, paper_cfg(max_generations=8), seed=5)
    assert np.array_equal(np.random.get_state()[1], state)
    np.random.standard_normal(1000)  # global draws in between must not change the search
    b = cmaes_omega(CountingCost(fn), K, paper_cfg(max_generations=8), seed=5)
    assert a.trace == b.trace and np.array_equal(a.omega_continuous, b.omega_continuous)
    c = cmaes_omega(CountingCost(fn), K, paper_cfg(max_generations=8), seed=6)
    assert c.trace != a.trace


def test_nonfinite_costs_rank_last():
    # Resolutions without segment 0 "blow up"; the search must avoid them.
    cost = CountingCost(lambda o: np.nan if o[0] == 0 else 0.01 * float(o.sum()))
    res = cmaes_omega(cost, K, paper_cfg(max_generations=15), seed=3)
    assert res.omega_prior[0] == 1
    assert np.isfinite(res.best_objective)


def test_bad_cost_shape_raises():
    with pytest.raises(ValueError, match="expected"):
        cmaes_omega(lambda om: np.zeros(len(om) + 1), K, paper_cfg(), seed=0)


# --------------------------------------------------------------------------------------------
# the real objective on the tiny preset: oracle and an untrained tiny GNN
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def setup(taichi):
    from qgmg.graph import make_resolution
    from qgmg.queries import sample_queries
    from qgmg.sim.tree import make_tree
    from qgmg.sim.world import World

    cfg = config.preset("tiny")
    tree = make_tree(cfg.tree)
    world = World(tree, cfg.sim, batch=1)
    queries = sample_queries(world, cfg, 0, [0, 1]).queries
    assert queries, "the tiny preset produced no query"
    return cfg, tree, make_resolution(tree, cfg.graph), queries[0]


def tiny_gnn(cfg, tree, resolution, **kw):
    import torch

    from qgmg.models.dynamics import DynamicsModel
    from qgmg.models.gnn_dynamics import GNNDynamics

    torch.manual_seed(0)
    model = DynamicsModel(cfg.model, cfg.graph, tree.n_segments, cfg.sim.velocity_history)
    # Untrained: keep predicted accelerations at the 0.1 mm scale so rollouts stay near the tree.
    model.target_norm.set(np.zeros(3), np.full(3, 1e-4))
    return GNNDynamics(model, resolution, cfg.sim, tree, device="cpu", **kw)


def _oracle(cfg, tree, resolution, samples=1):
    from qgmg.planning.oracle import OracleDynamics

    return OracleDynamics(tree, cfg.sim, resolution, samples=samples)


@pytest.mark.parametrize("kind", ["gnn", "oracle"])
def test_multi_omega_rollout_equals_one_rollout_per_omega(setup, kind):
    # Both dynamics implement the interface's rollout_omegas: the GNN batched (graphs of
    # different sizes in one flat batch, optionally chunked), the oracle plainly (one physics
    # rollout, each omega picking its vertices). Either must equal one rollout per omega.
    import torch

    cfg, tree, resolution, query = setup
    if kind == "gnn":
        dyn, exact = tiny_gnn(cfg, tree, resolution, bf16=False), False
    else:
        dyn, exact = _oracle(cfg, tree, resolution, samples=3), True
    omegas = np.random.default_rng(0).integers(0, 2, size=(7, tree.n_segments)).astype(np.int8)
    actions = torch.from_numpy(query.actions)
    whole = dyn.rollout_omegas(query.s1, omegas, actions)
    chunked = dyn.rollout_omegas(query.s1, omegas, actions, batch_graphs=3)
    assert len(whole) == len(chunked) == len(omegas)
    for om, a, b in zip(omegas, whole, chunked, strict=True):
        ro = dyn.rollout(query.s1, om, actions.expand(getattr(dyn, "samples", 1), -1, -1))
        assert a.shape == (resolution.n_vertices(om), 3)
        tol = 0 if exact else 1e-5
        torch.testing.assert_close(a, ro.positions[0, -1], rtol=0, atol=tol)
        torch.testing.assert_close(b, ro.positions[0, -1], rtol=0, atol=tol)
    with pytest.raises(ValueError, match="B=1"):
        dyn.rollout_omegas(query.s1.repeat(2), omegas, actions)
    with pytest.raises(ValueError, match=r"actions \(H, 3\)"):
        dyn.rollout_omegas(query.s1, omegas, actions.unsqueeze(0))
    with pytest.raises(ValueError, match="K=8"):
        dyn.rollout_omegas(query.s1, omegas[:, :5], actions)
    with pytest.raises(ValueError, match="batch_graphs"):
        dyn.rollout_omegas(query.s1, omegas, actions, batch_graphs=-1)


def test_oracle_is_exact_only_at_full_resolution(setup):
    # The true physics replays s_G exactly. Lifted to full resolution, the full graph's prediction
    # is then exact, while a collapsed segment moves rigidly and misses the bending: coarse scores
    # worse, which the sum over each graph's own (fewer) vertices would have hidden.
    from qgmg.optimize.stage1 import make_dynamics_cost

    cfg, tree, resolution, query = setup
    cost = make_dynamics_cost(query, _oracle(cfg, tree, resolution), cfg.plan.delta)
    k = tree.n_segments
    omegas = np.array([[1] * k, [0] * k], dtype=np.int8)
    full, minimal = cost(omegas)
    assert full == 0.0
    assert minimal > 0.0


def test_l1_weight_trades_accuracy_for_fewer_full_segments(setup):
    from qgmg.optimize.stage1 import stage1

    cfg, tree, resolution, query = setup
    oracle = _oracle(cfg, tree, resolution)
    free = dataclasses.replace(cfg, stage1=paper_cfg(max_generations=10, w_dyn=0.0))
    costly = dataclasses.replace(cfg, stage1=paper_cfg(max_generations=10, w_dyn=10.0))
    accurate = stage1(query, oracle, free, seed=0)
    cheap = stage1(query, oracle, costly, seed=0)
    assert not cheap.omega_prior.any()  # each full segment costs more than any error here
    assert accurate.omega_prior.sum() > 0
    assert accurate.best_cost < cheap.best_cost


def test_stage1_with_a_tiny_gnn_completes(setup):
    from qgmg.optimize.stage1 import stage1

    cfg, tree, resolution, query = setup
    dyn = tiny_gnn(cfg, tree, resolution)
    res = stage1(query, dyn, cfg, seed=4)
    assert res.omega_prior.shape == (tree.n_segments,) and res.omega_prior.dtype == np.int8
    assert set(res.omega_prior.tolist()) <= {0, 1}
    assert res.generations == len(res.trace) <= cfg.stage1.max_generations
    assert res.n_batched_calls <= res.generations
    assert res.n_evaluations == cfg.stage1.popsize * res.generations
    assert np.isfinite(res.best_objective) and res.best_cost >= 0.0
    again = stage1(query, dyn, cfg, seed=4)
    assert again.trace == res.trace
