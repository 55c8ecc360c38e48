"""Normalisation: running stats, the standardiser, and the dynamics normaliser's stats as a
JSON-able dict (computed from minibatches, checked, installed exactly after a JSON round trip)."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from dynamics_helpers import dyn_model, tiny_setup

from qgmg.models.normalise import (
    STATS_KINDS,
    RunningStats,
    Standardiser,
    check_stats,
    normaliser_stats,
)

SIZES = {"node": 4, "edge": 3, "global": 2, "target": 3}


def test_running_stats_and_standardiser():
    rng = np.random.default_rng(0)
    x = rng.normal([1.0, -2.0], [0.5, 3.0], (4000, 2))
    rs = RunningStats(2)
    rs.add(x[:1000])
    rs.add(torch.from_numpy(x[1000:]))
    mean, std = rs.result()
    np.testing.assert_allclose(mean, x.mean(0), rtol=1e-9)
    np.testing.assert_allclose(std, x.std(0), rtol=1e-9)
    norm = Standardiser(2, eps=1e-6)
    norm.set(mean, np.array([0.0, std[1]]))  # a constant feature: std floored, finite
    y = norm(torch.tensor(x[:5], dtype=torch.float32))
    assert torch.isfinite(y).all()
    torch.testing.assert_close(norm.inverse(y), torch.tensor(x[:5], dtype=torch.float32))
    with pytest.raises(ValueError, match="no rows"):
        RunningStats(2).result()
    with pytest.raises(ValueError, match="finite"):
        norm.set(np.array([np.nan, 0.0]), np.ones(2))


def _minibatches(n_samples: int, seed: int = 0):
    """Synthetic training samples (n, 2) and a ``minibatch`` that gives each sample its own
    rows (a graph of 3 nodes, 5 edges, 1 global; 3 target rows of which 2 are free), so the
    expected stats can be computed directly."""
    rng = np.random.default_rng(seed)
    samples = np.stack([np.arange(n_samples), rng.integers(0, 9, n_samples)], 1)
    rows = {
        int(i): SimpleNamespace(
            nodes=torch.tensor(rng.normal(1.0, 2.0, (3, 4)), dtype=torch.float32),
            edges=torch.tensor(rng.normal(-1.0, 0.5, (5, 3)), dtype=torch.float32),
            globals=torch.tensor(rng.normal(0.0, 3.0, (1, 2)), dtype=torch.float32),
            target=torch.tensor(rng.normal(0.2, 1e-3, (3, 3)), dtype=torch.float32),
        )
        for i in samples[:, 0]
    }
    seen = []

    def minibatch(pick):
        seen.append(pick.copy())
        parts = [rows[int(i)] for i in pick[:, 0]]
        g = SimpleNamespace(
            **{k: torch.cat([getattr(p, k) for p in parts]) for k in ("nodes", "edges", "globals")}
        )
        free = torch.tensor([True, True, False] * len(parts))
        return g, torch.cat([p.target for p in parts]), free

    return samples, rows, minibatch, seen


def test_normaliser_stats_are_those_of_the_drawn_samples():
    samples, rows, minibatch, seen = _minibatches(40)
    stats = normaliser_stats(samples, minibatch, SIZES, seed=3, n_samples=25, batch=4)
    assert set(stats) == set(STATS_KINDS)
    drawn = np.concatenate(seen)
    assert len(drawn) == 25 and len({int(i) for i in drawn[:, 0]}) == 25  # without replacement
    assert all(len(b) <= 4 for b in seen)
    parts = [rows[int(i)] for i in drawn[:, 0]]
    for kind, attr in (("node", "nodes"), ("edge", "edges"), ("global", "globals")):
        x = torch.cat([getattr(p, attr) for p in parts]).double().numpy()
        np.testing.assert_allclose(stats[kind]["mean"], x.mean(0), rtol=1e-9)
        np.testing.assert_allclose(stats[kind]["std"], x.std(0), rtol=1e-7)
    # Targets (free rows only) are scaled by their RMS, not centred: zero stays zero.
    t = torch.cat([p.target[:2] for p in parts]).double().numpy()
    assert stats["target"]["mean"] == [0.0, 0.0, 0.0]
    np.testing.assert_allclose(stats["target"]["std"], np.sqrt((t * t).mean(0)), rtol=1e-7)
    # Seeded: the same seed draws the same samples, another seed others; all plain floats.
    again = normaliser_stats(samples, _minibatches(40)[2], SIZES, 3, 25, 4)
    assert again == stats and json.loads(json.dumps(stats)) == stats
    other = normaliser_stats(samples, _minibatches(40)[2], SIZES, 4, 25, 4)
    assert other["node"]["mean"] != stats["node"]["mean"]
    # Fewer samples than asked for: every one of them, once.
    samples, _rows, minibatch, seen = _minibatches(6)
    normaliser_stats(samples, minibatch, SIZES, 0, 100, 4)
    assert sorted(int(i) for i in np.concatenate(seen)[:, 0]) == list(range(6))
    with pytest.raises(ValueError, match="no rows"):
        normaliser_stats(samples[:0], minibatch, SIZES, 0, 100, 4)


def test_stats_installed_from_json_are_the_computed_ones_bit_for_bit():
    cfg, tree, _res = tiny_setup()
    model = dyn_model(cfg, tree)
    rng = np.random.default_rng(5)
    sizes = model.stats_sizes()
    assert sizes["target"] == 3 and list(sizes) == list(STATS_KINDS)
    stats = {
        k: {"mean": rng.normal(0, 1, n).tolist(), "std": rng.uniform(0, 2, n).tolist()}
        for k, n in sizes.items()
    }
    stats["edge"]["std"][0] = 0.0  # a constant feature: floored at norm_eps, stays finite
    model.set_stats(stats)
    twin = dyn_model(cfg, tree)
    twin.set_stats(json.loads(json.dumps(stats)))
    for k, v in model.state_dict().items():
        assert torch.equal(twin.state_dict()[k], v), k
    want = torch.tensor(stats["node"]["mean"], dtype=torch.float32)
    assert torch.equal(model.node_norm.mean, want)
    assert float(model.edge_norm.std[0]) == pytest.approx(cfg.model.norm_eps)


def test_bad_stats_are_refused_naming_what_is_wrong():
    good = {k: {"mean": [0.0] * n, "std": [1.0] * n} for k, n in SIZES.items()}
    assert set(check_stats(good, SIZES)) == set(STATS_KINDS)
    bad_cases = [
        ([1, 2], "must be a dict"),
        ({k: v for k, v in good.items() if k != "edge"}, r"lack \['edge'\]"),
        (
            {**good, "node": {"mean": [0.0] * 3, "std": [1.0] * 4}},
            r"node\.mean must be a list of 4",
        ),
        ({**good, "global": {"mean": [0.0, float("nan")], "std": [1.0, 1.0]}}, "global.mean"),
        ({**good, "target": {"mean": [0.0] * 3, "std": [1.0, True, 1.0]}}, "target.std"),
        ({**good, "edge": {"mean": [0.0] * 3, "std": [1.0, -1.0, 1.0]}}, r"edge\.std must be >= 0"),
        ({**good, "edge": [0.0] * 3}, "edge.mean"),
    ]
    for stats, match in bad_cases:
        with pytest.raises(ValueError, match=match):
            check_stats(stats, SIZES)
