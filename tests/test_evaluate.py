"""The report's statistics: paired bootstrap headline, the sanity verdict, shared episodes."""

from __future__ import annotations

import numpy as np
import pytest

from qgmg import config
from qgmg.evaluate import bootstrap_ci, headline, mode_baseline, paired, shared_episodes


def _rows(costs: dict[str, list[float]], times: dict[str, list[float]]) -> list[dict]:
    return [
        {"query_id": f"q{i}", "method": m, "final_cost": c, "planning_s": times[m][i]}
        for m, cs in costs.items()
        for i, c in enumerate(cs)
    ]


def test_headline_is_the_paired_ratio_and_difference_with_intervals_around_them():
    rng = np.random.default_rng(0)
    full = rng.uniform(0.01, 0.05, 40)
    costs = {"full": full, "minimal": full * 2.0, "generator": full + 0.004}
    times = {"full": np.full(40, 4.0), "minimal": np.full(40, 1.0), "generator": np.full(40, 2.0)}
    rows = _rows({m: list(v) for m, v in costs.items()}, {m: list(v) for m, v in times.items()})
    head = headline(paired(rows, "final_cost"), paired(rows, "planning_s"), config.preset("tiny"))
    assert head["speedup"] == pytest.approx(2.0) and head["cost_gap"] == pytest.approx(0.004)
    # Every query moved by the same amount: the paired interval has no width.
    assert head["cost_gap_ci"] == pytest.approx((0.004, 0.004))
    assert head["minimal_over_full_cost"] == pytest.approx(2.0) and head["resolution_matters"]


def test_resolution_does_not_matter_when_minimal_is_as_good_as_full():
    full = [0.02, 0.03, 0.01, 0.04]
    rows = _rows({"full": full, "minimal": full}, {"full": [1.0] * 4, "minimal": [0.2] * 4})
    head = headline(paired(rows, "final_cost"), paired(rows, "planning_s"), config.preset("tiny"))
    assert head["minimal_over_full_cost"] == pytest.approx(1.0)
    assert head["resolution_matters"] is False
    assert "speedup" not in head  # no generator rows, no headline


def test_bootstrap_interval_covers_the_mean_and_narrows_with_more_rows():
    rng = np.random.default_rng(3)
    small, large = rng.normal(1.0, 1.0, 20), rng.normal(1.0, 1.0, 2000)
    lo_s, hi_s = bootstrap_ci(small, np.mean, 500, seed=0)
    lo_l, hi_l = bootstrap_ci(large, np.mean, 500, seed=0)
    assert lo_s < small.mean() < hi_s and lo_l < large.mean() < hi_l
    assert hi_l - lo_l < (hi_s - lo_s) / 3
    assert np.isnan(bootstrap_ci(np.array([]), np.mean, 10, seed=0)).all()


def test_shared_episodes_names_methods_whose_rows_all_point_at_a_twin():
    rows = []
    for q in ("q1", "q2"):
        rows += [
            {"query_id": q, "method": "minimal", "traj_shard": f"{q}--minimal"},
            {"query_id": q, "method": "mode", "traj_shard": f"{q}--minimal"},
            {"query_id": q, "method": "full", "traj_shard": f"{q}--full"},
        ]
    assert shared_episodes(rows) == {"mode": "minimal"}
    rows[4]["traj_shard"] = "q2--mode"  # one query ran mode's own episode: not shared
    assert shared_episodes(rows) == {}


def test_mode_baseline_picks_most_frequent_with_deterministic_ties():
    om = np.array([[1, 0, 1], [0, 1, 0], [1, 0, 1], [0, 0, 1]])
    assert mode_baseline(om).tolist() == [1, 0, 1]
    assert mode_baseline(om).dtype == np.int8
    # Tie between [1,1,0] and [0,0,1] (two each): the one with fewer full segments wins,
    # then the lexicographically smaller one; row order does not matter.
    tie = np.array([[1, 1, 0], [0, 0, 1], [1, 1, 0], [0, 0, 1]])
    assert mode_baseline(tie).tolist() == [0, 0, 1]
    assert mode_baseline(tie[::-1]).tolist() == [0, 0, 1]
    assert mode_baseline(np.array([[0, 1], [1, 0]])).tolist() == [0, 1]
    with pytest.raises(ValueError, match=r"\(N, K\)"):
        mode_baseline(np.zeros(3))
    with pytest.raises(ValueError, match="0/1"):
        mode_baseline(np.array([[2, 0]]))


def test_the_trajectory_bootstrap_resamples_whole_trajectories():
    rng = np.random.default_rng(5)
    per_traj = rng.normal(0.0, 1.0, 50)
    values = np.repeat(per_traj, 2)  # the two queries of a trajectory: one outcome
    groups = np.repeat([f"test-{i}" for i in range(50)], 2)
    seen: list[np.ndarray] = []

    def stat(v):
        seen.append(v)
        return v.mean()

    lo_g, hi_g = bootstrap_ci(values, stat, 400, seed=1, groups=groups)
    lo_q, hi_q = bootstrap_ci(values, np.mean, 400, seed=1)
    # Resampling queries treats the twins as independent: an interval ~sqrt(2) too narrow.
    assert hi_g - lo_g > 1.2 * (hi_q - lo_q)
    assert lo_g < values.mean() < hi_g
    # Every resample holds whole trajectories: each value an even number of times.
    for v in seen[:20]:
        _vals, counts = np.unique(v, return_counts=True)
        assert (counts % 2 == 0).all() and len(v) == len(values)
    with pytest.raises(ValueError, match="group labels for 100 rows"):
        bootstrap_ci(values, np.mean, 10, seed=0, groups=groups[:-1])


def test_headline_is_the_papers_generator_with_the_hybrid_and_the_harder_queries_beside():
    rng = np.random.default_rng(2)
    n = 40
    full = rng.uniform(0.01, 0.05, n)
    costs = {
        "full": full,
        "generator": full + 0.006,
        "generator+contact": full + 0.002,
        "contact": full + 0.003,
    }
    times = {"full": [4.0] * n, "generator": [2.0] * n, "generator+contact": [2.5] * n}
    times["contact"] = [1.0] * n
    rows = _rows({m: list(v) for m, v in costs.items()}, times)
    for r in rows:
        r["query_id"] = f"test-{int(r['query_id'][1:]) // 2}-{int(r['query_id'][1:]) % 2}"
        r["nothing_cost"] = 0.1 if r["query_id"].endswith("-1") else 0.01  # the odd are harder
    nothing = {r["query_id"]: r["nothing_cost"] for r in rows}
    head = headline(
        paired(rows, "final_cost"), paired(rows, "planning_s"), config.preset("tiny"), nothing
    )
    assert head["speedup"] == pytest.approx(2.0) and head["cost_gap"] == pytest.approx(0.006)
    assert head["generator_minus_contact"] == pytest.approx(0.003)
    hybrid = head["hybrid"]
    assert hybrid["speedup"] == pytest.approx(1.6) and hybrid["cost_gap"] == pytest.approx(0.002)
    assert hybrid["generator_minus_contact"] == pytest.approx(-0.001)
    assert hybrid["gap_ci_high"] == pytest.approx(hybrid["cost_gap_ci"][1])
    hard = head["hard"]
    assert hard["n"] == n // 2 and hard["threshold"] == pytest.approx(0.055)
    assert hard["generator"]["cost_gap"] == pytest.approx(0.006)
    assert hard["generator+contact"]["n"] == n // 2
