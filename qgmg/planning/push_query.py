"""A self-contained planning query for the episode picture and the planning tests.

A straight push of the capsule toward a random free tree particle, from a collision-free start
just off it; the goal is the state at the end of the push. (The dataset's query sampler, with
T_window cuts and query classes, is the queries part; this is the smallest query that exercises
closed-loop planning.)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from qgmg.planning.cost import moved_mask
from qgmg.sim.capsule import axis_vector, capsule_distance

if TYPE_CHECKING:
    from qgmg.config import PlanConfig
    from qgmg.sim.state import State
    from qgmg.sim.world import World


@dataclass
class PushQuery:
    """(s_1, s_G) and the actions that produced s_G from s_1."""

    s1: State
    goal: State
    actions: np.ndarray  # (T, 3)
    target: int  # the particle pushed toward
    tries: int  # samples drawn until one was collision-free, stable and moved something


def sample_push_query(
    world: World, plan_cfg: PlanConfig, seed: int, steps: int | None = None, max_tries: int = 200
) -> PushQuery:
    """Push the capsule of a B=1 ``world`` toward a random free particle for ``steps`` steps
    (default ``plan_cfg.demo_push_steps``) at ``demo_push_speed`` of the action bound."""
    if world.batch != 1:
        raise ValueError(f"sample_push_query needs a world of batch 1, got {world.batch}")
    steps = int(plan_cfg.demo_push_steps if steps is None else steps)
    if steps < 1:
        raise ValueError(f"sample_push_query: steps must be >= 1, got {steps}")
    cfg, tree = world.cfg, world.tree
    rest = np.asarray(tree.rest, dtype=np.float64)
    axis = axis_vector(cfg.capsule_axis)
    free = np.flatnonzero(~np.asarray(tree.pinned))
    rng = np.random.default_rng(seed)
    speed = plan_cfg.demo_push_speed * cfg.max_action
    for tries in range(1, max_tries + 1):
        target = int(rng.choice(free))
        # Push across the capsule's axis (its side does the pushing), in a random direction.
        d = rng.normal(size=3)
        d -= (d @ axis) * axis
        d /= np.linalg.norm(d)
        start = rest[target] - d * (cfg.capsule_radius + plan_cfg.demo_clearance)
        if capsule_distance(rest, start, axis, cfg.capsule_half_length).min() <= cfg.capsule_radius:
            continue
        world.reset(start[None].astype(np.float32))
        s1 = world.get_state()
        action = (d * speed).astype(np.float32)[None]
        unstable = False
        for _ in range(steps):
            unstable = bool(world.step(action)[0])
        if unstable:
            continue
        goal = world.get_state()
        try:
            moved_mask(s1.pos[0], goal.pos[0], plan_cfg.delta)
        except ValueError:
            continue
        return PushQuery(s1, goal, np.repeat(action, steps, axis=0), target, tries)
    raise ValueError(
        f"sample_push_query: no collision-free, stable push that moves a particle past "
        f"delta={plan_cfg.delta} m in {max_tries} tries (seed {seed})"
    )
