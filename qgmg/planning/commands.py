"""``qgmg show-episode``: one closed-loop MPC episode on a self-made push query, as a picture."""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

from qgmg.errors import UsageError


def register(sub: Any) -> None:
    """Add the planning subcommands to the ``qgmg`` parser."""
    from qgmg.config import add_arguments

    p = sub.add_parser(
        "show-episode",
        help="plan and execute one MPC episode; draw start, goal, reached tree and cost",
        description=(
            "Samples a push query in the world (a straight push toward a random tree particle; "
            "the goal is the state at its end), runs closed-loop MPC toward it with the oracle "
            "(true physics) or a GNN checkpoint, and draws the episode."
        ),
    )
    add_arguments(p)
    p.add_argument("--seed", type=int, default=0, help="query and MPPI seed")
    p.add_argument("--out", default="episode.png", help="output PNG path")
    p.add_argument(
        "--omega", default=None, help="resolution as K digits 0/1, e.g. 11110000 (default: full)"
    )
    p.add_argument(
        "--dynamics",
        choices=("oracle", "gnn"),
        default=None,
        help="planner dynamics (default: gnn with --model, else oracle)",
    )
    p.add_argument(
        "--model",
        default=None,
        metavar="CKPT",
        help="GNN checkpoint; its tree, sim, graph and model sections replace the preset's",
    )
    p.add_argument("--push-steps", type=int, default=None, help="steps of the query's push")
    p.set_defaults(func=show_episode)


def parse_omega(text: str | None, k: int):
    """``'11110000'`` -> (K,) int8; None -> all ones. ValueError names the expected K."""
    import numpy as np

    from qgmg.graph import check_omega

    if text is None:
        return np.ones(k, dtype=np.int8)
    if len(text) != k or any(ch not in "01" for ch in text):
        raise UsageError(f"--omega must be {k} digits 0/1 (e.g. {'1' * k}), got {text!r}")
    return check_omega(np.array([int(ch) for ch in text], dtype=np.int8), k)


def show_episode(args: argparse.Namespace) -> int:
    """Handler of ``qgmg show-episode``."""
    from qgmg.config import from_arguments
    from qgmg.graph import capsule_axis, make_resolution
    from qgmg.planning.cost import moved_mask
    from qgmg.planning.episode import run_episode
    from qgmg.planning.oracle import OracleDynamics
    from qgmg.planning.push_query import sample_push_query
    from qgmg.planning.viz import draw_episode
    from qgmg.sim.runtime import init_taichi
    from qgmg.sim.tree import make_tree
    from qgmg.sim.world import World

    cfg = from_arguments(args)
    kind = args.dynamics or ("gnn" if args.model else "oracle")
    if kind == "gnn" and not args.model:
        raise UsageError("--dynamics gnn needs --model CKPT (a trained dynamics checkpoint)")
    model = None
    if args.model:
        from qgmg.models.dynamics import load_dynamics

        model, ckpt_cfg, _ = load_dynamics(args.model)
        cfg = dataclasses.replace(
            cfg, tree=ckpt_cfg.tree, sim=ckpt_cfg.sim, graph=ckpt_cfg.graph, model=ckpt_cfg.model
        )
    init_taichi(cfg.sim.arch, cfg.sim.threads)
    tree = make_tree(cfg.tree)
    omega = parse_omega(args.omega, tree.n_segments)
    resolution = make_resolution(tree, cfg.graph)
    world = World(tree, cfg.sim, batch=1)
    query = sample_push_query(world, cfg, seed=args.seed, steps=args.push_steps)
    if kind == "gnn":
        from qgmg.models.gnn_dynamics import GNNDynamics

        dynamics = GNNDynamics(model, resolution, cfg.sim, tree)
    else:
        dynamics = OracleDynamics(tree, cfg.sim, resolution, cfg.plan.samples)
    result = run_episode(world, dynamics, query.s1, query.goal, omega, cfg.plan, seed=args.seed)
    moved = moved_mask(query.s1.pos[0], query.goal.pos[0], cfg.plan.delta)
    om = "".join(str(int(v)) for v in omega)
    title = (
        f"{cfg.preset} preset, {kind} dynamics, omega={om} "
        f"({resolution.n_vertices(omega)} vertices), seed {args.seed}, "
        f"push of {len(query.actions)} steps toward particle {query.target}"
    )
    capsule = (capsule_axis(cfg.sim), cfg.sim.capsule_half_length, cfg.sim.capsule_radius)
    out = draw_episode(
        result,
        query.goal.pos[0],
        moved,
        args.out,
        replan_every=cfg.plan.replan_every,
        capsule=capsule,
        title=title,
    )
    print(
        f"final task cost {result.final_cost * 100:.2f} cm (doing nothing "
        f"{result.nothing_cost * 100:.2f} cm, ratio {result.relative_cost:.2f}); planning "
        f"{result.planning_s:.2f} s in {result.n_replans} replans; wrote {out}"
    )
    return 0
