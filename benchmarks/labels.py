"""A label audit: do a finished run's stage-2 labels mean what they say?

    python -m benchmarks.labels --run runs/demo [--queries 60] [--seeds 2] [--no-repeat] [--json]

On at least ``--queries`` feasible training queries it re-runs the label omega*, full resolution
1^K and ``contact``'s omega on the same fresh MPPI seeds (``--seeds`` each, one lockstep call)
that stage 2 never used, and prints:

- the mean label regret, cost(omega*) - cost(1^K), with its bootstrap 95% interval over
  trajectories (the goal is a mean <= stage2.eps_tol with the upper end <= 2 eps_tol: a label may
  cost at most what stage 2 was allowed to give up);
- ``label_minus_contact``: cost(omega*) - cost(contact) on those seeds, with its interval, SD
  over queries and ``_resolvable`` (the interval's half-width: the smallest difference it tells
  from zero);
- the fraction of all-zero labels, and of labels that drop the segment the capsule starts
  nearest (``contact_drop_rate``), where that segment was lost (already in stage 1's prior, or
  in stage 2's reductions of a prior that kept it) and what the audited drops cost against
  ``contact`` and against full (``contact_drop_minus_contact``, ``contact_drop_minus_full``);
- ``label_size`` (mean segments at full resolution) and the shares of labels that equal,
  contain or omit contact's omega, over every feasible label;
- ``moved_over_unmoved``: over every training label, how much more often a segment of the
  query's class (the segments that move most) is at full resolution than one outside it (the
  paper's Fig. 3 structure); the same for stage 1's priors;
- ``sibling_exact``: among queries cut from the same trajectory (same start, same push,
  different T_window), the share of pairs whose labels are identical;
- unless ``--no-repeat``: stage 2 rerun on the audited queries from their stored stage-1 priors
  with an independent seed (run seed derived with "repeat"): ``repeat_exact``, the share of
  identical omega*, and ``repeat_segment_agreement``, the mean share of segments that agree,
  over the queries feasible both times; and ``cpu_s_per_label``, the rerun's CPU seconds per
  query rerun, stage 2 alone (measured by the rerun, one thread per worker; ``cpu_s_source``
  says so; ``cpu_s_per_feasible_label`` per label it gave).

Nothing is written to the run.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from itertools import combinations
from typing import Any

import numpy as np

from benchmarks import require_at_least_one
from benchmarks.fresh_queries import paired_spread
from benchmarks.workers import run_on_workers
from qgmg import config
from qgmg.evaluate import bootstrap_ci
from qgmg.evaluate.compare import difference
from qgmg.optimize.stage2 import item_size
from qgmg.queries import trajectory_of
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


def mean_costs(rows: list[dict]) -> dict[str, dict[str, float]]:
    """``{omega name: {query id: mean final cost over its seeds}}`` of ``audit_rows`` rows."""
    acc: dict[str, dict[str, list[float]]] = {}
    for r in rows:
        acc.setdefault(r["omega"], {}).setdefault(r["query_id"], []).append(r["final_cost"])
    return {m: {q: float(np.mean(v)) for q, v in per.items()} for m, per in acc.items()}


def label_regret(rows: list[dict]) -> tuple[list[str], np.ndarray]:
    """(query ids, cost(omega*) - cost(1^K) of each) from ``benchmarks.audit.audit_rows`` rows,
    each cost the mean over its seeds; a query missing either omega is left out."""
    cost = mean_costs(rows)
    star, full = cost.get("star", {}), cost.get("full", {})
    ids = sorted(set(star) & set(full))
    return ids, np.array([star[q] - full[q] for q in ids])


def sibling_exact(stars: Mapping[str, Sequence[int]]) -> tuple[float, int]:
    """(share of identical labels, pairs) over pairs of queries cut from one trajectory (the
    ids' trajectory part equal: same start and push, another T_window); nan without pairs."""
    by: dict[str, list[tuple[int, ...]]] = {}
    for q, om in stars.items():
        by.setdefault(trajectory_of(q), []).append(tuple(int(v) for v in om))
    same = [a == b for labels in by.values() for a, b in combinations(labels, 2)]
    return (float(np.mean(same)) if same else math.nan), len(same)


def agreement(
    a: Mapping[str, Sequence[int]], b: Mapping[str, Sequence[int]]
) -> tuple[float, float, int]:
    """(share of queries with identical omegas, mean per-segment agreement, queries) over the
    queries in both ``a`` and ``b``; nan without any."""
    qs = sorted(set(a) & set(b))
    if not qs:
        return math.nan, math.nan, 0
    same = [np.array_equal(np.asarray(a[q]), np.asarray(b[q])) for q in qs]
    seg = [float(np.mean(np.asarray(a[q]) == np.asarray(b[q]))) for q in qs]
    return float(np.mean(same)), float(np.mean(seg)), len(qs)


def contact_shares(
    stars: Mapping[str, Sequence[int]], contacts: Mapping[str, Sequence[int]]
) -> dict[str, float]:
    """The labels' mean size (segments at full resolution) and the shares that equal, contain
    (every contact segment full, equal included) or omit (some contact segment dropped: a
    ``contact_drop``) contact's omega, over the queries in both."""
    qs = sorted(set(stars) & set(contacts))
    if not qs:
        return dict.fromkeys(("label_size", "equal_contact", "contain_contact", "omit_contact"))
    s = np.array([stars[q] for q in qs], np.int8)
    c = np.array([contacts[q] for q in qs], np.int8)
    contain = np.all(s >= c, axis=1)
    return {
        "label_size": float(s.sum(axis=1).mean()),
        "equal_contact": float(np.all(s == c, axis=1).mean()),
        "contain_contact": float(contain.mean()),
        "omit_contact": float((~contain).mean()),
    }


def paired_figures(
    cost: dict[str, dict[str, float]],
    a: str,
    b: str,
    cfg: config.Config,
    among: list[str] | None = None,
    seed_offset: int = 0,
) -> dict[str, Any]:
    """cost(a) - cost(b) over the queries both have (of ``among``): mean, paired bootstrap 95%
    interval over trajectories, SD over queries, resolvable difference (the interval's
    half-width) and the number of queries; Nones where no query has both."""
    if a not in cost or b not in cost or not (set(cost[a]) & set(cost[b]) & set(among or cost[a])):
        return {"mean": None, "ci": None, "sd": None, "resolvable": None, "n": 0}
    mean, ci, n = difference(cost, a, b, cfg.eval.bootstrap, cfg.seed + seed_offset, among)
    sd, _n = paired_spread(cost, a, b, among)
    return {"mean": mean, "ci": list(ci), "sd": sd, "resolvable": (ci[1] - ci[0]) / 2, "n": n}


def relabel(worker: Any, payload: dict) -> dict:
    """Stage 2 (``label_queries``) of ``payload``'s queries from their stored priors on
    ``worker``, with the run seed derived with ``payload["tag"]``: an independent rerun; the
    labels, feasibility, episodes and the CPU seconds it took. Nothing stored."""
    from qgmg import records, seeds

    ids = payload["query_ids"]
    queries = [records.query_from(worker.run.load_query(q)) for q in ids]
    priors = [np.asarray(payload["priors"][q], np.int8) for q in ids]
    # The worker's own stage 2 (its removal orders and rounds, as the pipeline's): a rerun
    # that differs from the stored labels in its seeds alone.
    run_seed = seeds.derive(worker.run.seed, payload.get("tag", "repeat"))
    c0 = time.process_time()
    labels = worker.label(queries, priors, run_seed)
    return {
        "query_ids": ids,
        "omega_star": [[int(v) for v in lab.result.omega_star] for lab in labels],
        "feasible": [bool(lab.feasible) for lab in labels],
        "n_mpc": [int(lab.result.n_mpc) for lab in labels],
        "cpu_s": time.process_time() - c0,
    }


def chunks(ids: list[str], per: int) -> list[list[str]]:
    """``ids`` in consecutive groups of ``per``."""
    return [ids[i : i + per] for i in range(0, len(ids), per)]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a run folder with stage-2 labels and models")
    # 60 by default: at 30 queries x 2 seeds the interval is about +-4.5 mm, and two demo runs
    # that differed only in floating-point rounding gave mean regrets 1.6 mm apart.
    ap.add_argument("--queries", type=int, default=60, help="training queries re-run (at least)")
    ap.add_argument("--seeds", type=int, default=2, help="fresh MPPI seeds per omega")
    ap.add_argument("--workers", type=int, default=2, help="worker processes (one CPU each)")
    ap.add_argument(
        "--no-repeat",
        dest="repeat",
        action="store_false",
        help="skip the stage-2 rerun (repeat_*, cpu_s_per_label): the audit's episodes only",
    )
    ap.add_argument("--json", action="store_true", help="print one JSON line")
    args = ap.parse_args(argv)
    require_at_least_one(ap, args, "queries", "seeds", "workers")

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
    contacts: dict[str, list[int]] = {}
    drops = {"labels": 0, "in_prior": 0, "in_stage2": 0}
    for r in view:
        q = run.load_query(r["query_id"])
        omega = contact_omega(tree, cfg, q["s1_pos"], q["s1_ee_pos"])
        contacts[r["query_id"]] = [int(v) for v in omega]
        seg = int(np.argmax(omega))
        prior = s1[r["query_id"]]["omega_prior"] if r["query_id"] in s1 else None
        if r["omega_star"][seg] == 0:
            drops["labels"] += 1
            lost = "in_prior" if prior is not None and prior[seg] == 0 else "in_stage2"
            drops[lost] += 1
    ids = sorted(stars)[: args.queries]

    t0 = time.perf_counter()
    per = max(1, cfg.ray.lockstep_episodes // (3 * args.seeds))  # queries per item
    items = [
        (
            f"a{i}",
            {
                "query_ids": part,
                "seeds": args.seeds,
                "omega_star": {q: stars[q] for q in part},
                "contact": True,
                "unit": "audit",
            },
        )
        for i, part in enumerate(chunks(ids, per))
    ]
    if args.repeat:  # the rerun's items after the audit's, on the same pool's workers
        per2 = item_size(cfg.stage2, cfg.ray.lockstep_episodes, cfg.ray.stage2_item_batches)
        rerun = [q for q in ids if q in s1]
        items += [
            (
                f"r{i}",
                {
                    "query_ids": part,
                    "priors": {q: s1[q]["omega_prior"] for q in part},
                    "unit": "relabel",
                },
            )
            for i, part in enumerate(chunks(rerun, per2))
        ]
    outcomes = run_on_workers(cfg, run.uri, "label_bench", items, args.workers)
    for o in outcomes:
        if not o.ok:
            print(f"{o.item_id}: {o.error}", file=sys.stderr)
    audit = [r for o in outcomes if o.ok and o.item_id.startswith("a") for r in o.result]
    reruns = [o.result for o in outcomes if o.ok and o.item_id.startswith("r")]
    audited, regret = label_regret(audit)
    eps = cfg.stage2.eps_tol
    groups = np.asarray([trajectory_of(q) for q in audited])
    ci = bootstrap_ci(regret, np.mean, cfg.eval.bootstrap, cfg.seed, groups=groups)
    cost = mean_costs(audit)
    vs_contact = paired_figures(cost, "star", "contact", cfg, seed_offset=3)
    dropped = [q for q in audited if q in contacts and not _contains(stars[q], contacts[q])]
    drop_vs_contact = paired_figures(cost, "star", "contact", cfg, dropped, seed_offset=5)
    drop_vs_full = paired_figures(cost, "star", "full", cfg, dropped, seed_offset=6)
    sib, n_pairs = sibling_exact(stars)
    classes = [r["query_class"] for r in view]
    out: dict[str, Any] = {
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
        "label_minus_contact": vs_contact["mean"],
        "label_minus_contact_ci": vs_contact["ci"],
        "label_minus_contact_sd": vs_contact["sd"],
        "label_minus_contact_resolvable": vs_contact["resolvable"],
        "contact_minus_full": paired_figures(cost, "contact", "full", cfg, seed_offset=4)["mean"],
        "all_zero_fraction": float(np.mean([not any(s) for s in stars.values()])),
        "drops_contact_fraction": drops["labels"] / len(view),
        "contact_drop_rate": drops["labels"] / len(view),
        "contact_lost_in_prior": drops["in_prior"],
        "contact_lost_in_stage2": drops["in_stage2"],
        "n_contact_drops_audited": len(dropped),
        "contact_drop_minus_contact": drop_vs_contact["mean"],
        "contact_drop_minus_contact_ci": drop_vs_contact["ci"],
        "contact_drop_minus_full": drop_vs_full["mean"],
        **contact_shares(stars, contacts),
        "moved_over_unmoved": class_ratio([r["omega_star"] for r in view], classes),
        "prior_moved_over_unmoved": class_ratio(
            [s1[r["query_id"]]["omega_prior"] for r in view if r["query_id"] in s1],
            [r["query_class"] for r in view if r["query_id"] in s1],
        ),
        "sibling_exact": sib,
        "sibling_pairs": n_pairs,
        **stored_stage2(stage2),
    }
    if args.repeat:
        out.update(repeat_figures(stars, reruns))
    out["failed_items"] = sum(1 for o in outcomes if not o.ok)
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    out = finite(out)
    print(json.dumps(out) if args.json else out)
    return out


def _contains(star: Sequence[int], contact: Sequence[int]) -> bool:
    return bool(np.all(np.asarray(star) >= np.asarray(contact)))


def stored_stage2(stage2: list[dict]) -> dict[str, Any]:
    """The stored stage-2 rows' episodes and wall seconds per query (as stage 2 recorded them:
    wall time of the query's group in lockstep, not CPU time)."""
    if not stage2:
        return {"stored_n_mpc_per_label": None, "stored_wall_s_per_label": None}
    return {
        "stored_n_mpc_per_label": float(np.mean([r["n_mpc"] for r in stage2])),
        "stored_wall_s_per_label": float(np.mean([r["wall_s"] for r in stage2])),
    }


def repeat_figures(stars: Mapping[str, Sequence[int]], reruns: list[dict]) -> dict[str, Any]:
    """The rerun's agreement with the stored labels (over queries feasible both times), its
    queries the rerun found infeasible, its episodes and CPU seconds per query rerun."""
    again = {
        q: om
        for r in reruns
        for q, om, ok in zip(r["query_ids"], r["omega_star"], r["feasible"], strict=True)
        if ok
    }
    n = sum(len(r["query_ids"]) for r in reruns)
    exact, seg, both = agreement(stars, again)
    cpu = sum(r["cpu_s"] for r in reruns)
    return {
        "repeat_n": both,
        "repeat_exact": exact,
        "repeat_segment_agreement": seg,
        "repeat_infeasible": n - len(again),
        "repeat_n_mpc_per_label": sum(sum(r["n_mpc"]) for r in reruns) / n if n else None,
        "cpu_s_per_label": cpu / n if n else None,
        "cpu_s_per_feasible_label": cpu / len(again) if again else None,
        "cpu_s_source": "stage-2 rerun: process CPU seconds / queries rerun (stage 1 not in it)",
    }


def finite(value: Any) -> Any:
    """``value`` with every nan in it (dicts, lists and tuples too) as None: JSON has no nan."""
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite(v) for v in value]
    return None if isinstance(value, float) and math.isnan(value) else value


if __name__ == "__main__":
    main()
