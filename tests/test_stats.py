"""qgmg.data.stats: exact, mergeable statistics; quantiles merged across shards exactly."""

from __future__ import annotations

import numpy as np
import pytest

from qgmg import config
from qgmg.data.stats import (
    QUANTILES,
    STATS_FILE,
    Partial,
    exact_stats,
    from_key,
    normaliser_of,
    read_stats,
    to_key,
    write_stats,
)
from qgmg.store import Run


def _shards(seed: int, dtype) -> list[np.ndarray]:
    """Uneven shards of a skewed, signed column with ties, zeros of both signs and a huge range."""
    rng = np.random.default_rng(seed)
    out = [
        rng.lognormal(0.0, 2.0, 5000),
        -rng.exponential(3.0, 17),
        np.repeat(rng.normal(size=7), 300),  # ties
        np.array([0.0, -0.0, 1e-30, -1e30, 5e29]),
        rng.normal(100.0, 1e-3, 2001),
    ]
    return [a.astype(dtype) for a in out]


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_keys_sort_as_the_values_and_round_trip(dtype):
    v = np.concatenate(_shards(1, dtype))
    k = to_key(v)
    order = np.argsort(v, kind="stable")
    assert (np.diff(k[order].astype(np.float64)) >= 0).all() or (np.diff(k[order]) >= 0).all()
    for x in v[:50]:
        assert from_key(int(to_key(np.array([x], dtype))[0]), dtype) == float(x)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_merged_quantiles_are_the_quantiles_of_the_whole_column(dtype):
    shards = _shards(2, dtype)
    whole = np.concatenate(shards)
    qs = (*QUANTILES, 0.0, 1.0, 0.3337)
    stats = exact_stats(lambda: iter({"x": s} for s in shards), qs)["x"]
    x = whole.astype(np.float64)  # interpolated in float64 (np.quantile of float32 is float32)
    for q in qs:
        assert stats["quantiles"][f"{q:g}"] == float(np.quantile(x, q)), q
    assert stats["count"] == len(whole) and stats["min"] == x.min() and stats["max"] == x.max()
    assert stats["mean"] == pytest.approx(x.mean(), rel=1e-12)
    assert stats["std"] == pytest.approx(x.std(), rel=1e-12)
    # A weighted mean of per-shard medians is not the median: the merge must not do that.
    sizes = np.array([len(s) for s in shards])
    weighted = float(np.dot([np.median(s) for s in shards], sizes) / sizes.sum())
    assert abs(weighted - stats["quantiles"]["0.5"]) > 1.0


def test_partials_merge_exactly_in_any_order():
    shards = _shards(3, np.float64)
    a = Partial.of(shards[0])
    for s in shards[1:]:
        a = a.merge(Partial.of(s))
    b = Partial.of(shards[-1])
    for s in shards[-2::-1]:
        b = Partial.of(s).merge(b)
    whole = Partial.of(np.concatenate(shards))
    for p in (a, b):
        assert np.array_equal(p.hist, whole.hist) and p.count == whole.count
        assert (p.min, p.max) == (whole.min, whole.max)
        assert p.mean == pytest.approx(whole.mean, rel=1e-12)
        assert p.m2 == pytest.approx(whole.m2, rel=1e-10)
    with pytest.raises(ValueError, match="cannot merge a <f4 column with a <f8"):
        Partial.of(np.ones(2, np.float32)).merge(a)


def test_nonfinite_values_are_counted_apart():
    v = np.array([1.0, np.nan, 2.0, np.inf, 3.0])
    s = exact_stats(lambda: iter([{"x": v[:2]}, {"x": v[2:]}]), (0.5,))["x"]
    assert s["count"] == 3 and s["nonfinite"] == 2 and s["quantiles"]["0.5"] == 2.0


