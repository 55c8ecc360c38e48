"""Stage-2 throughput on Ray with 1 and 2 worker actors (local preset), and Ray's overhead.

    python -m benchmarks.scaling --json [--queries 32] [--group 16] [--simulate 64]

Sets up a scratch run (queries from the world, an untrained dynamics model of the preset's size:
timing does not depend on the weights), warms each pool up (actor start, ``ti.init``, kernel
compilation are start-up costs, not per-task overhead), then times stage 2 over the same queries,
``--group`` of them side by side per task (the pipeline's groups hold
``ray.lockstep_episodes // stage2.repeats`` queries: 16 in ``local``).
overhead_pct = share of the workers' wall time spent outside episodes (simulation and model work):
loading queries, writing rows, Ray dispatch and idle time. Groups are sized as the pipeline sizes
them (``orchestrate.lockstep_groups``: at most ``--group``, smaller as the work runs out).

``--simulate W`` then schedules a run of ``--labels`` labels on W workers from the measured
times: per-query times drawn from this run's, grouped the same way, each item given to the first
free worker, plus the measured per-item overhead; its line says how busy the workers were.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

import numpy as np

from benchmarks import require_at_least_one


def _setup(out: str, n_queries: int, preset: str):
    import torch

    from qgmg import config, pipeline
    from qgmg.models.checkpoint import DYNAMICS_CKPT
    from qgmg.models.dynamics import DynamicsModel, save_dynamics
    from qgmg.queries import query_ids

    # Enough pushes for the queries asked: a trajectory gives queries_per_trajectory at most,
    # fewer when a cut-off is still; a quarter more covers that.
    per = config.preset(preset).queries.queries_per_trajectory
    trajectories = max(2, int(np.ceil(1.25 * n_queries / per)) + 1)
    # An untrained model plans no better than standing still: with the feasibility filter every
    # query would stop after its prior, one episode each, and the tasks would be all overhead.
    cfg = config.preset(
        preset,
        {
            "queries.n_train_trajectories": trajectories,
            "stage2.max_iterations": 3,
            "stage2.require_progress": False,
        },
    )
    run = pipeline.open_run(cfg, out)
    ctx = pipeline.Context(cfg=cfg, run=run, log=lambda m: None)
    pipeline.run_stages(ctx, ["queries"])
    torch.manual_seed(0)
    model = DynamicsModel(cfg.model, cfg.graph, cfg.tree.n_segments, cfg.sim.velocity_history)
    save_dynamics(run.path(DYNAMICS_CKPT), model, cfg)
    ids = query_ids(run, "train")[:n_queries]
    return cfg, run, ids


def _time_stage2(cfg, run, ids, workers: int, group: int) -> tuple[dict, list[float]]:
    import ray

    from qgmg import config, orchestrate
    from qgmg.orchestrate import lockstep_groups
    from qgmg.workers import Worker

    pool = orchestrate.make_pool(
        orchestrate.PoolSpec(
            Worker, args=(config.to_dict(cfg), run.uri, 1, "cpu"), n_workers=workers
        )
    )
    k = cfg.tree.n_segments
    warm = [
        (f"warm{i}", {"queries": [{"query_id": ids[i % len(ids)], "omega_prior": [0] * k}]})
        for i in range(workers)
    ]
    orchestrate.fan_out(pool, "stage2", warm)  # start-up: ti.init, model load, kernel compilation
    groups = lockstep_groups(ids, group, workers)
    items = [
        (g[0], {"queries": [{"query_id": q, "omega_prior": [1] * k} for q in g]}) for g in groups
    ]
    t0 = time.perf_counter()
    outs = orchestrate.fan_out(pool, "stage2", items, max_in_flight=2 * workers)
    wall = time.perf_counter() - t0
    for a in pool:
        ray.kill(a)
    bad = [o for o in outs if not o.ok]
    if bad:
        raise RuntimeError(f"stage 2 failed: {bad[0].error}")
    work = sum(o.result["work_s"] for o in outs)
    # Per-query times: each group's work shared by its queries' episodes.
    n_mpc = dict(
        zip(
            *(run.read_table("stage2", columns=["query_id", "n_mpc"]).to_pydict().values()),
            strict=True,
        )
    )
    per_query = []
    for o, g in zip(outs, groups, strict=True):
        eps = [max(1, n_mpc.get(q, 1)) for q in g]
        per_query += [o.result["work_s"] * e / sum(eps) for e in eps]
    return {
        "bench": "scaling",
        "preset": cfg.preset,
        "workers": workers,
        "queries": len(ids),
        "group": group,
        "wall_s": round(wall, 2),
        "queries_per_min": round(60 * len(ids) / wall, 2),
        "overhead_pct": round(100 * (1 - work / (workers * wall)), 2),
        "mpc_episodes": int(sum(o.result["n_mpc"] for o in outs)),
        "items": len(items),
        "item_overhead_s": round(max(0.0, workers * wall - work) / len(items), 4),
    }, per_query


def simulate(
    per_query_s: list[float],
    item_overhead_s: float,
    labels: int,
    feasible: float,
    workers: int,
    group: int,
    seed: int = 0,
) -> dict:
    """A schedule of a ``labels``-label run on ``workers`` workers from measured times: the
    queries it needs (``labels / feasible``) draw their times from ``per_query_s``, are grouped as
    the pipeline groups them and go in order to whichever worker is free first."""
    import heapq

    from qgmg.orchestrate import lockstep_groups

    rng = np.random.default_rng(seed)
    n = int(np.ceil(labels / feasible))
    times = rng.choice(np.asarray(per_query_s), size=n)
    groups = lockstep_groups(list(range(n)), group, workers)
    free = [0.0] * workers
    heapq.heapify(free)
    work = 0.0
    for g in groups:
        t = float(times[g].sum()) + item_overhead_s
        work += float(times[g].sum())
        heapq.heappush(free, heapq.heappop(free) + t)
    makespan = max(free)
    return {
        "bench": "scaling_sim",
        "workers": workers,
        "labels": labels,
        "queries": n,
        "items": len(groups),
        "makespan_h": round(makespan / 3600, 3),
        "busy_fraction": round(work / (workers * makespan), 4),
    }


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="one JSON object per line")
    # 32 queries: with 4, two tasks of two queries timed a tail, not a stage.
    ap.add_argument("--queries", type=int, default=32)
    ap.add_argument("--group", type=int, default=16, help="queries side by side per task, most")
    ap.add_argument("--preset", default="local")
    ap.add_argument("--simulate", type=int, default=0, help="then schedule a run on W workers")
    ap.add_argument("--labels", type=int, default=6000, help="labels of the simulated run")
    ap.add_argument(
        "--feasible", type=float, default=0.8, help="label fraction of queries (local demo: 0.81)"
    )
    args = ap.parse_args(argv)
    require_at_least_one(ap, args, "queries", "group")
    if not 0 < args.feasible <= 1:
        ap.error(f"--feasible must be in (0, 1], got {args.feasible}")
    from qgmg import orchestrate

    orchestrate.init_ray("local", num_cpus=2, object_store_gib=0.5)
    with tempfile.TemporaryDirectory() as tmp:
        cfg, run, ids = _setup(tmp + "/run", args.queries, args.preset)
        (one, per_query), (two, _) = (_time_stage2(cfg, run, ids, w, args.group) for w in (1, 2))
    ratio = round(two["queries_per_min"] / one["queries_per_min"], 3)
    lines = [one, two, {"bench": "scaling_ratio", "two_over_one": ratio}]
    if args.simulate:
        lines.append(
            simulate(
                per_query,
                one["item_overhead_s"],  # one worker never idles: dispatch and I/O alone
                args.labels,
                args.feasible,
                args.simulate,
                args.group,
            )
        )
    for line in lines:
        print(json.dumps(line) if args.json else line)
    return lines


if __name__ == "__main__":
    main()
