"""Stage 1 and stage 2 cost per planning query, with an untrained GNN of the preset's size.

    python -m benchmarks.optimize [--preset local] [--queries 2] [--stage2-queries 1] [--json]

Both stages run the pipeline's own functions: ``query_prior`` (stage 1 with the run seed, the
kept contact segment and stage 1's precision) and ``label_queries`` (stage 2's common MPPI seeds,
R episodes per candidate, the do-nothing reference) around the workers' ``run_lockstep``.
stage1: CMA-ES per query (s_per_query, candidates scored, distinct rollouts), and one batched
population rollout (popsize distinct omegas as one flat batch) against popsize sequential
single-omega ``GNNDynamics.rollout`` calls on the same query, in the same run.
stage2: Algorithm 1 around closed-loop MPC episodes, the queries side by side in lockstep
(s_per_query, mpc_episodes_per_query counting every one of the R repeats). The untrained model's
stage-1 prior is meaningless (it is usually all zeros, one episode), so stage 2 starts from full
resolution by default, the pipeline's worst case (``--prior stage1`` chains).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from qgmg import config
from qgmg.optimize.stage2 import episodes_per_round


def _untrained_gnn(cfg: config.Config, tree, resolution, device: str, bf16: bool | None = None):
    from qgmg.models.dynamics import DynamicsModel
    from qgmg.models.gnn_dynamics import GNNDynamics

    torch.manual_seed(cfg.seed)
    model = DynamicsModel(cfg.model, cfg.graph, tree.n_segments, cfg.sim.velocity_history)
    # Keep untrained accelerations at the 0.1 mm scale: the rollouts stay near the tree, so
    # contact edges (and so the work per step) look like a trained model's.
    model.target_norm.set(np.zeros(3), np.full(3, 1e-4))
    return GNNDynamics(model, resolution, cfg.sim, tree, device=device, bf16=bf16)


def stage2_labels(worlds, dynamics, queries: list, priors: list, cfg: config.Config) -> list:
    """Stage 2's labels of ``queries`` as a worker gives them (``label_queries`` with
    ``cfg.seed`` as the run seed, episodes in ``run_lockstep`` on ``worlds(batch)``)."""
    from qgmg.optimize.stage2 import label_queries
    from qgmg.queries import removal_order
    from qgmg.workers import run_lockstep

    def run(specs: list) -> list:
        return run_lockstep(worlds, dynamics, specs, cfg.plan, cfg.ray.lockstep_episodes)

    orders = [removal_order(worlds.tree, cfg, q) for q in queries]
    return label_queries(
        run,
        queries,
        priors,
        cfg.stage2,
        cfg.seed,
        orders=orders,
        round_episodes=cfg.ray.lockstep_episodes,
    )


class Worlds:
    """A World of each batch size asked for, built once (as a worker keeps them)."""

    def __init__(self, tree, sim) -> None:
        self.tree, self.sim, self.made = tree, sim, {}

    def __call__(self, batch: int):
        from qgmg.sim.world import World

        if batch not in self.made:
            self.made[batch] = World(self.tree, self.sim, batch)
        return self.made[batch]


def _queries(world, cfg: config.Config, n: int) -> list:
    from qgmg.queries import sample_queries

    out: list = []
    tid = 0
    while len(out) < n:
        ids = list(range(tid, tid + world.batch))
        out += sample_queries(world, cfg, cfg.seed, ids).queries
        tid += world.batch
    # The longest cut-offs first: the slowest, most pessimistic queries of the sample.
    return sorted(out, key=lambda q: -q.t_window)[:n]


def _interleaved_min(fns, repeats: int) -> list[float]:
    """Best-of-``repeats`` wall time of each function, run alternately.

    Alternating and taking the minimum keeps a burst of load from other processes on a shared
    machine from landing on one side of the comparison only.
    """
    best = [float("inf")] * len(fns)
    for _ in range(repeats):
        for j, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            best[j] = min(best[j], time.perf_counter() - t0)
    return best


def _one_rollout_per_omega(dyn, state, omegas: np.ndarray, actions: torch.Tensor) -> list:
    """What ``rollout_omegas`` batches, done without batching: one ``rollout`` per omega."""
    return [dyn.rollout(state, om, actions.unsqueeze(0)).positions[0, -1] for om in omegas]


def main(argv: list[str] | None = None) -> list[dict]:
    """Run both benchmarks and print their figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    config.add_arguments(ap)
    ap.add_argument("--queries", type=int, default=2, help="stage-1 queries timed")
    ap.add_argument("--stage2-queries", type=int, default=1, help="stage-2 queries timed")
    ap.add_argument("--prior", choices=("ones", "stage1"), default="ones", help="stage-2 prior")
    ap.add_argument("--repeats", type=int, default=3, help="repeats of the batching comparison")
    ap.add_argument("--device", default="cpu", help="torch device of the GNN")
    ap.add_argument("--threads", type=int, default=2, help="torch and Taichi CPU threads")
    ap.add_argument("--json", action="store_true", help="one JSON object per line")
    args = ap.parse_args(argv)
    cfg = config.from_arguments(args)

    from qgmg.graph import make_resolution
    from qgmg.models.precision import resolve_bf16
    from qgmg.optimize.stage1 import query_prior
    from qgmg.sim.runtime import init_taichi
    from qgmg.sim.tree import make_tree

    torch.set_num_threads(args.threads)
    init_taichi(cfg.sim.arch, args.threads)
    tree = make_tree(cfg.tree)
    resolution = make_resolution(tree, cfg.graph)
    dyn = _untrained_gnn(cfg, tree, resolution, args.device)
    # Stage 1's own precision, as ``Worker.stage1_dynamics`` picks it (float32 unless
    # stage1.bf16): the same weights, seeded alike.
    bf16 = resolve_bf16(None if cfg.stage1.bf16 else False, cfg.model, args.device)
    dyn1 = dyn if bf16 == dyn.bf16 else _untrained_gnn(cfg, tree, resolution, args.device, bf16)
    # The worlds for sampling and for stage 2's lockstep (powers of two up to the largest group),
    # their kernels compiled up front (by a first step), so that no compile is timed and the run
    # does not depend on the source files staying put.
    worlds = Worlds(tree, cfg.sim)
    per_round = episodes_per_round(cfg.stage2)
    group = min(args.stage2_queries * per_round, max(cfg.ray.lockstep_episodes, 1))
    for b in sorted({1 << i for i in range((group - 1).bit_length() + 1)} | {1}):
        worlds(b).step(np.zeros((b, 3), np.float32))
    world = worlds(1)
    queries = _queries(world, cfg, max(args.queries, args.stage2_queries))

    # --- stage 1 -------------------------------------------------------------------------
    q0 = queries[0]
    rng = np.random.default_rng(cfg.seed)
    k = tree.n_segments
    pop = cfg.stage1.popsize
    omegas = rng.integers(0, 2, size=(pop, k)).astype(np.int8)
    acts = torch.from_numpy(q0.actions)
    dyn.rollout_omegas(q0.s1, omegas[:2], acts[:2])  # warm-up (allocator, topologies)
    _one_rollout_per_omega(dyn, q0.s1, omegas[:2], acts[:2])
    chunk = cfg.stage1.batch_graphs
    t_batched, t_seq = _interleaved_min(
        [
            lambda: dyn.rollout_omegas(q0.s1, omegas, acts, chunk),
            lambda: _one_rollout_per_omega(dyn, q0.s1, omegas, acts),
        ],
        args.repeats,
    )
    results1 = [query_prior(q, dyn1, tree, cfg, cfg.seed) for q in queries[: args.queries]]
    fig1 = {
        "bench": "stage1",
        "preset": cfg.preset,
        "device": args.device,
        "s_per_query": statistics.mean(r.wall_s for r in results1),
        "evals": statistics.mean(r.n_evaluations for r in results1),
        "rollouts": statistics.mean(r.n_rollouts for r in results1),
        "generations": statistics.mean(r.generations for r in results1),
        "t_window": statistics.mean(q.t_window for q in queries[: args.queries]),
        "batched_s": t_batched,
        "sequential_s": t_seq,
        "batched_over_sequential": t_seq / t_batched,
    }
    _print(fig1, args.json)

    # --- stage 2 -------------------------------------------------------------------------
    todo = queries[: args.stage2_queries]
    priors = [
        results1[i].omega_prior
        if args.prior == "stage1" and i < len(results1)
        else np.ones(k, dtype=np.int8)
        for i in range(len(todo))
    ]
    t0 = time.perf_counter()
    labels = stage2_labels(worlds, dyn, todo, priors, cfg)
    wall = time.perf_counter() - t0
    episodes = sum(lab.result.n_mpc for lab in labels)
    fig2 = {
        "bench": "stage2",
        "preset": cfg.preset,
        "device": args.device,
        "prior": args.prior,
        "rule": cfg.stage2.rule,
        "repeats": cfg.stage2.repeats,
        "s_per_query": wall / len(todo),
        "mpc_episodes_per_query": episodes / len(todo),
        "s_per_episode": wall / episodes,
    }
    _print(fig2, args.json)
    return [fig1, fig2]


def _print(fig: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(fig), flush=True)
    else:
        text = (f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in fig.items())
        print(", ".join(text), flush=True)


if __name__ == "__main__":
    main()
