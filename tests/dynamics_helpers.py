"""Shared pieces of the dynamics-model tests: the tiny preset's tree, an untrained model, and a
state near rest with the capsule beside a branch."""

from __future__ import annotations

import numpy as np
import torch


def tiny_setup():
    """(config, tree, resolution) of the tiny preset, on one torch thread."""
    from qgmg import config
    from qgmg.graph import make_resolution
    from qgmg.sim.tree import make_tree

    torch.set_num_threads(1)
    cfg = config.preset("tiny")
    tree = make_tree(cfg.tree)
    return cfg, tree, make_resolution(tree, cfg.graph)


def dyn_model(cfg, tree, seed=0):
    """An untrained dynamics model (eval mode) with small, sane target accelerations."""
    from qgmg.models.dynamics import DynamicsModel

    torch.manual_seed(seed)
    model = DynamicsModel(cfg.model, cfg.graph, tree.n_segments, cfg.sim.velocity_history).eval()
    model.target_norm.set(torch.zeros(3), torch.full((3,), 1e-3))
    return model


def state(tree, cfg, ee, seed=0, scale=0.002):
    """A B=1 state near rest (free particles jittered, random velocity history), effector ``ee``."""
    from qgmg.sim.state import State

    rng = np.random.default_rng(seed)
    p, h = tree.n_particles, cfg.sim.velocity_history
    free = ~tree.pinned[:, None]
    return State(
        pos=(tree.rest + rng.normal(0, scale, (p, 3)) * free)[None],
        vel=np.zeros((1, p, 3)),
        ee_pos=np.asarray(ee, np.float32)[None],
        ee_hist=rng.normal(0, 0.1, (1, h, 3)),
        vel_hist=(rng.normal(0, 0.02, (p, h, 3)) * free[:, :, None])[None],
    )


def near_branch(tree, cfg):
    """An effector position touching a free particle high up the tree."""
    free = np.flatnonzero(~tree.pinned)
    p = free[np.argsort(tree.rest[free, 2])[int(0.8 * len(free))]]
    return tree.rest[p] + np.array([0.0, -cfg.sim.capsule_radius, 0.0], np.float32)


def override(cfg, item):
    """``cfg`` with one override ``key=value``."""
    from qgmg import config

    return config.override(cfg, [item])
