"""A finished run's methods on fresh queries: trajectories the run never drew, sampled as its own.

    python -m benchmarks.fresh_queries --run runs/demo [--trajectories 20] [--first N] [--json]

The run's test split is one draw of a few dozen queries; its headline moves with which pushes
landed in it. This evaluates the run's trained models on queries of trajectories ``first`` ..
``first + trajectories - 1`` (by default right after the run's own ``queries.n_trajectories``, so
never in its train or test split), with the evaluation's seeds and the report's headline
statistics (paired bootstrap intervals). The queries of the first trajectories (``--timed`` of
them) are planned alone, for the paper's planning times; the rest in lockstep, for their costs.
Nothing is written to the run.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from benchmarks import require_at_least_one
from benchmarks.workers import run_on_workers
from qgmg import config as C
from qgmg.evaluate import headline, method_table, paired
from qgmg.pipeline import METHODS as ALL_METHODS
from qgmg.pipeline import episode_groups, fixed_omegas
from qgmg.store import Run

METHODS = ("full", "minimal", "mode", "generator", "contact")
# What --set may change: how planning uses the trained models, not what they are.
PLANNING_KEYS = (
    "generator.votes",
    "generator.keep_contact",
    "generator.sample_steps",
    "plan.resample_omega",
    # MPPI's budget: how hard the planner searches with the same models.
    "plan.samples",
    "plan.horizon",
    "plan.iters_first",
    "plan.iters_after",
)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a run folder with trained models")
    ap.add_argument("--trajectories", type=int, default=20, help="fresh trajectories to draw")
    ap.add_argument("--first", type=int, default=None, help="first trajectory id (default: N)")
    ap.add_argument("--methods", default=",".join(METHODS), help="comma-separated methods")
    ap.add_argument("--workers", type=int, default=2, help="worker processes (one CPU each)")
    ap.add_argument(
        "--timed",
        type=int,
        default=None,
        help="queries planned alone for their planning times (default: the run's eval.n_timed); "
        "the first trajectories' queries, the rest in lockstep",
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=f"plan with another value of one of {', '.join(PLANNING_KEYS)} (repeatable): the "
        "run's models, used another way",
    )
    ap.add_argument("--json", action="store_true", help="print one JSON line")
    args = ap.parse_args(argv)
    require_at_least_one(ap, args, "trajectories")

    run = Run.open(args.run)
    cfg = C.from_dict(run.config)
    bad = [s for s in args.set if s.split("=", 1)[0].strip() not in PLANNING_KEYS]
    if bad:
        raise SystemExit(f"--set {bad[0]!r}: expected KEY=VALUE with KEY one of {PLANNING_KEYS}")
    cfg = C.override(cfg, args.set)
    n_own = cfg.queries.n_trajectories
    first = n_own if args.first is None else args.first
    if first < n_own:
        raise SystemExit(
            f"--first {first}: trajectories 0..{n_own - 1} are the run's own queries; "
            f"expected --first >= {n_own}"
        )
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = sorted(set(methods) - set(ALL_METHODS))
    if unknown or "full" not in methods:
        others = ", ".join(m for m in ALL_METHODS if m != "full")
        raise SystemExit(
            f"--methods {args.methods!r}: expected full plus any of {others}"
            f"{f' (unknown: {unknown})' if unknown else ''}"
        )
    omegas = fixed_omegas(run, cfg.tree.n_segments)
    groups = episode_groups(methods, omegas)  # methods with one omega share an episode

    t0 = time.perf_counter()
    ids = range(first, first + args.trajectories)
    timed = cfg.eval.n_timed if args.timed is None else args.timed
    n_alone = -(-timed // cfg.queries.queries_per_trajectory)  # trajectories planned alone
    items = [
        (
            f"t{tid}",
            {"trajectory_id": tid, "groups": groups, "omegas": omegas, "alone": i < n_alone},
        )
        for i, tid in enumerate(ids)
    ]
    outcomes = run_on_workers(cfg, run.uri, "fresh_queries", items, args.workers)
    failed = [o for o in outcomes if not o.ok]
    for o in failed:
        print(f"{o.item_id}: {o.error}", file=sys.stderr)
    rows = [r for o in outcomes if o.ok for r in o.result]
    cost, time_ = paired(rows, "final_cost"), paired(rows, "planning_s")
    head = headline(cost, time_, cfg)
    out = {
        "bench": "fresh_queries",
        "run": str(args.run),
        "trajectories": [first, first + args.trajectories],
        "n_queries": len({r["query_id"] for r in rows}),
        "failed_trajectories": len(failed),
        "set": list(args.set),
        "methods": {
            r["method"]: {"cost_mean": r["cost_mean"], "planning_s_mean": r["planning_s_mean"]}
            for r in method_table(cost, time_)
        },
        **head,
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{out['n_queries']} fresh queries from trajectories {first}..{ids[-1]}:")
        for m, v in out["methods"].items():
            print(f"  {m:9s} cost {v['cost_mean']:.4f} m   planning {v['planning_s_mean']:.2f} s")
        for key in ("speedup", "cost_gap", "minimal_over_full_cost"):
            if key in out:
                ci = out.get(f"{key}_ci")
                interval = f" (95% CI {ci[0]:.4g}, {ci[1]:.4g})" if ci else ""
                print(f"  {key} {out[key]:.4g}{interval}")
    return out


if __name__ == "__main__":
    main()
