"""Headroom: how much would each query's own label gain over ``full`` and ``contact``?

    python -m benchmarks.headroom --run runs/demo [--variant base|long] [--set KEY=VALUE]
        [--first I] [--trajectories N] [--seeds 1] [--timed 20] [--group G] [--json]

On the queries of validation trajectories ``first`` .. ``first + trajectories - 1`` (default:
all ``queries.n_val_trajectories`` of the stream, 100 queries in a ``local`` run; never labelled
or evaluated by the run) it runs stage 1 and stage 2 with the run's config (its stage 2 rule,
``stage2.rule`` where the config has it) and its dynamics model, then plans each feasible query
with its own label omega* (the "oracle": the best a generator could hope to predict), with 1^K
(``full``) and with ``contact``'s omega, on ``--seeds`` fresh MPPI seeds shared by the three.
It prints ``oracle_minus_contact`` and ``oracle_minus_full`` (cost differences, mean over the
feasible queries, paired bootstrap 95% interval over trajectories, SD over queries and
``_resolvable``, the interval's half-width), ``contact_minus_full``, the oracle's and contact's
planning-time speedup over full (from the first seed's episodes of the ``--timed`` queries'
trajectories, planned alone as the evaluation does; the rest in lockstep, costs only) and what a
label costs: ``cpu_s_per_label`` (stage 1 + stage 2 process CPU seconds, one thread per worker,
per query labelled), the same per feasible label, and stage 2's episodes per query.

``--variant long`` plans pushes that travel further, nearer the paper's 80-step pushes cut at
24-72: 48-step trajectories cut at 16-40, start gaps up to 5 cm, the paper's push depths and
40-step episodes (``VARIANTS``); ``--set`` changes any other key on top. The run's dynamics
model is reused, so keys that would change the tree or the model (``FIXED``) are refused.
Nothing is written to the run.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import numpy as np

from benchmarks import require_at_least_one
from benchmarks.labels import contact_shares, finite, paired_figures
from benchmarks.workers import run_on_workers
from qgmg import config
from qgmg.evaluate import bootstrap_ci, trajectories
from qgmg.optimize.stage2 import item_size
from qgmg.queries import stream_size
from qgmg.store import Run

VARIANTS: dict[str, tuple[str, ...]] = {
    "base": (),
    "long": (
        "queries.trajectory_steps=48",
        "queries.t_window_min=16",
        "queries.t_window_max=40",
        "push.queries.gap_max=0.05",
        "push.queries.depth_max=0.3",  # the paper's: a longer push goes deeper, not slower
        "plan.episode_steps=40",  # room to reach the latest cut-off's goal
    ),
}
# Sections the run's dynamics model was trained for: changing them would plan another tree.
FIXED = ("tree", "graph", "model", "sim")
METHODS = ("oracle", "full", "contact")


def headroom_rows(worker: Any, payload: dict) -> dict:
    """Stage 1 and stage 2 for the queries of ``payload``'s validation trajectories, then each
    query's omega* (feasible ones), 1^K and contact on ``seeds`` fresh MPPI seeds: the labels,
    one row per episode, the stage CPU seconds. With ``alone``, the first seed's episodes are
    planned alone (planning times), the rest in lockstep. Nothing stored."""
    from qgmg import seeds
    from qgmg.planning.episode import EpisodeSpec
    from qgmg.queries import contact_omega, sample_queries

    ids, stream, r = payload["trajectory_ids"], payload["stream"], int(payload["seeds"])
    cfg = worker.cfg
    sample = sample_queries(worker.world(len(ids)), cfg, worker.run.seed, ids, stream)
    queries = sample.queries
    c0 = time.process_time()
    priors = [worker.prior(q).omega_prior for q in queries]
    c1 = time.process_time()
    labels = worker.label(queries, priors) if queries else []
    c2 = time.process_time()
    full = np.ones(worker.tree.n_segments, np.int8)
    plan: list[tuple[str, str, int, Any]] = []
    out_labels = []
    for q, prior, lab in zip(queries, priors, labels, strict=True):
        contact = contact_omega(worker.tree, cfg, q.s1.pos[0], q.s1.ee_pos[0])
        star = np.asarray(lab.result.omega_star, np.int8)
        out_labels.append(
            {
                "query_id": q.query_id,
                "feasible": bool(lab.feasible),
                "omega_star": [int(v) for v in star],
                "omega_prior": [int(v) for v in prior],
                "contact": [int(v) for v in contact],
                "n_mpc": int(lab.result.n_mpc),
            }
        )
        omegas = {"full": full, "contact": contact}
        if lab.feasible:  # an infeasible query has no label to plan with
            omegas["oracle"] = star
        for name, omega in omegas.items():
            for i in range(r):
                # One seed for the three omegas of a query, none that stage 2 used.
                seed = seeds.derive(worker.run.seed, "headroom-mpc", q.query_id, i)
                plan.append((q.query_id, name, i, EpisodeSpec(q.s1, q.sg, omega, seed)))
    alone = bool(payload.get("alone")) and bool(plan)
    solo = {j for j, p in enumerate(plan) if alone and p[2] == 0}
    first = sorted(solo)
    rest = [j for j in range(len(plan)) if j not in solo]
    eps: dict[int, Any] = {}
    for part, by_itself in ((first, True), (rest, False)):
        if part:
            done = worker.episodes([plan[j][3] for j in part], by_itself)
            eps.update(zip(part, done, strict=True))
    rows = [
        {
            "query_id": qid,
            "method": name,
            "seed": i,
            "final_cost": float(eps[j].final_cost),
            "planning_s": float(eps[j].planning_s) if j in solo else None,
        }
        for j, (qid, name, i, _sp) in enumerate(plan)
    ]
    return {
        "labels": out_labels,
        "episodes": rows,
        "stage1_cpu_s": c1 - c0,
        "stage2_cpu_s": c2 - c1,
        "dropped": sample.n_unstable + sample.n_no_start,
        "still": sample.n_still,
    }


def per_query(rows: list[dict], column: str) -> dict[str, dict[str, float]]:
    """``{method: {query: mean of column over its seeds}}``, rows without a value left out."""
    acc: dict[str, dict[str, list[float]]] = {}
    for r in rows:
        if r.get(column) is not None:
            acc.setdefault(r["method"], {}).setdefault(r["query_id"], []).append(r[column])
    return {m: {q: float(np.mean(v)) for q, v in d.items()} for m, d in acc.items()}


def speedup(time_: dict[str, dict[str, float]], method: str, cfg: config.Config) -> dict:
    """Mean planning time of full over ``method``'s on the queries both planned alone, with
    its bootstrap 95% interval over trajectories; Nones without any."""
    qs = sorted(set(time_.get("full", {})) & set(time_.get(method, {})))
    if not qs:
        return {"speedup": None, "speedup_ci": None, "n_alone": 0}
    v = np.array([[time_["full"][q], time_[method][q]] for q in qs])
    ci = bootstrap_ci(
        v,
        lambda x: x[:, 0].mean() / x[:, 1].mean(),
        cfg.eval.bootstrap,
        cfg.seed + 7,
        groups=trajectories(qs),
    )
    return {
        "speedup": float(v[:, 0].mean() / v[:, 1].mean()),
        "speedup_ci": list(ci),
        "n_alone": len(qs),
    }


def method_means(cost: dict, time_: dict, method: str, among: list[str]) -> dict[str, Any]:
    """``method``'s mean cost and planning time (where planned alone) over the queries of
    ``among`` it ran; Nones where it ran none."""

    def mean(d: dict[str, float]) -> float | None:
        v = [d[q] for q in among if q in d]
        return float(np.mean(v)) if v else None

    return {"cost_mean": mean(cost.get(method, {})), "planning_s_mean": mean(time_.get(method, {}))}


def label_cost(results: list[dict]) -> dict[str, Any]:
    """What the labels cost: stage CPU seconds per query labelled and per feasible label, and
    stage 2's episodes per query."""
    labels = [lab for r in results for lab in r["labels"]]
    n, ok = len(labels), sum(lab["feasible"] for lab in labels)
    cpu1 = sum(r["stage1_cpu_s"] for r in results)
    cpu2 = sum(r["stage2_cpu_s"] for r in results)
    return {
        "n_queries": n,
        "n_labels": ok,
        "stage1_cpu_s": round(cpu1, 1),
        "stage2_cpu_s": round(cpu2, 1),
        "cpu_s_per_label": (cpu1 + cpu2) / n if n else None,
        "cpu_s_per_feasible_label": (cpu1 + cpu2) / ok if ok else None,
        "stage2_cpu_s_per_label": cpu2 / n if n else None,
        "n_mpc_per_label": float(np.mean([lab["n_mpc"] for lab in labels])) if n else None,
    }


