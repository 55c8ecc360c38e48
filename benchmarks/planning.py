"""Planning time of closed-loop MPC episodes with GNN dynamics at full, half and minimal resolution.

Planning cost does not depend on the weights, so an untrained GNN of the preset's size is timed
(its output scale is set to realistic accelerations so rollouts stay in the tree's range). One
push query from the world; each episode plans with MPPI and executes in the Taichi world.

    .venv/bin/python -m benchmarks.planning --json
    .venv/bin/python -m benchmarks.planning --presets local --reps 2 --threads 1

Prints one JSON line per (preset, omega) and a ``planning_ratio`` line for the local preset.
The paper preset is sized for GPUs; by default it runs one replan per episode (``--paper-steps``).

    .venv/bin/python -m benchmarks.planning --sweep --run runs/demo --json --plot sweep.png

is the closed-loop cost against rollouts per episode, white MPPI against the iCEM-style sampler,
with the oracle and the run's trained GNN (``benchmarks.planning_sweep``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys

import numpy as np
import torch

from benchmarks import require_at_least_one
from qgmg import config

# Accelerations of an untrained model are O(1) m/step^2 in normalised units; real targets are
# about a millimetre per step per step. Only the scale matters for keeping rollouts finite.
_UNTRAINED_ACCEL_STD = 1e-3


def omegas(k: int) -> dict[str, np.ndarray]:
    """full = all segments, half = every other segment, minimal = none at full resolution."""
    half = np.zeros(k, dtype=np.int8)
    half[::2] = 1
    return {"full": np.ones(k, dtype=np.int8), "half": half, "minimal": np.zeros(k, dtype=np.int8)}


def bench_preset(
    name: str, reps: int, threads: int, device: str, episode_steps: int | None, seed: int
) -> list[dict]:
    """Time ``reps`` episodes per omega on preset ``name``; one dict per omega."""
    from qgmg.graph import make_resolution
    from qgmg.models.dynamics import DynamicsModel
    from qgmg.models.gnn_dynamics import GNNDynamics
    from qgmg.planning.episode import run_episode
    from qgmg.planning.push_query import sample_push_query
    from qgmg.sim.runtime import init_taichi
    from qgmg.sim.tree import make_tree
    from qgmg.sim.world import World

    overrides = [f"plan.episode_steps={episode_steps}"] if episode_steps else []
    cfg = config.preset(name, overrides)
    init_taichi("cpu", threads)
    torch.set_num_threads(threads)
    tree = make_tree(cfg.tree)
    res = make_resolution(tree, cfg.graph)
    world = World(tree, cfg.sim, batch=1)
    torch.manual_seed(seed)
    model = DynamicsModel(cfg.model, cfg.graph, tree.n_segments, cfg.sim.velocity_history)
    model.target_norm.set(np.zeros(3), np.full(3, _UNTRAINED_ACCEL_STD))
    gnn = GNNDynamics(model, res, cfg.sim, tree, device=device)
    query = sample_push_query(world, cfg, seed=seed)
    rows = []
    for label, omega in omegas(tree.n_segments).items():
        warm = torch.zeros(cfg.plan.samples, cfg.plan.horizon, 3)
        gnn.rollout(query.s1, omega, warm)  # first call: index tensors, allocator, caches
        eps = [
            run_episode(world, gnn, query.s1, query.goal, omega, cfg.plan, seed=seed + r)
            for r in range(reps)
        ]
        iters = sum(e.mppi_iterations for e in eps)
        planning = [e.planning_s for e in eps]
        rows.append(
            {
                "bench": "planning",
                "preset": name,
                "omega": label,
                "vertices": res.n_vertices(omega),
                "ms_per_mppi_iteration": round(1000 * sum(planning) / iters, 2),
                "s_per_episode": round(statistics.mean(e.wall_s for e in eps), 3),
                "planning_s_per_episode": round(statistics.mean(planning), 3),
                "episode_steps": cfg.plan.episode_steps,
                "mppi_iterations_per_episode": iters / reps,
                "horizon": cfg.plan.horizon,
                "samples": cfg.plan.samples,
                "reps": reps,
                "threads": threads,
                "device": device,
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its lines."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="one JSON object per line (default: text)")
    ap.add_argument("--presets", default="local,paper", help="comma-separated presets")
    ap.add_argument("--reps", type=int, default=3, help="episodes per omega (local, tiny)")
    ap.add_argument("--paper-reps", type=int, default=1, help="episodes per omega (paper)")
    ap.add_argument(
        "--paper-steps", type=int, default=4, help="paper episode length (default: one replan)"
    )
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--seed", type=int, default=0)
    sw = ap.add_argument_group("--sweep: closed-loop cost against rollouts (a trained run)")
    sw.add_argument("--sweep", action="store_true", help="the sweep instead of the timings")
    sw.add_argument("--run", help="a run folder with a trained dynamics model")
    sw.add_argument("--trajectories", type=int, default=12, help="validation trajectories")
    sw.add_argument(
        "--grid",
        default="32x4x2,16x4x2,16x2x1,8x4x2,8x2x1",
        help="samples x iters_first x iters_after points (the run's own is always added)",
    )
    sw.add_argument("--dynamics", default="gnn,oracle", help="gnn, oracle or both")
    sw.add_argument("--beta", type=float, default=2.0, help="new sampler: colored noise exponent")
    sw.add_argument("--elite-frac", type=float, default=0.125, help="new sampler: elites/samples")
    sw.add_argument("--decay", type=float, default=0.8, help="new sampler: noise decay")
    sw.add_argument("--workers", type=int, default=2, help="processes (one thread each)")
    sw.add_argument("--plot", help="draw the curves into this PNG")
    args = ap.parse_args(argv)
    if args.sweep:
        from benchmarks.planning_sweep import sweep

        if not args.run:
            ap.error("--sweep needs --run DIR: a run with a trained dynamics model")
        require_at_least_one(ap, args, "trajectories", "workers")
        return sweep(args)

    def emit(row: dict) -> None:
        print(json.dumps(row) if args.json else "  ".join(f"{k}={v}" for k, v in row.items()))
        sys.stdout.flush()

    for name in args.presets.split(","):
        paper = name == "paper"
        reps = args.paper_reps if paper else args.reps
        steps = args.paper_steps if paper else None
        rows = bench_preset(name, reps, args.threads, args.device, steps, args.seed)
        for row in rows:
            emit(row)
        if name == "local":
            by = {r["omega"]: r["planning_s_per_episode"] for r in rows}
            ratio = by["full"] / max(by["minimal"], 1e-9)
            emit(
                {"bench": "planning_ratio", "preset": "local", "full_over_minimal": round(ratio, 2)}
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
