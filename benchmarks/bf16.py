"""bfloat16 rollouts of a run's trained dynamics model against float32 and against the simulator.

Planning rolls the GNN in bfloat16 (``model.bf16``; AMX matmuls). This measures what that costs
in accuracy where it matters: MPPI-like action sequences (a push toward a random free particle
plus the planner's Gaussian noise) from pushed states, rolled over the planning horizon at full
resolution by the float32 and the bfloat16 model and by the simulator itself.

    python -m benchmarks.bf16 --run DIR --json [--queries 16] [--samples 16]

Prints ``{"bench":"bf16_rollout", ...}``: the mean vertex distance (mm) at the horizon's end
between bf16 and fp32, between fp32 and the simulator (the model's own error), and the mean
vertex motion, plus bf16's share of the model error.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="a run folder with a trained dynamics model")
    ap.add_argument("--queries", type=int, default=16, help="pushed start states")
    ap.add_argument("--samples", type=int, default=16, help="action sequences per state")
    ap.add_argument("--seed", type=int, default=10_000, help="first push seed")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    from qgmg.graph import make_resolution
    from qgmg.models.checkpoint import DYNAMICS_CKPT
    from qgmg.models.dynamics import load_dynamics
    from qgmg.models.gnn_dynamics import GNNDynamics
    from qgmg.planning.push_query import sample_push_query
    from qgmg.sim.runtime import init_taichi
    from qgmg.sim.tree import make_tree
    from qgmg.sim.world import World
    from qgmg.store import Run

    run = Run.open(args.run)
    with run.local_file(DYNAMICS_CKPT) as path:
        model, cfg, _meta = load_dynamics(path)
    init_taichi("cpu", 1)
    torch.set_num_threads(1)
    tree = make_tree(cfg.tree)
    res = make_resolution(tree, cfg.graph)
    f32 = GNNDynamics(model, res, cfg.sim, tree, device="cpu", bf16=False)
    b16 = GNNDynamics(model, res, cfg.sim, tree, device="cpu", bf16=True)
    one, many = World(tree, cfg.sim, batch=1), World(tree, cfg.sim, batch=args.samples)
    rng = np.random.default_rng(args.seed)
    full = np.ones(tree.n_segments, np.int8)
    h, s = cfg.plan.horizon, args.samples
    std, amax = float(np.sqrt(cfg.plan.noise_var)), float(cfg.sim.max_action)
    d_b16, d_f32, motion = [], [], []
    for i in range(args.queries):
        q = sample_push_query(one, cfg, seed=args.seed + i)
        mean = q.actions[-1].astype(np.float64)  # keep pushing the way it pushed
        acts = np.clip(mean + rng.normal(0, std, (s, h, 3)), -amax, amax).astype(np.float32)
        a = torch.from_numpy(acts)
        with torch.no_grad():
            p32 = f32.rollout(q.goal, full, a)
            p16 = b16.rollout(q.goal, full, a)
        many.set_state(q.goal.repeat(s))
        for t in range(h):
            many.step(acts[:, t])
        true = torch.from_numpy(many.get_state().pos[:, p32.particles]).float()
        start = torch.from_numpy(q.goal.pos[0, p32.particles]).float()
        end32, end16 = p32.positions[:, -1], p16.positions[:, -1]
        d_b16.append(float((end16 - end32).norm(dim=-1).mean()))
        d_f32.append(float((end32 - true).norm(dim=-1).mean()))
        motion.append(float((true - start).norm(dim=-1).mean()))
    line = {
        "bench": "bf16_rollout",
        "preset": run.config.get("preset"),
        "horizon": h,
        "states": args.queries,
        "samples": s,
        "bf16_vs_fp32_mm": round(1e3 * float(np.mean(d_b16)), 3),
        "fp32_vs_sim_mm": round(1e3 * float(np.mean(d_f32)), 3),
        "motion_mm": round(1e3 * float(np.mean(motion)), 3),
        "bf16_share_of_model_error": round(float(np.mean(d_b16) / max(np.mean(d_f32), 1e-12)), 3),
    }
    print(json.dumps(line) if args.json else line)
    return line


if __name__ == "__main__":
    main()