def summarise(results: list[dict], cfg: config.Config) -> dict[str, Any]:
    """The headroom figures (see the module's docstring) of ``headroom_rows`` results."""
    rows = [e for r in results for e in r["episodes"]]
    cost, time_ = per_query(rows, "final_cost"), per_query(rows, "planning_s")
    out: dict[str, Any] = label_cost(results)
    feasible = {lab["query_id"]: lab for r in results for lab in r["labels"] if lab["feasible"]}
    out |= contact_shares(
        {q: lab["omega_star"] for q, lab in feasible.items()},
        {q: lab["contact"] for q, lab in feasible.items()},
    )
    oracle = sorted(feasible)  # the three compared on the same (feasible) queries
    out["methods"] = {m: method_means(cost, time_, m, oracle) for m in METHODS}
    for key, (a, b, offset) in {
        "oracle_minus_contact": ("oracle", "contact", 1),
        "oracle_minus_full": ("oracle", "full", 2),
        "contact_minus_full": ("contact", "full", 3),
    }.items():
        fig = paired_figures(cost, a, b, cfg, oracle, seed_offset=offset)
        out[key], out[f"{key}_ci"] = fig["mean"], fig["ci"]
        out[f"{key}_sd"], out[f"{key}_resolvable"] = fig["sd"], fig["resolvable"]
    for m in ("oracle", "contact"):
        sp = speedup(
            {k: {q: v for q, v in d.items() if q in feasible} for k, d in time_.items()}, m, cfg
        )
        out[f"{m}_speedup"], out[f"{m}_speedup_ci"] = sp["speedup"], sp["speedup_ci"]
        out[f"{m}_n_alone"] = sp["n_alone"]
    out["dropped_trajectories"] = sum(r["dropped"] for r in results)
    out["still_queries"] = sum(r["still"] for r in results)
    return out


