"""Which evaluation episodes run: each method's omega, the episodes of the held-out queries, the
ones that share an episode, the ones planned alone, and the work items that carry them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from qgmg import config
from qgmg.orchestrate import lockstep_groups
from qgmg.queries import query_ids
from qgmg.records import episode_id, labels_view
from qgmg.store import Run

# The paper's four; `generator+contact`, the paper's generator's sample plus the segment the
# capsule starts nearest (so its omega always contains `contact`'s); and `contact`, a hand rule
# (only that segment at full resolution) that shows how much of the generator's job the contact
# point alone does.
METHODS = ("full", "minimal", "mode", "generator", "generator+contact", "contact")
# The methods that choose omega per query (the others plan every query at one omega).
GENERATORS = ("generator", "generator+contact")
PER_QUERY = (*GENERATORS, "contact")


def mode_baseline(omega_star: np.ndarray) -> np.ndarray:
    """The most frequent row of ω* (N, K) as (K,) int8; ties go to the fewest full segments, then
    the lexicographically smallest ω (the cheaper model first, and always the same answer)."""
    arr = np.asarray(omega_star)
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"omega_star must be a non-empty (N, K) array, got shape {arr.shape}")
    if not np.isin(arr, (0, 1)).all():
        raise ValueError("omega_star must hold only 0/1 values")
    rows, counts = np.unique(arr.astype(np.int8), axis=0, return_counts=True)
    # np.unique sorts rows lexicographically; lexsort keys: last is primary.
    order = np.lexsort((np.arange(len(rows)), rows.sum(1), -counts))
    return rows[order[0]].astype(np.int8)


def fixed_omegas(run: Run, k: int) -> dict[str, list[int]]:
    """The methods whose omega is the same for every query: ``full``, ``minimal`` and ``mode``
    (the most frequent training omega*; all ones before any stage-2 row exists)."""
    # Only training queries have stage-2 rows, so the view is the training data.
    stars = labels_view(run).column("omega_star").to_pylist()
    mode = mode_baseline(np.asarray(stars, np.int8)).tolist() if stars else [1] * k
    return {"full": [1] * k, "minimal": [0] * k, "mode": mode}


def method_omegas(run: Run, k: int) -> dict[str, list[int] | None]:
    """Every method's omega: the fixed ones', None for those that choose it per query (the
    generators and ``contact``, in the worker)."""
    return {**{m: None for m in PER_QUERY}, **fixed_omegas(run, k)}


def episode_groups(
    methods: Sequence[str], omegas: dict[str, list[int] | None]
) -> list[tuple[str, list[str]]]:
    """(method, others) pairs, in ``methods`` order: each method with a fixed omega leads the
    later ones with the same omega (they share its deterministic episode); a method that picks
    omega per query (None) leads alone."""
    groups: dict[tuple, tuple[str, list[str]]] = {}
    for m in methods:
        key = tuple(omegas[m]) if omegas.get(m) is not None else (m,)
        if key in groups:
            groups[key][1].append(m)
        else:
            groups[key] = (m, [])
    return list(groups.values())


def eval_episodes(run: Run, cfg: config.Config) -> list[dict]:
    """The evaluation's episodes: one per (held-out query, method), ``mode`` from the training
    omega*, each with the methods that share it and whether it is planned alone.

    Methods with the same fixed omega (``mode`` is often ``minimal``'s) share one episode: it is
    deterministic given the query, omega and seed, so its rows are written for each of them
    (``also``) and it is named after the first. The first ``eval.n_alone`` test queries are
    planned alone (their planning times are the paper's); the rest run in lockstep.
    """
    k = cfg.tree.n_segments
    ids = query_ids(run, "test")[: cfg.eval.n_test]
    omegas = method_omegas(run, k)
    groups = episode_groups(METHODS, omegas)  # the same for every query
    return [
        {
            "query_id": q,
            "method": m,
            "omega": omegas[m],
            "also": also,
            "alone": i < cfg.eval.n_alone,
        }
        for i, q in enumerate(ids)
        for m, also in groups
    ]


def eval_plan(
    run: Run, cfg: config.Config, pool_size: Callable[[int], int]
) -> list[tuple[str, dict]]:
    """Work items for the episodes not yet committed: one per episode planned alone, and groups
    of ``ray.lockstep_episodes`` for the rest, sized to the ``pool_size(n)`` workers a fan-out of
    n items gets."""
    done = run.committed("eval", "table")
    todo = [
        e for e in eval_episodes(run, cfg) if episode_id(e["query_id"], e["method"]) not in done
    ]
    alone = [[e] for e in todo if e["alone"]]
    rest = [e for e in todo if not e["alone"]]
    together = lockstep_groups(rest, cfg.ray.lockstep_episodes, pool_size(len(todo)))
    return [
        (episode_id(g[0]["query_id"], g[0]["method"]), {"episodes": g, "alone": g[0]["alone"]})
        for g in alone + together
    ]
