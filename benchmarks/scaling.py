"""Stage-2 throughput on Ray with 1 and 2 worker actors (local preset), and Ray's overhead.

    python -m benchmarks.scaling --json [--queries 8] [--group 2]

Sets up a scratch run (queries from the world, an untrained dynamics model of the preset's size:
timing does not depend on the weights), warms each pool up (actor start, ``ti.init``, kernel
compilation are start-up costs, not per-task overhead), then times stage 2 over the same queries,
``--group`` of them side by side per task (the pipeline's groups hold
``ray.lockstep_episodes // stage2.seeds`` queries: 16 in ``local``).
overhead_pct = share of the workers' wall time spent outside episodes (simulation and model work):
loading queries, writing rows, Ray dispatch and idle time.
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

    from qgmg import config as C
    from qgmg import pipeline as P
    from qgmg.models.checkpoint import DYNAMICS_CKPT
    from qgmg.models.dynamics import DynamicsModel, save_dynamics

    trajectories = max(2, int(np.ceil(n_queries / 3)) + 1)
    cfg = C.preset(
        preset, {"queries.n_train_trajectories": trajectories, "stage2.max_iterations": 3}
    )
    run = P.open_run(cfg, out)
    ctx = P.Context(cfg=cfg, run=run, log=lambda m: None)
    P.run_stages(ctx, ["queries"])
    torch.manual_seed(0)
    model = DynamicsModel(cfg.model, cfg.graph, cfg.tree.n_segments, cfg.sim.velocity_history)
    save_dynamics(run.path(DYNAMICS_CKPT), model, cfg)
    ids = P._query_ids(run, "train")[:n_queries]
    return cfg, run, ids


def _time_stage2(cfg, run, ids, workers: int, group: int) -> dict:
    import ray

    from qgmg import config as C
    from qgmg import orchestrate as O
    from qgmg.pipeline import lockstep_groups
    from qgmg.workers import Worker

    pool = O.make_pool(
        O.PoolSpec(Worker, args=(C.to_dict(cfg), run.uri, 1, "cpu"), n_workers=workers)
    )
    k = cfg.tree.n_segments
    warm = [
        (f"warm{i}", {"queries": [{"query_id": ids[i % len(ids)], "omega_prior": [0] * k}]})
        for i in range(workers)
    ]
    O.fan_out(pool, "stage2", warm)  # start-up: ti.init, model load, kernel compilation
    items = [
        (g[0], {"queries": [{"query_id": q, "omega_prior": [1] * k} for q in g]})
        for g in lockstep_groups(ids, group)
    ]
    t0 = time.perf_counter()
    outs = O.fan_out(pool, "stage2", items, max_in_flight=2 * workers)
    wall = time.perf_counter() - t0
    for a in pool:
        ray.kill(a)
    bad = [o for o in outs if not o.ok]
    if bad:
        raise RuntimeError(f"stage 2 failed: {bad[0].error}")
    work = sum(o.result["work_s"] for o in outs)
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
    }


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="one JSON object per line")
    ap.add_argument("--queries", type=int, default=8)
    ap.add_argument("--group", type=int, default=2, help="queries side by side per task")
    ap.add_argument("--preset", default="local")
    args = ap.parse_args(argv)
    require_at_least_one(ap, args, "queries", "group")
    from qgmg import orchestrate as O

    O.init_ray("local", num_cpus=2, object_store_gib=0.5)
    with tempfile.TemporaryDirectory() as tmp:
        cfg, run, ids = _setup(tmp + "/run", args.queries, args.preset)
        lines = [_time_stage2(cfg, run, ids, w, args.group) for w in (1, 2)]
    lines.append(
        {
            "bench": "scaling_ratio",
            "two_over_one": round(lines[1]["queries_per_min"] / lines[0]["queries_per_min"], 3),
        }
    )
    for line in lines:
        print(json.dumps(line) if args.json else line)
    return lines


if __name__ == "__main__":
    main()
