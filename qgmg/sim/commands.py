"""CLI: ``qgmg show-tree``, ``qgmg show-push`` and ``qgmg show-modes`` (pictures of the tree,
the world, and the material's first mode)."""

from __future__ import annotations

import argparse


def _config(args):
    from qgmg import config

    cfg = config.from_arguments(args)
    if args.seed is not None:
        cfg = config.override(cfg, {"tree.seed": args.seed})
    return cfg


def _show_tree(args) -> int:
    from qgmg.sim.tree import make_tree
    from qgmg.sim.viz import plot_tree

    tree = make_tree(_config(args).tree)
    path = plot_tree(tree, args.out)
    counts = ", ".join(f"{k}:{int((tree.segment == k).sum())}" for k in range(tree.n_segments))
    print(f"{path}: {tree.n_particles} particles, segments {counts}")
    return 0


def _show_push(args) -> int:
    from qgmg.sim.runtime import init_taichi
    from qgmg.sim.tree import make_tree
    from qgmg.sim.viz import plot_push, run_push

    cfg = _config(args)
    init_taichi(cfg.sim.arch, cfg.sim.threads)
    tree = make_tree(cfg.tree)
    run = run_push(tree, cfg.sim, segment=args.segment, push_steps=args.steps)
    path = plot_push(tree, cfg.sim, run, args.out)
    print(
        f"{path}: pushed {100 * run.max_disp:.1f} cm, residual after release "
        f"{1000 * run.residual:.2f} mm, unstable={run.unstable}"
    )
    return 1 if run.unstable else 0


def _show_modes(args) -> int:
    import numpy as np

    from qgmg.sim.modes import longest_main_branch_tip, release
    from qgmg.sim.runtime import init_taichi
    from qgmg.sim.tree import make_tree
    from qgmg.sim.viz import plot_modes

    cfg = _config(args)
    init_taichi(cfg.sim.arch, cfg.sim.threads)
    tree = make_tree(cfg.tree)
    if args.where == "top":
        trunk = np.flatnonzero(tree.branch == 0)
        particle = int(trunk[np.argmax(tree.rest[trunk, 2])])
    else:
        particle = longest_main_branch_tip(tree)
    run = release(tree, cfg.sim, particle=particle, push=args.push, record_s=args.seconds)
    drawn = plot_modes(run, args.out)
    print(
        f"{drawn.path}: {args.where} released from {1000 * run.pushed:.0f} mm: "
        f"{run.fit.freq_hz:.3f} Hz, damping ratio {run.fit.damping_ratio:.3f}, "
        f"residual {1000 * run.residual:.2f} mm, unstable={run.unstable}"
    )
    return 1 if run.unstable else 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the sim subcommands."""
    from qgmg.config import add_arguments

    p = sub.add_parser("show-tree", help="picture of the tree coloured by segment")
    add_arguments(p)
    p.add_argument("--seed", type=int, default=None, help="tree seed (overrides tree.seed)")
    p.add_argument("--out", default="tree.png", help="output PNG")
    p.set_defaults(func=_show_tree)

    p = sub.add_parser("show-push", help="frames of the capsule pushing a branch and its release")
    add_arguments(p)
    p.add_argument("--seed", type=int, default=None, help="tree seed (overrides tree.seed)")
    p.add_argument("--segment", default="branch0.tip", help="segment whose tip is pushed")
    p.add_argument("--steps", type=int, default=8, help="control steps of pushing")
    p.add_argument("--out", default="push.png", help="output PNG")
    p.set_defaults(func=_show_push)

    p = sub.add_parser(
        "show-modes", help="tip trace after a release, with its fitted frequency and damping"
    )
    add_arguments(p)
    p.add_argument("--seed", type=int, default=None, help="tree seed (overrides tree.seed)")
    p.add_argument(
        "--where",
        choices=("top", "branch"),
        default="top",
        help="release the top of the trunk (the first mode) or the longest main branch's tip",
    )
    p.add_argument("--push", type=float, default=0.09, help="metres the capsule pushes first")
    p.add_argument("--seconds", type=float, default=4.0, help="seconds recorded after release")
    p.add_argument("--out", default="modes.png", help="output PNG")
    p.set_defaults(func=_show_modes)
