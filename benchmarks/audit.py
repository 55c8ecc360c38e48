"""The label audit's episodes: a query's omega*, full resolution 1^K and ``contact`` on fresh
MPPI seeds.

``benchmarks.labels`` and ``benchmarks.throughput`` re-run stage 2's labels with seeds stage 2
never used, to see whether a label costs what it claims. Built on the run's ``Worker`` (its run,
tree and lockstep); nothing is stored.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from qgmg import records, seeds


def audit_rows(worker: Any, payload: dict) -> list[dict]:
    """One row per episode of ``payload``'s queries (``query_ids``): the query's label
    (``omega_star[q]``, "star"), 1^K ("full") and, with ``contact`` true, the contact
    baseline's omega ("contact"), each with ``seeds`` fresh MPPI seeds, every episode in
    ``worker``'s lockstep; each row the query, which omega, and its final cost."""
    from qgmg.planning.episode import EpisodeSpec
    from qgmg.queries import contact_omega

    ids, r = payload["query_ids"], int(payload["seeds"])
    full = np.ones(worker.tree.n_segments, np.int8)
    plan = []
    for q in ids:
        query = records.query_from(worker.run.load_query(q))
        omegas = {"star": np.asarray(payload["omega_star"][q], np.int8), "full": full}
        if payload.get("contact"):
            s1 = query.s1
            omegas["contact"] = contact_omega(worker.tree, worker.cfg, s1.pos[0], s1.ee_pos[0])
        for name, omega in omegas.items():
            for i in range(r):
                # The same seed for every omega of a query: their costs differ by the omega.
                seed = seeds.derive(worker.run.seed, "audit-mpc", q, i)
                plan.append((q, name, EpisodeSpec(query.s1, query.sg, omega, seed)))
    eps = worker.lockstep([sp for _q, _n, sp in plan])
    return [
        {"query_id": q, "omega": name, "final_cost": float(ep.final_cost)}
        for (q, name, _sp), ep in zip(plan, eps, strict=True)
    ]
