"""Dynamics training: seconds per epoch, wall time and best validation loss, for a preset.

Trains the preset's GNN on one interaction dataset: a run's committed ``interactions`` shards
(``--run``), or ``--trajectories`` random pushes collected here with the preset's sampler. The
same data and split serve every line, so the best validation losses compare.

    python -m benchmarks.train --json [--preset local] [--run DIR] [--threads 1,2]
        [--compare train.omega_group=1,train.lr=3e-3,train.max_epochs=14]

Prints one ``train_dynamics`` line per (settings, threads): the preset's own settings, and with
``--compare`` a second set of overrides (e.g. the previous defaults) on the same data.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

import numpy as np
import torch

from qgmg import config


def _data(cfg: config.Config, run: str | None, n: int, seed: int, threads: int) -> list[dict]:
    """The interaction shards: a run's, or ``n`` trajectories collected now."""
    from qgmg.graph import make_resolution
    from qgmg.interactions import collect_interactions
    from qgmg.sim.runtime import init_taichi
    from qgmg.sim.tree import make_tree
    from qgmg.sim.world import World
    from qgmg.store import Run

    if run is not None:
        r = Run.open(run)
        return [r.read_arrays("interactions", s) for s in sorted(r.committed("interactions"))]
    init_taichi("cpu", threads)
    tree = make_tree(cfg.tree)
    world = World(tree, cfg.sim, batch=min(n, cfg.ray.interaction_batch))
    res = make_resolution(tree, cfg.graph)
    return [collect_interactions(world, res, cfg, np.random.default_rng(seed), n)]


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--preset", default="local")
    ap.add_argument("--run", default=None, help="a run whose interactions shards to train on")
    ap.add_argument("--trajectories", type=int, default=600, help="pushes to collect (no --run)")
    ap.add_argument("--threads", default="1,2", help="torch thread counts, one line each")
    ap.add_argument("--compare", default="", help="comma-separated overrides of a second line")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    from qgmg.models.train_dynamics import fit_dynamics
    from qgmg.sim.tree import make_tree

    threads = [int(t) for t in args.threads.split(",")]
    settings = [("preset", [])]
    if args.compare:
        settings.append(("compare", [o for o in args.compare.split(",") if o]))
    base = config.preset(args.preset)
    shards = _data(base, args.run, args.trajectories, args.seed, max(threads))
    tree = make_tree(base.tree)
    lines = []
    for name, overrides in settings:
        cfg = config.preset(args.preset, overrides)
        for t in threads:
            torch.set_num_threads(t)
            with tempfile.TemporaryDirectory() as out:
                t0, c0 = time.perf_counter(), time.process_time()
                res = fit_dynamics(shards, tree, cfg, out, progress=False)
                wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            line = {
                "bench": "train_dynamics",
                "preset": args.preset,
                "settings": name,
                "overrides": overrides,
                "threads": t,
                "epochs": res.epochs,
                "epoch_s": round(float(np.median(res.epoch_seconds)), 2),
                "wall_s": round(wall, 1),
                "cpu_s": round(cpu, 1),
                "best_val": round(res.best_val, 4),
                "one_step_ratio": round(res.metrics["one_step_ratio"], 3),
                "rollout_ratio": round(res.metrics["rollout_ratio"], 3),
            }
            lines.append(line)
            print(json.dumps(line) if args.json else line, flush=True)
    return lines


if __name__ == "__main__":
    main()
