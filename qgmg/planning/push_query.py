"""A self-contained planning query for the episode picture and the planning tests.

A straight push of the capsule (``config.push.demo``: across its axis, at a fixed speed) toward
a random free tree particle, from a collision-free start just off it; the goal is the state at
the end of the push. (The dataset's query sampler, with T_window cuts and query classes, is the
queries part; this is the smallest query that exercises closed-loop planning.)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from qgmg.planning.cost import moved_mask
from qgmg.sim.push import sample_push

if TYPE_CHECKING:
    from qgmg.config import Config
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


def sample_push_query(world: World, cfg: Config, seed: int, steps: int | None = None) -> PushQuery:
    """Push the capsule of a B=1 ``world`` toward a random free particle for ``steps`` steps
    (default ``cfg.plan.demo_push_steps``) as ``cfg.push.demo`` draws it; at most its
    ``max_tries`` draws in all, clear, stable and moving a particle past ``cfg.plan.delta``."""
    if world.batch != 1:
        raise ValueError(f"sample_push_query needs a world of batch 1, got {world.batch}")
    steps = int(cfg.plan.demo_push_steps if steps is None else steps)
    if steps < 1:
        raise ValueError(f"sample_push_query: steps must be >= 1, got {steps}")
    push_cfg, delta = cfg.push.demo, cfg.plan.delta
    rng = np.random.default_rng(seed)
    tries = 0
    while tries < push_cfg.max_tries:
        # The draws left are what the sampler may take: a push dropped below counts as a try.
        left = dataclasses.replace(push_cfg, max_tries=push_cfg.max_tries - tries)
        push = sample_push(world.tree, world.cfg, left, steps, rng)
        if push is None:
            break
        tries += push.tries
        world.reset(push.start[None])
        s1 = world.get_state()
        unstable = False
        for action in push.actions:
            unstable = bool(world.step(action[None])[0])  # sticky: the last says whether ever
        if unstable:
            continue
        goal = world.get_state()
        try:
            moved_mask(s1.pos[0], goal.pos[0], delta)
        except ValueError:
            continue
        return PushQuery(s1, goal, push.actions, push.target, tries)
    raise ValueError(
        f"sample_push_query: no collision-free, stable push that moves a particle past "
        f"delta={delta} m in {push_cfg.max_tries} tries (seed {seed})"
    )
