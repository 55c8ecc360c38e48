"""The evaluation's statistics: paired costs and planning times per method, bootstrap intervals
over trajectories, the headline comparisons and the class frequencies of Fig. 3.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from qgmg import config
from qgmg.evaluate.plan import GENERATORS, METHODS
from qgmg.records import episode_method


def paired(eval_rows: list[dict], column: str) -> dict[str, dict[str, float]]:
    """``{method: {query_id: value}}`` of one eval column (rows without a value left out: the
    planning time of an episode planned in lockstep is not measured)."""
    out: dict[str, dict[str, float]] = {}
    for r in eval_rows:
        if r.get(column) is not None:
            out.setdefault(r["method"], {})[r["query_id"]] = float(r[column])
    return out


def bootstrap_ci(
    values: np.ndarray,
    stat,
    n: int,
    seed: int,
    level: float = 0.95,
    groups: np.ndarray | None = None,
) -> tuple[float, float]:
    """Percentile bootstrap interval of ``stat`` over the rows of ``values`` (paired resampling).

    With ``groups`` (one label per row) whole groups are resampled, all of a group's rows
    together: the queries of one trajectory share s1 and the push, so they are not independent.
    """
    rng = np.random.default_rng(seed)
    m = len(values)
    if m == 0:
        return (math.nan, math.nan)
    if groups is None:
        idx = rng.integers(0, m, size=(n, m))
        stats = np.array([stat(values[i]) for i in idx])
    else:
        labels = np.asarray(groups)
        if labels.shape != (m,):
            raise ValueError(f"bootstrap_ci: {labels.shape} group labels for {m} rows")
        members = [np.flatnonzero(labels == g) for g in np.unique(labels)]
        picks = rng.integers(0, len(members), size=(n, len(members)))
        stats = np.array([stat(values[np.concatenate([members[j] for j in p])]) for p in picks])
    lo, hi = np.quantile(stats, [(1 - level) / 2, 1 - (1 - level) / 2])
    return float(lo), float(hi)


def trajectories(query_ids: list[str]) -> np.ndarray:
    """The trajectory of each query id: the bootstrap's groups."""
    from qgmg.queries import trajectory_of

    return np.asarray([trajectory_of(q) for q in query_ids])


def shared_episodes(eval_rows: list[dict]) -> dict[str, str]:
    """``{method: twin}`` for methods whose every row points at the twin's episode (the
    evaluation runs one episode for methods with the same fixed ω). Rows name their episode
    (``episode``, '<query>--<method>'); rows of schema v1 runs name it by ``traj_shard``."""
    shard: dict[str, dict[str, str | None]] = {}
    for r in eval_rows:
        shard.setdefault(r["method"], {})[r["query_id"]] = r.get("episode") or r["traj_shard"]
    out = {}
    for m, mine in shard.items():
        if all(sid and episode_method(sid) != m for sid in mine.values()):
            twins = {episode_method(sid) for sid in mine.values() if sid}
            if len(twins) == 1:
                out[m] = twins.pop()
    return out


def method_table(cost: dict, time_: dict) -> list[dict[str, Any]]:
    """Mean (std) final cost and mean planning time per method, in METHODS order."""
    rows = []
    for m in METHODS:
        if m not in cost:
            continue
        c, t = np.array(list(cost[m].values())), np.array(list(time_.get(m, {}).values()))
        rows.append(
            {
                "method": m,
                "n": len(c),
                "n_alone": len(t),
                "cost_mean": float(c.mean()),
                "cost_std": float(c.std(ddof=1)) if len(c) > 1 else 0.0,
                "planning_s_mean": float(t.mean()) if len(t) else math.nan,
                "planning_s_std": float(t.std(ddof=1)) if len(t) > 1 else 0.0,
            }
        )
    return rows


def difference(
    cost: dict, a: str, b: str, n: int, seed: int, among: list[str] | None = None
) -> tuple[float, tuple[float, float], int]:
    """Mean of cost(a) − cost(b) over the queries both have (of ``among``, if given), its paired
    bootstrap 95% interval resampling trajectories, and the number of queries."""
    q = sorted(set(cost[a]) & set(cost[b]) & (set(among) if among is not None else set(cost[a])))
    d = np.array([cost[a][k] - cost[b][k] for k in q])
    ci = bootstrap_ci(d, np.mean, n, seed, groups=trajectories(q))
    return (float(d.mean()) if len(q) else math.nan), ci, len(q)