def variant_config(base: config.Config, variant: str, sets: list[str]) -> config.Config:
    """The run's config with the variant's overrides and then ``sets``; a SystemExit where one
    would change what the run's dynamics model was trained for (``FIXED``)."""
    bad = [s for s in sets if s.split("=", 1)[0].strip().split(".", 1)[0] in FIXED]
    if bad:
        raise SystemExit(
            f"--set {bad[0]!r}: the run's dynamics model is reused, so no {'/'.join(FIXED)} key"
        )
    return config.override(base, [*VARIANTS[variant], *sets])


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a run folder with a trained dynamics model")
    ap.add_argument("--variant", default="base", choices=tuple(VARIANTS), help="query pushes")
    ap.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="any other key (repeatable)"
    )
    ap.add_argument("--first", type=int, default=0, help="first validation trajectory (index)")
    ap.add_argument(
        "--trajectories", type=int, default=None, help="trajectories (default: the stream's)"
    )
    ap.add_argument("--seeds", type=int, default=1, help="fresh MPPI seeds per omega")
    ap.add_argument(
        "--timed", type=int, default=20, help="queries whose first-seed episodes run alone"
    )
    ap.add_argument(
        "--group",
        type=int,
        default=None,
        help="trajectories per item (default: a stage-2 work item's worth, as the pipeline's)",
    )
    ap.add_argument("--workers", type=int, default=2, help="worker processes (one CPU each)")
    ap.add_argument("--json", action="store_true", help="print one JSON line")
    args = ap.parse_args(argv)
    run = Run.open(args.run)
    cfg = variant_config(config.from_dict(run.config), args.variant, args.set)
    if args.trajectories is None:
        args.trajectories = stream_size(cfg, "validation")
    if args.group is None:  # stage 2 keeps its rounds full from an item's queries
        per = item_size(cfg.stage2, cfg.ray.lockstep_episodes, cfg.ray.stage2_item_batches)
        args.group = max(1, per // cfg.queries.queries_per_trajectory)
    require_at_least_one(ap, args, "trajectories", "seeds", "group", "workers")
    if args.first < 0:
        raise SystemExit(f"--first {args.first}: expected an index >= 0 within the stream")
    t0 = time.perf_counter()
    ids = list(range(args.first, args.first + args.trajectories))
    n_alone = -(-args.timed // cfg.queries.queries_per_trajectory)  # trajectories planned alone
    items = [
        (
            f"h{tids[0]}",
            {
                "trajectory_ids": tids,
                "stream": "validation",
                "seeds": args.seeds,
                "alone": alone,
            },
        )
        for part, alone in ((ids[:n_alone], True), (ids[n_alone:], False))
        for tids in (part[i : i + args.group] for i in range(0, len(part), args.group))
    ]
    outcomes = run_on_workers(cfg, run.uri, "headroom", items, args.workers)
    for o in outcomes:
        if not o.ok:
            print(f"{o.item_id}: {o.error}", file=sys.stderr)
    results = [o.result for o in outcomes if o.ok]
    out = {
        "bench": "headroom",
        "run": str(args.run),
        "variant": args.variant,
        "set": [*VARIANTS[args.variant], *args.set],
        "stage2_rule": getattr(cfg.stage2, "rule", None),
        "trajectories": [args.first, args.first + args.trajectories],
        "seeds": args.seeds,
        **summarise(results, cfg),
        "failed_items": sum(1 for o in outcomes if not o.ok),
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    out = finite(out)
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k}: {v}")
    return out


if __name__ == "__main__":
    main()