def _interactions(rng, n: int, t: int, m: int, h: int, k: int) -> dict[str, np.ndarray]:
    return {
        "particles": np.arange(m, dtype=np.int64),
        "pos": rng.normal(size=(n, t + 1, m, 3)).astype(np.float32),
        "vel_hist0": rng.normal(size=(n, m, h, 3)).astype(np.float32),
        "ee_pos": rng.normal(size=(n, t + 1, 3)).astype(np.float32),
        "ee_hist0": rng.normal(size=(n, h, 3)).astype(np.float32),
        "actions": rng.normal(size=(n, t, 3)).astype(np.float32) * 0.01,
        "omega": rng.integers(0, 2, size=(n, t, k)).astype(np.int8),
    }


def test_a_runs_stats_file_is_written_once_and_refreshed_when_labels_land(tmp_path):
    cfg = config.preset("tiny")
    run = Run.create(str(tmp_path / "run"), config.to_dict(cfg), seed=1)
    assert read_stats(run) is None
    rng = np.random.default_rng(0)
    h, k, t = cfg.sim.velocity_history, run.dims["K"], cfg.interactions.steps_per_trajectory
    shards = [_interactions(rng, n, t, 6, h, k) for n in (2, 3, 1)]
    for i, a in enumerate(shards):
        run.write_arrays("interactions", f"i{i:05d}", a)
    stats = write_stats(run)
    assert read_stats(run) == stats and run.exists(STATS_FILE)
    f = stats["features"]
    pos_y = np.concatenate([a["pos"][..., 1].ravel() for a in shards])
    want = float(np.quantile(pos_y.astype(np.float64), 0.25))
    assert f["interactions.pos.y"]["quantiles"]["0.25"] == want
    acc = np.concatenate([np.diff(a["pos"], 2, axis=1)[..., 2].ravel() for a in shards])
    assert f["interactions.accel.z"]["count"] == len(acc)
    assert f["interactions.accel.z"]["max"] == float(acc.max())
    assert f["interactions.action.x"]["unit"] == "m" and "stage2.c_star" not in f
    stamp = run.stamp(STATS_FILE)
    assert write_stats(run) == stats and run.stamp(STATS_FILE) == stamp  # nothing new: kept
    costs = [0.5, 0.1, 0.3]
    run.write_rows("stage2", "s0", [_label(f"q{i}", c, i != 1, k) for i, c in enumerate(costs)])
    again = write_stats(run)["features"]
    assert again["stage2.c_star"]["count"] == 2  # the feasible labels only
    assert again["stage2.c_star"]["quantiles"]["0.5"] == pytest.approx(0.4)
    assert again["interactions.pos.y"] == f["interactions.pos.y"]


def _label(qid: str, c: float, feasible: bool, k: int) -> dict:
    return {
        "query_id": qid,
        "omega_star": [1] * k,
        "c_star": c,
        "history": [],
        "feasible": feasible,
        "reason": None if feasible else "no progress",
        "seeds": 1,
        "prior_cost": c,
        "nothing_cost": 2 * c,
        "stop_reason": "grace" if feasible else "infeasible",
        "n_mpc": 1,
        "wall_s": 0.1,
        "traj_shard": None,
        "traj_index": None,
    }


def test_normaliser_stats_stay_while_their_interactions_do(tmp_path):
    cfg = config.preset("tiny")
    run = Run.create(str(tmp_path / "run"), config.to_dict(cfg), seed=1)
    rng = np.random.default_rng(1)
    h, k, t = cfg.sim.velocity_history, run.dims["K"], cfg.interactions.steps_per_trajectory
    run.write_arrays("interactions", "i00000", _interactions(rng, 2, t, 6, h, k))
    inputs = {"data": {"arrays:interactions": run.content_digest("interactions", "arrays")}}
    entry = {"inputs": inputs, "stats": {"node": {"mean": [0.25], "std": [1.5]}}}
    write_stats(run, {"dynamics": entry})
    assert normaliser_of(run, "dynamics") == entry and normaliser_of(run, "generator") is None
    run.write_rows("stage2", "s0", [_label("q0", 0.2, True, k)])
    assert write_stats(run)["normaliser"] == {"dynamics": entry}  # labels landing keep it
    run.write_arrays("interactions", "i00001", _interactions(rng, 1, t, 6, h, k))
    assert "normaliser" not in write_stats(run)  # of other interactions now: dropped
    assert normaliser_of(run, "dynamics") is None
