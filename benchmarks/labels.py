"""A label audit: do a finished run's stage-2 labels mean what they say?

    python -m benchmarks.labels --run runs/demo [--queries 60] [--seeds 2] [--json]

On at least ``--queries`` feasible training queries it re-runs the label omega* and full
resolution 1^K with fresh MPPI seeds (``--seeds`` each) that stage 2 never used, and prints:

- the mean label regret, cost(omega*) - cost(1^K), with its bootstrap 95% interval (the goal is a
  mean <= stage2.eps_tol with the upper end <= 2 eps_tol: a label may cost at most what stage 2
  was allowed to give up);
- the fraction of all-zero labels, and of labels that drop the segment the capsule starts
  nearest, and where that segment was lost: already in stage 1's prior, or in stage 2's
  reductions of a prior that kept it;
- ``moved_over_unmoved``: over every training label, how much more often a segment of the
  query's class (the segments that move most) is at full resolution than one outside it (the
  paper's Fig. 3 structure); the same for stage 1's priors.

Nothing is written to the run.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from benchmarks.workers import run_on_workers
from qgmg import config
from qgmg.evaluate import bootstrap_ci
from qgmg.records import labels_view
from qgmg.store import Run


def class_ratio(omegas: list[list[int]], classes: list[list[int]]) -> float:
    """P(full | segment in the query's class) / P(full | segment outside it), over all labels."""
    inside = outside = n_in = n_out = 0
    for om, cls in zip(omegas, classes, strict=True):
        mask = np.zeros(len(om), bool)
        mask[list(cls)] = True
        om = np.asarray(om)
        inside += int(om[mask].sum())
        n_in += int(mask.sum())
        outside += int(om[~mask].sum())
        n_out += int((~mask).sum())
    p_in = inside / max(n_in, 1)
    p_out = outside / max(n_out, 1)
    return float(p_in / p_out) if p_out > 0 else float("inf")


def label_regret(rows: list[dict]) -> tuple[list[str], np.ndarray]:
    """(query ids, cost(omega*) - cost(1^K) of each) from ``benchmarks.audit.audit_rows`` rows,
    each cost the mean over its seeds; a query missing either omega is left out."""
    mean: dict[tuple[str, str], list[float]] = {}
    for r in rows:
        mean.setdefault((r["query_id"], r["omega"]), []).append(r["final_cost"])
    ids = sorted({q for q, _ in mean if (q, "star") in mean and (q, "full") in mean})
    return ids, np.array([np.mean(mean[(q, "star")]) - np.mean(mean[(q, "full")]) for q in ids])


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a run folder with stage-2 labels and models")
    # 60 by default: at 30 queries x 2 seeds the interval is about +-4.5 mm, and two demo runs
    # that differed only in floating-point rounding gave mean regrets 1.6 mm apart.
    ap.add_argument("--queries", type=int, default=60, help="training queries re-run (at least)")
    ap.add_argument("--seeds", type=int, default=2, help="fresh MPPI seeds per omega")
    ap.add_argument("--workers", type=int, default=2, help="worker processes (one CPU each)")
    ap.add_argument("--json", action="store_true", help="print one JSON line")
    args = ap.parse_args(argv)

    from qgmg.queries import contact_omega
    from qgmg.sim.tree import make_tree

    run = Run.open(args.run)
    cfg = config.from_dict(run.config)
    tree = make_tree(cfg.tree)
    s1 = {r["query_id"]: r for r in run.read_table("stage1").to_pylist()}
    view = labels_view(run).to_pylist()  # feasible labels only
    stage2 = run.read_table("stage2").to_pylist()
    n_infeasible = sum(1 for r in stage2 if not r.get("feasible", True))
    if not view:
        raise SystemExit(f"{args.run}: no feasible stage-2 labels to audit")

    stars = {r["query_id"]: r["omega_star"] for r in view}
    drops = {"labels": 0, "in_prior": 0, "in_stage2": 0}
    for r in view:
        q = run.load_query(r["query_id"])
        seg = int(np.argmax(contact_omega(tree, cfg, q["s1_pos"], q["s1_ee_pos"])))
        prior = s1[r["query_id"]]["omega_prior"] if r["query_id"] in s1 else None
        if r["omega_star"][seg] == 0:
            drops["labels"] += 1
            lost = "in_prior" if prior is not None and prior[seg] == 0 else "in_stage2"
            drops[lost] += 1
    ids = sorted(stars)[: max(args.queries, 1)]

    t0 = time.perf_counter()
    per = max(1, cfg.ray.lockstep_episodes // (2 * args.seeds))  # queries per item
    items = [
        (
            f"a{i}",
            {
                "query_ids": ids[i : i + per],
                "seeds": args.seeds,
                "omega_star": {q: stars[q] for q in ids[i : i + per]},
            },
        )
        for i in range(0, len(ids), per)
    ]
    outcomes = run_on_workers(cfg, run.uri, "audit", items, args.workers)
    audited, regret = label_regret([r for o in outcomes if o.ok for r in o.result])
    eps = cfg.stage2.eps_tol
    ci = bootstrap_ci(regret, np.mean, cfg.eval.bootstrap, cfg.seed)
    classes = [r["query_class"] for r in view]
    out = {
        "bench": "labels",
        "run": str(args.run),
        "n_labels": len(view),
        "n_infeasible": n_infeasible,
        "n_audited": len(audited),
        "seeds": args.seeds,
        "regret_mean": float(regret.mean()) if len(regret) else None,
        "regret_ci": list(ci),
        "eps_tol": eps,
        "regret_ok": bool(len(regret) and regret.mean() <= eps and ci[1] <= 2 * eps),
        "all_zero_fraction": float(np.mean([not any(s) for s in stars.values()])),
        "drops_contact_fraction": drops["labels"] / len(view),
        "contact_lost_in_prior": drops["in_prior"],
        "contact_lost_in_stage2": drops["in_stage2"],
        "moved_over_unmoved": class_ratio([r["omega_star"] for r in view], classes),
        "prior_moved_over_unmoved": class_ratio(
            [s1[r["query_id"]]["omega_prior"] for r in view if r["query_id"] in s1],
            [r["query_class"] for r in view if r["query_id"] in s1],
        ),
        "failed_items": sum(1 for o in outcomes if not o.ok),
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    print(json.dumps(out) if args.json else out)
    return out


if __name__ == "__main__":
    main()
