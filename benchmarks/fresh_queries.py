"""A finished run's methods on queries of a stream: the validation stream by default.

    python -m benchmarks.fresh_queries --run runs/demo [--stream validation|test]
        [--trajectories N] [--first I] [--generator FILE] [--json]

Settings are tuned here, on the validation stream: trajectories drawn from seeds of their own
(``qgmg.queries.STREAMS``), never labelled and never evaluated by the run, so a figure read here
tells nothing about the test queries. This evaluates the run's trained models on the queries of
trajectories ``first`` .. ``first + trajectories - 1`` of the stream (indices within it; by
default all ``queries.n_val_trajectories`` of it) with the evaluation's seeds and the report's
headline statistics (paired bootstrap intervals over trajectories). ``--stream test`` draws the
test stream (the run's own test queries, re-run): for the final figures only, once. The queries
of the first trajectories (``--timed`` of them) are planned alone, for the paper's planning
times; the rest in lockstep, for their costs. Nothing is written to the run.

Each paired cost difference the JSON reports (``cost_gap``, ``generator_minus_contact``, the
hybrid's and the hard queries' the same, ``minimal_minus_full``) comes with ``<name>_sd``, the SD
over queries of the per-query difference, and ``<name>_resolvable``, the half-width of its
bootstrap 95% interval (over trajectories): the smallest mean difference these queries tell from
zero. ``--stream test --first 50 --trajectories 200`` draws 400 test queries (at two a
trajectory) beyond the 100 of a ``local`` run's own evaluation.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import require_at_least_one
from benchmarks.workers import run_on_workers
from qgmg import config
from qgmg.evaluate import (
    METHODS,
    episode_groups,
    headline,
    method_omegas,
    method_table,
    nothing_costs,
    paired,
)
from qgmg.evaluate.compare import hard_queries
from qgmg.queries import stream_size
from qgmg.store import Run

# What --set may change: how planning uses the trained models, not what they are.
PLANNING_KEYS = (
    "generator.votes",
    "generator.sample_steps",
    "plan.resample_omega",
    # MPPI's budget: how hard the planner searches with the same models.
    "plan.samples",
    "plan.horizon",
    "plan.iters_first",
    "plan.iters_after",
)


def fresh_query_rows(worker: Any, payload: dict) -> list[dict]:
    """Every method on the queries of one trajectory of the payload's stream (drawn from the
    run's seed) on ``worker`` (the run's ``Worker``): one row per (query, method), nothing
    stored. The episodes are planned alone (``alone``: planning times) or in lockstep (costs
    only); the generators sample from the payload's ``generator`` checkpoint, if it names one.
    """
    from qgmg.queries import sample_trajectory_queries

    tid = int(payload["trajectory_id"])
    sample = sample_trajectory_queries(
        worker.world(1), worker.cfg, worker.run.seed, tid, payload["stream"]
    )
    plan = [(q, m, also) for q in sample.queries for m, also in payload["groups"]]
    gen = payload.get("generator")
    specs = [worker.episode_spec(q, m, payload["omegas"].get(m), gen) for q, m, _also in plan]
    alone = bool(payload.get("alone", True))
    rows = []
    for (query, method, also), ep in zip(plan, worker.episodes(specs, alone), strict=True):
        rows += [
            {
                "query_id": query.query_id,
                "method": m,
                "omega": [int(v) for v in ep.omegas[0]],
                "final_cost": float(ep.final_cost),
                "nothing_cost": float(ep.nothing_cost),
                "planning_s": float(ep.planning_s) if alone else None,
            }
            for m in (method, *also)
        ]
    return rows


def stream_items(
    cfg: config.Config,
    run: Run,
    stream: str,
    ids: Sequence[int],
    methods: Sequence[str],
    timed: int,
    generator: str | None = None,
    tag: str = "t",
) -> list[tuple[str, dict]]:
    """``fresh_query_rows`` items: one per trajectory of ``ids`` in ``stream``, each running
    ``methods`` (those with one omega share an episode) on its queries; the first trajectories'
    episodes, holding ``timed`` queries, are planned alone. ``generator`` is a checkpoint file the
    generator methods sample from instead of the run's."""
    omegas = method_omegas(run, cfg.tree.n_segments)
    groups = episode_groups(methods, omegas)
    fixed = {m: o for m, o in omegas.items() if o is not None}
    n_alone = -(-timed // cfg.queries.queries_per_trajectory)  # trajectories planned alone
    return [
        (
            f"{tag}{tid}",
            {
                "trajectory_id": tid,
                "stream": stream,
                "groups": groups,
                "omegas": fixed,
                "alone": i < n_alone,
                "generator": generator,
            },
        )
        for i, tid in enumerate(ids)
    ]


def paired_spread(
    cost: dict[str, dict[str, float]], a: str, b: str, among: Sequence[str] | None = None
) -> tuple[float | None, int]:
    """(SD over queries of cost(a) - cost(b), queries) over the queries both have (of
    ``among``); None with fewer than two."""
    qs = set(cost.get(a, {})) & set(cost.get(b, {}))
    if among is not None:
        qs &= set(among)
    d = np.array([cost[a][q] - cost[b][q] for q in sorted(qs)])
    return (float(d.std(ddof=1)) if len(d) > 1 else None), len(d)


def half_width(ci: Sequence[float] | None) -> float | None:
    """Half the width of an interval (lo, hi): the resolvable difference; None without one."""
    if ci is None or any(not np.isfinite(v) for v in ci):
        return None
    return float(ci[1] - ci[0]) / 2


def add_resolution(
    figures: dict[str, Any], cost: dict, hard: Sequence[str] | None = None
) -> dict[str, Any]:
    """``figures`` (``headline``'s) with ``<key>_sd`` and ``<key>_resolvable`` beside each
    paired cost difference ``<key>`` it reports (``hard``: the hard queries, for its gaps)."""

    def put(part: dict, key: str, a: str, b: str, among=None) -> None:
        if f"{key}_ci" in part:
            part[f"{key}_sd"] = paired_spread(cost, a, b, among)[0]
            part[f"{key}_resolvable"] = half_width(part[f"{key}_ci"])

    for part, m in ((figures, "generator"), (figures.get("hybrid", {}), "generator+contact")):
        put(part, "cost_gap", m, "full")
        put(part, "generator_minus_contact", m, "contact")
    for m, gap in figures.get("hard", {}).items():
        if isinstance(gap, dict):
            put(gap, "cost_gap", m, "full", hard)
    if "minimal_minus_full_ci" in figures:
        figures["minimal_minus_full_sd"] = paired_spread(cost, "minimal", "full")[0]
        figures["minimal_minus_full_resolvable"] = half_width(figures["minimal_minus_full_ci"])
    return figures


def summarise(rows: list[dict], cfg: config.Config) -> dict[str, Any]:
    """The queries counted, each method's mean cost and planning time, and the report's
    headline figures (``qgmg.evaluate.headline``) over ``fresh_query_rows`` rows, each paired
    difference with its SD and resolvable difference (``add_resolution``)."""
    cost, time_ = paired(rows, "final_cost"), paired(rows, "planning_s")
    nothing = nothing_costs(rows)
    _threshold, hard = hard_queries(nothing, cfg.eval.hard_quantile)
    return {
        "n_queries": len({r["query_id"] for r in rows}),
        "methods": {
            r["method"]: {"cost_mean": r["cost_mean"], "planning_s_mean": r["planning_s_mean"]}
            for r in method_table(cost, time_)
        },
        **add_resolution(headline(cost, time_, cfg, nothing), cost, hard),
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a run folder with trained models")
    ap.add_argument(
        "--stream",
        default="validation",
        choices=("validation", "test"),
        help="the stream to draw (default: validation; test only for the final figures)",
    )
    ap.add_argument(
        "--trajectories",
        type=int,
        default=None,
        help="trajectories to draw (default: the stream's count in the run's config)",
    )
    ap.add_argument(
        "--first", type=int, default=0, help="first trajectory, an index within the stream"
    )
    ap.add_argument("--methods", default=",".join(METHODS), help="comma-separated methods")
    ap.add_argument("--workers", type=int, default=2, help="worker processes (one CPU each)")
    ap.add_argument(
        "--timed",
        type=int,
        default=None,
        help="queries planned alone for their planning times (default: the run's eval.n_alone); "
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
    ap.add_argument(
        "--generator",
        default=None,
        metavar="FILE",
        help="a generator checkpoint (e.g. from generator_fit --retrain --out) the generator "
        "methods sample from instead of the run's",
    )
    ap.add_argument("--json", action="store_true", help="print one JSON line")
    args = ap.parse_args(argv)
    if args.generator is not None:
        if not Path(args.generator).is_file():
            raise SystemExit(f"--generator {args.generator!r}: expected a checkpoint file")
        args.generator = str(Path(args.generator).resolve())
    run = Run.open(args.run)
    cfg = config.from_dict(run.config)
    bad = [s for s in args.set if s.split("=", 1)[0].strip() not in PLANNING_KEYS]
    if bad:
        raise SystemExit(f"--set {bad[0]!r}: expected KEY=VALUE with KEY one of {PLANNING_KEYS}")
    cfg = config.override(cfg, args.set)
    if args.trajectories is None:
        args.trajectories = stream_size(cfg, args.stream)
    require_at_least_one(ap, args, "trajectories")
    if args.first < 0:
        raise SystemExit(f"--first {args.first}: expected an index >= 0 within the stream")
    first = args.first
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = sorted(set(methods) - set(METHODS))
    if unknown or "full" not in methods:
        others = ", ".join(m for m in METHODS if m != "full")
        raise SystemExit(
            f"--methods {args.methods!r}: expected full plus any of {others}"
            f"{f' (unknown: {unknown})' if unknown else ''}"
        )
    t0 = time.perf_counter()
    ids = range(first, first + args.trajectories)
    timed = cfg.eval.n_alone if args.timed is None else args.timed
    items = stream_items(cfg, run, args.stream, ids, methods, timed, args.generator)
    outcomes = run_on_workers(cfg, run.uri, "fresh_queries", items, args.workers)
    failed = [o for o in outcomes if not o.ok]
    for o in failed:
        print(f"{o.item_id}: {o.error}", file=sys.stderr)
    rows = [r for o in outcomes if o.ok for r in o.result]
    figures = summarise(rows, cfg)
    out = {
        "bench": "fresh_queries",
        "run": str(args.run),
        "stream": args.stream,
        "trajectories": [first, first + args.trajectories],
        "n_queries": figures.pop("n_queries"),
        "failed_trajectories": len(failed),
        "set": list(args.set),
        "generator": args.generator,
        **figures,
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{out['n_queries']} queries of {args.stream} trajectories {first}..{ids[-1]}:")
        for m, v in out["methods"].items():
            print(f"  {m:9s} cost {v['cost_mean']:.4f} m   planning {v['planning_s_mean']:.2f} s")
        for name, part in (("generator", out), ("generator+contact", out.get("hybrid", {}))):
            for key in ("speedup", "cost_gap", "generator_minus_contact"):
                if key in part:
                    ci = part.get(f"{key}_ci")
                    interval = f" (95% CI {ci[0]:.4g}, {ci[1]:.4g})" if ci else ""
                    if part.get(f"{key}_resolvable") is not None:
                        interval += f" resolves {part[f'{key}_resolvable']:.4g}"
                    print(f"  {name} {key} {part[key]:.4g}{interval}")
        if "minimal_over_full_cost" in out:
            print(f"  minimal_over_full_cost {out['minimal_over_full_cost']:.4g}")
    return out


if __name__ == "__main__":
    main()
