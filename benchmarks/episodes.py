"""Closed-loop episodes per second, planned one at a time and in lockstep (E side by side).

Episode throughput is what bounds the dataset: stage 2 runs several episodes per query and the
evaluation one per (query, method). ``run_episodes`` plans E episodes together (one world of
batch E, one GNN call per MPPI iteration over every episode's samples); this measures episodes
per second at E = 1, 4, 16, 32 on a stage-2-like mix of resolutions (each episode's omega keeps a
uniformly drawn 0..K/2 of the K segments, as stage 2's candidates do from stage 1's priors), with
an untrained GNN of the preset's size (planning cost does not depend on the weights).

    python -m benchmarks.episodes --json [--preset local] [--threads 1] [--episodes 16] [--rounds 2]

Each round times the same episodes at every E, in alternating order (E ascending, then
descending): a machine whose speed drifts during the run (a shared VM's did by a third within
minutes) then slows every E alike instead of the last ones. Prints one ``episodes`` line per E
(all rounds together, and each round's rate) and ``episodes_ratio`` (lockstep at E=16 over E=1).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np
import torch

from benchmarks import require_at_least_one
from qgmg import config

# Accelerations of an untrained model are O(1) in normalised units; real targets are about a
# millimetre per step per step. Only the scale matters for keeping rollouts in the tree's range.
_UNTRAINED_ACCEL_STD = 1e-3


def stage2_like_omegas(k: int, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """``n`` resolutions, each keeping a uniformly drawn 0..K/2 of the K segments at full."""
    out = []
    for _ in range(n):
        om = np.zeros(k, dtype=np.int8)
        om[rng.choice(k, size=int(rng.integers(0, k // 2 + 1)), replace=False)] = 1
        out.append(om)
    return out


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--preset", default="local")
    ap.add_argument("--threads", type=int, default=1, help="torch and Taichi threads")
    ap.add_argument("--episodes", type=int, default=16, help="episodes per round at each E")
    ap.add_argument("--rounds", type=int, default=2, help="passes over every E, order alternating")
    ap.add_argument("--batches", default="1,4,16,32", help="the lockstep sizes E")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    require_at_least_one(ap, args, "episodes", "rounds")

    from qgmg.graph import make_resolution
    from qgmg.models.dynamics import DynamicsModel
    from qgmg.models.gnn_dynamics import GNNDynamics
    from qgmg.planning.episode import EpisodeSpec, run_episodes
    from qgmg.planning.push_query import sample_push_query
    from qgmg.sim.runtime import init_taichi
    from qgmg.sim.tree import make_tree
    from qgmg.sim.world import World

    cfg = config.preset(args.preset)
    init_taichi("cpu", args.threads)
    torch.set_num_threads(args.threads)
    tree = make_tree(cfg.tree)
    res = make_resolution(tree, cfg.graph)
    torch.manual_seed(args.seed)
    model = DynamicsModel(cfg.model, cfg.graph, tree.n_segments, cfg.sim.velocity_history)
    model.target_norm.set(np.zeros(3), np.full(3, _UNTRAINED_ACCEL_STD))
    gnn = GNNDynamics(model, res, cfg.sim, tree, device="cpu")
    rng = np.random.default_rng(args.seed)
    one = World(tree, cfg.sim, batch=1)
    queries = [sample_push_query(one, cfg, seed=args.seed + i) for i in range(args.episodes)]
    omegas = stage2_like_omegas(tree.n_segments, args.episodes, rng)
    specs = [
        EpisodeSpec(q.s1, q.goal, om, seed=args.seed + i)
        for i, (q, om) in enumerate(zip(queries, omegas, strict=True))
    ]
    short = dataclasses.replace(cfg.plan, episode_steps=1)
    sizes = [int(x) for x in args.batches.split(",")]
    worlds = {}
    for e in sizes:
        worlds[e] = World(tree, cfg.sim, batch=e)
        run_episodes(worlds[e], gnn, specs[:e], short)  # warm-up: the world's kernels compiled
    walls: dict[int, list[float]] = {e: [] for e in sizes}
    # Every E runs whole groups: the last one fills its world with repeats from the start.
    done = {e: -(-len(specs) // e) * e for e in sizes}
    for r in range(args.rounds):
        for e in sizes if r % 2 == 0 else sizes[::-1]:
            gnn.forget_batches()  # an episode builds its graph batches: that is part of its cost
            t0 = time.perf_counter()
            for i in range(0, len(specs), e):
                group = [specs[(i + j) % len(specs)] for j in range(e)]
                run_episodes(worlds[e], gnn, group, cfg.plan)
            walls[e].append(time.perf_counter() - t0)
    lines, rate = [], {}
    for e in sizes:
        rate[e] = done[e] * args.rounds / sum(walls[e])
        lines.append(
            {
                "bench": "episodes",
                "preset": args.preset,
                "E": e,
                "threads": args.threads,
                "episodes": done[e] * args.rounds,
                "wall_s": round(sum(walls[e]), 2),
                "episodes_per_s": round(rate[e], 3),
                "per_round": [round(done[e] / w, 3) for w in walls[e]],
            }
        )
    if 1 in rate and 16 in rate:
        lines.append(
            {
                "bench": "episodes_ratio",
                "preset": args.preset,
                "threads": args.threads,
                "lockstep_over_single": round(rate[16] / rate[1], 2),
            }
        )
    for line in lines:
        print(json.dumps(line) if args.json else line)
    return lines


if __name__ == "__main__":
    main()
