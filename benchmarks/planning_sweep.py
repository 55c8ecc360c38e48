"""Closed-loop cost against rollouts per episode: white MPPI against the iCEM-style sampler.

    python -m benchmarks.planning --sweep --run runs/demo --json [--trajectories 12]

On the validation stream's queries of a finished run (never its test queries), every grid point
``samples x iters_first x iters_after`` runs one closed-loop episode per query at full resolution
with each sampler and each dynamics (``oracle``: the Taichi world itself; ``gnn``: the run's
trained model), all on the same queries with the same MPPI seeds. Prints a line per point, one
``planning_sweep`` line per dynamics: white's rollouts at the preset's own settings over the
fewest rollouts at which the new sampler's mean cost is no higher
(``rollouts_ratio_at_equal_cost``), and with ``--plot`` a picture of the curves.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from typing import Any

import numpy as np

from qgmg import config

_STATE: dict[str, Any] = {}


def parse_grid(text: str) -> list[tuple[int, int, int]]:
    """'32x4x2,16x2x1' -> [(32, 4, 2), (16, 2, 1)]: samples x iters_first x iters_after."""
    out = []
    for part in text.split(","):
        try:
            s, f, a = (int(v) for v in part.strip().split("x"))
        except ValueError:
            raise SystemExit(
                f"--grid: {part!r} is not SAMPLESxITERS_FIRSTxITERS_AFTER (e.g. 16x2x1)"
            ) from None
        if min(s, f, a) < 1:
            raise SystemExit(f"--grid: {part!r} needs every number >= 1")
        out.append((s, f, a))
    return out


def rollouts_per_episode(plan: config.PlanConfig) -> int:
    """Sampled action sequences one episode evaluates: samples x all its MPPI iterations."""
    replans = -(-plan.episode_steps // plan.replan_every)
    return plan.samples * (plan.iters_first + (replans - 1) * plan.iters_after)


def sampler_plan(
    plan: config.PlanConfig, point: tuple[int, int, int], sampler: dict[str, float]
) -> config.PlanConfig:
    """``plan`` at one grid point with one sampler (its elites a fraction of the samples)."""
    s, f, a = point
    elites = min(s - 1, round(sampler["elite_frac"] * s)) if sampler["elite_frac"] > 0 else 0
    return dataclasses.replace(
        plan,
        samples=s,
        iters_first=f,
        iters_after=a,
        noise_beta=sampler["beta"],
        elites=int(elites),
        noise_decay=sampler["decay"],
    )


def _init(cfg_dict: dict, run_uri: str, trajectories: int) -> None:
    import torch

    from qgmg.queries import sample_trajectory_queries
    from qgmg.workers import Worker

    torch.set_num_threads(1)
    w = Worker(cfg_dict, run_uri, threads=1)
    queries = []
    for tid in range(trajectories):
        queries += sample_trajectory_queries(
            w.world(1), w.cfg, w.run.seed, tid, "validation"
        ).queries
    _STATE.update(worker=w, queries=queries)


def _point(job: tuple[str, str, dict, tuple[int, int, int]]) -> dict:
    """Every query's closed-loop cost at one (dynamics, sampler, grid point)."""
    from qgmg import seeds
    from qgmg.planning.episode import EpisodeSpec
    from qgmg.planning.oracle import OracleDynamics

    kind, name, sampler, point = job
    w, queries = _STATE["worker"], _STATE["queries"]
    plan = sampler_plan(w.cfg.plan, point, sampler)
    full = np.ones(w.tree.n_segments, np.int8)
    dyn = (
        OracleDynamics(w.tree, w.cfg.sim, w.resolution, plan.samples)
        if kind == "oracle"
        else w.dynamics()
    )
    specs = [
        EpisodeSpec(q.s1, q.sg, full, seeds.derive(w.run.seed, "sweep-mpc", q.query_id))
        for q in queries
    ]
    t0 = time.perf_counter()
    eps = w.lockstep(specs, dyn, plan)
    return {
        "dynamics": kind,
        "sampler": name,
        "point": list(point),
        "rollouts": rollouts_per_episode(plan),
        "elites": plan.elites,
        "costs": [e.final_cost for e in eps],
        "nothing": [e.nothing_cost for e in eps],
        "query_ids": [q.query_id for q in queries],
        "wall_s": time.perf_counter() - t0,
    }


def equal_cost_ratio(white_default: dict, new_points: list[dict]) -> tuple[float | None, dict]:
    """White's default rollouts over the fewest new-sampler rollouts whose mean cost is at most
    white's at its default (None when no point reaches it), and that point."""
    target = float(np.mean(white_default["costs"]))
    ok = [p for p in new_points if float(np.mean(p["costs"])) <= target]
    if not ok:
        return None, {}
    best = min(ok, key=lambda p: (p["rollouts"], float(np.mean(p["costs"]))))
    return white_default["rollouts"] / best["rollouts"], best