def versus(cost: dict, time_: dict, method: str, n: int, seed: int) -> dict[str, Any]:
    """One generator method against ``full`` and ``contact``: speedup full/method, cost gap
    method − full and method − contact, each with a paired bootstrap 95% interval that
    resamples trajectories."""
    out: dict[str, Any] = {}
    if "full" not in cost or method not in cost:
        return out
    # Planning times only where both episodes were planned alone; costs on every query.
    alone = sorted(set(time_.get("full", {})) & set(time_.get(method, {})))
    if alone:
        tf = np.array([time_["full"][k] for k in alone])
        tg = np.array([time_[method][k] for k in alone])
        out["speedup"] = float(tf.mean() / tg.mean())
        out["speedup_ci"] = bootstrap_ci(
            np.stack([tf, tg], axis=1),
            lambda v: v[:, 0].mean() / v[:, 1].mean(),
            n,
            seed,
            groups=trajectories(alone),
        )
        out["n_alone"] = len(alone)
    out["cost_gap"], out["cost_gap_ci"], out["n_cost"] = difference(
        cost, method, "full", n, seed + 1
    )
    out["gap_ci_high"] = out["cost_gap_ci"][1]
    if "contact" in cost:
        mean, ci, _n = difference(cost, method, "contact", n, seed + 3)
        out["generator_minus_contact"], out["generator_minus_contact_ci"] = mean, ci
    return out


def hard_queries(nothing: dict[str, float], quantile: float) -> tuple[float, list[str]]:
    """The do-nothing cost at ``quantile`` of the queries' and the queries above it (the harder
    ones, chosen by a criterion that reads no method's outcome)."""
    if not nothing:
        return math.nan, []
    threshold = float(np.quantile(np.array(list(nothing.values())), quantile))
    return threshold, sorted(q for q, c in nothing.items() if c > threshold)


def headline(
    cost: dict, time_: dict, cfg: config.Config, nothing: dict[str, float] | None = None
) -> dict[str, Any]:
    """The paper's generator against full and contact (top level), the hybrid
    ``generator+contact`` the same way (``hybrid``), the gaps over the harder queries (``hard``:
    do-nothing cost above ``eval.hard_quantile`` of the queries'), and whether resolution matters
    at all (minimal vs full); paired bootstrap 95% intervals over trajectories."""
    n, seed = cfg.eval.bootstrap, cfg.seed
    out: dict[str, Any] = versus(cost, time_, "generator", n, seed)
    hybrid = versus(cost, time_, "generator+contact", n, seed)
    if hybrid:
        out["hybrid"] = hybrid
    if nothing:
        threshold, hard = hard_queries(nothing, cfg.eval.hard_quantile)
        gaps: dict[str, Any] = {"threshold": threshold, "n": len(hard)}
        for m in GENERATORS:
            if "full" in cost and m in cost:
                mean, ci, n_q = difference(cost, m, "full", n, seed + 4, among=hard)
                if n_q:
                    gaps[m] = {"cost_gap": mean, "cost_gap_ci": ci, "n": n_q}
        out["hard"] = gaps
    if "full" in cost and "minimal" in cost:
        q = sorted(set(cost["full"]) & set(cost["minimal"]))
        cf = np.mean([cost["full"][k] for k in q])
        ratio = float(np.mean([cost["minimal"][k] for k in q]) / cf) if cf > 0 else math.inf
        _mean, ci, _n = difference(cost, "minimal", "full", n, seed + 2)
        out["minimal_over_full_cost"] = ratio
        out["minimal_minus_full_ci"] = ci
        out["resolution_matters"] = bool(ratio >= cfg.eval.matters_ratio and ci[0] > 0)
    return out


def nothing_costs(eval_rows: list[dict]) -> dict[str, float]:
    """``{query_id: do-nothing cost}`` (the same for every method of a query)."""
    return {
        r["query_id"]: float(r["nothing_cost"])
        for r in eval_rows
        if r.get("nothing_cost") is not None
    }


def class_frequencies(
    omegas: list[list[int]], labels: list[str], min_count: int = 1
) -> dict[str, np.ndarray]:
    """Per query class, how often each segment is at full resolution (K frequencies)."""
    by: dict[str, list[list[int]]] = {}
    for om, lab in zip(omegas, labels, strict=True):
        by.setdefault(lab, []).append(om)
    return {lab: np.asarray(v, float).mean(axis=0) for lab, v in by.items() if len(v) >= min_count}