def plot(points: list[dict], path: str, default: tuple[int, int, int] | None = None) -> None:
    """Mean final cost against rollouts per episode, per (dynamics, sampler); a dashed line at
    white MPPI's cost at ``default`` (its own samples x iterations)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = sorted({p["dynamics"] for p in points})
    fig, axes = plt.subplots(1, len(kinds), figsize=(5.5 * len(kinds), 4), squeeze=False)
    for ax, kind in zip(axes[0], kinds, strict=True):
        for name in sorted({p["sampler"] for p in points}):
            pts = sorted(
                (p for p in points if p["dynamics"] == kind and p["sampler"] == name),
                key=lambda p: p["rollouts"],
            )
            x = [p["rollouts"] for p in pts]
            y = [1000 * float(np.mean(p["costs"])) for p in pts]
            # Points, not a curve: grid points of equal rollouts differ in how they spend them.
            ax.plot(x, y, "o", label=name, alpha=0.85)
            for p, xi, yi in zip(pts, x, y, strict=True):
                ax.annotate("x".join(map(str, p["point"])), (xi, yi), fontsize=7)
            if name == "white" and default is not None:
                ref = next(p for p in pts if tuple(p["point"]) == default)
                ax.axhline(1000 * float(np.mean(ref["costs"])), ls="--", lw=0.8, color="grey")
        ax.set_xscale("log")
        ax.set_xlabel("rollouts per episode")
        ax.set_ylabel("mean final task cost (mm)")
        ax.set_title(f"{kind} dynamics, validation queries")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def sweep(args) -> int:
    """The ``--sweep`` mode of ``benchmarks.planning``."""
    from qgmg.evaluate import bootstrap_ci, trajectories
    from qgmg.store import Run

    run = Run.open(args.run)
    cfg = config.from_dict(run.config)
    grid = parse_grid(args.grid)
    default = (cfg.plan.samples, cfg.plan.iters_first, cfg.plan.iters_after)
    if default not in grid:
        grid.insert(0, default)
    samplers = {
        "white": {"beta": 0.0, "elite_frac": 0.0, "decay": 1.0},
        "icem": {"beta": args.beta, "elite_frac": args.elite_frac, "decay": args.decay},
    }
    kinds = [k.strip() for k in args.dynamics.split(",")]
    for k in kinds:
        if k not in ("gnn", "oracle"):
            raise SystemExit(f"--dynamics: {k!r} is not one of gnn, oracle")
    jobs = [(k, n, s, p) for k in kinds for n, s in samplers.items() for p in grid]

    def emit(row: dict) -> None:
        print(json.dumps(row) if args.json else "  ".join(f"{k}={v}" for k, v in row.items()))
        sys.stdout.flush()

    ctx = get_context("spawn")
    init = (config.to_dict(cfg), run.uri, args.trajectories)
    points = []
    with ProcessPoolExecutor(args.workers, mp_context=ctx, initializer=_init, initargs=init) as ex:
        for i, res in enumerate(ex.map(_point, jobs)):
            points.append(res)
            print(f"[sweep] {i + 1}/{len(jobs)} points", file=sys.stderr, flush=True)
            emit(
                {
                    "bench": "planning_sweep_point",
                    "dynamics": res["dynamics"],
                    "sampler": res["sampler"],
                    "samples_iters": "x".join(map(str, res["point"])),
                    "elites": res["elites"],
                    "rollouts_per_episode": res["rollouts"],
                    "mean_cost_mm": round(1000 * float(np.mean(res["costs"])), 2),
                    "mean_nothing_mm": round(1000 * float(np.mean(res["nothing"])), 2),
                    "queries": len(res["costs"]),
                    "wall_s": round(res["wall_s"], 1),
                }
            )
    for kind in kinds:
        white = next(
            p
            for p in points
            if p["dynamics"] == kind and p["sampler"] == "white" and tuple(p["point"]) == default
        )
        new = [p for p in points if p["dynamics"] == kind and p["sampler"] == "icem"]
        ratio, best = equal_cost_ratio(white, new)
        row: dict[str, Any] = {
            "bench": "planning_sweep",
            "dynamics": kind,
            "white_default": "x".join(map(str, default)),
            "white_default_rollouts": white["rollouts"],
            "white_default_cost_mm": round(1000 * float(np.mean(white["costs"])), 2),
            "rollouts_ratio_at_equal_cost": round(ratio, 2) if ratio else None,
            "sampler": samplers["icem"],
        }
        if best:
            diff = np.asarray(best["costs"]) - np.asarray(white["costs"])
            groups = trajectories(best["query_ids"])
            ci = bootstrap_ci(diff, np.mean, cfg.eval.bootstrap, cfg.seed, groups=groups)
            row |= {
                "new_at_equal_cost": "x".join(map(str, best["point"])),
                "new_rollouts": best["rollouts"],
                "new_cost_mm": round(1000 * float(np.mean(best["costs"])), 2),
                "paired_diff_mm": round(1000 * float(diff.mean()), 2),
                "paired_diff_ci_mm": [round(1000 * v, 2) for v in ci],
            }
        emit(row)
    if args.plot:
        plot(points, args.plot, default)
        print(f"[sweep] curves drawn in {args.plot}", file=sys.stderr)
    return 0
