"""One random push of the capsule into the tree: the draw the interaction, query and demo
samplers share (each with its own ``PushConfig``, ``config.push.<use>``).

A push picks a free target particle and a direction, starts the capsule a gap behind the target
(surface to target) clear of the whole tree and above the ground, approaches along the direction,
then pushes on, turned by up to ``turn_deg``, at a drawn pace; with some probability it backs off
from a random step on, and every step may get Gaussian jitter. It only draws: nothing is
simulated here.

The draws come from the caller's Generator in a fixed order (target, direction, gap, turn, pace,
release, jitter), and a fixed value draws nothing (a range with min = max, a zero turn, release
probability or jitter), so each caller's stream is what it was before the three samplers were one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from qgmg.config import PushConfig, SimConfig
from qgmg.sim.capsule import axis_vector, capsule_distance, lowest_z, standoff, turn, unit


@dataclass(frozen=True)
class Push:
    """A drawn push: its target particle, the capsule's start and the actions that follow."""

    target: int  # particle index the push is aimed at
    start: np.ndarray  # (3,) float32 capsule centre before the first action
    actions: np.ndarray  # (steps, 3) float32 end-effector displacements, within sim.max_action
    tries: int  # target/direction draws it took (1 = the first was clear)


def sample_push(
    tree: Any, sim: SimConfig, cfg: PushConfig, steps: int, rng: np.random.Generator
) -> Push | None:
    """Draw one push of ``steps`` actions on ``tree`` (anything with ``rest`` and ``pinned``);
    None if no clear start was found in ``cfg.max_tries`` draws."""
    if steps < 1:
        raise ValueError(f"sample_push: steps must be >= 1, got {steps}")
    rest = np.asarray(tree.rest, dtype=np.float64)
    free = np.flatnonzero(~np.asarray(tree.pinned, dtype=bool))
    if free.size == 0:
        raise ValueError("sample_push: the tree has no free (unpinned) particle to push")
    axis = axis_vector(sim.capsule_axis)
    half, radius, amax = float(sim.capsule_half_length), float(sim.capsule_radius), sim.max_action
    for tries in range(1, cfg.max_tries + 1):
        target = int(rng.choice(free))
        raw = rng.standard_normal(3)
        if cfg.across_axis:
            raw = raw - (raw @ axis) * axis
        d = unit(raw)
        gap = _uniform(rng, cfg.gap_min, cfg.gap_max)
        start = rest[target] - standoff(d, axis, half, radius + gap) * d
        clear = capsule_distance(rest, start, axis, half).min()
        # Interactions asked for `clear < radius + clearance`, queries for `clear - radius <=
        # 0.5 * gap_min` (their clearance is now that half) and the demo for `clear <= radius`;
        # the three differ only on exact equality, which no draw hits.
        if clear < radius + cfg.clearance or lowest_z(start, axis, half, radius) < 0:
            continue
        acts = _actions(d, gap, cfg, amax, steps, rng)
        if cfg.end_above_ground:
            end = start + acts.astype(np.float64).sum(0)
            if lowest_z(end, axis, half, radius) < 0:
                continue
        return Push(target, start.astype(np.float32), acts, tries)
    return None


def _actions(
    d: np.ndarray, gap: float, cfg: PushConfig, amax: float, steps: int, rng: np.random.Generator
) -> np.ndarray:
    """(steps, 3) float32: the approach along ``d``, the turned push, release and jitter."""
    if cfg.approach_speed > 0:
        # Cover the gap at approach_speed: at least one step, at most half the steps.
        a_speed = max(cfg.approach_speed * amax, 1e-9)
        n_app = int(np.clip(np.ceil(gap / a_speed), 1, max(steps // 2, 1)))
    else:
        n_app = 0  # the push itself closes the gap
    push = turn(d, cfg.turn_deg, rng) if cfg.turn_deg > 0 else d
    n_push = steps - n_app
    if cfg.pace == "depth":
        depth = _uniform(rng, cfg.depth_min, cfg.depth_max)
        p_speed = min(depth / max(n_push, 1), amax)
    else:
        p_speed = _uniform(rng, cfg.speed_min, cfg.speed_max) * amax
    acts = np.concatenate(
        [np.tile(d * (gap / max(n_app, 1)), (n_app, 1)), np.tile(push * p_speed, (n_push, 1))]
    )
    if cfg.release_prob > 0 and n_push > 1 and rng.uniform() < cfg.release_prob:
        t0 = int(rng.integers(max(n_app, int(cfg.release_after_min * steps)), steps))
        acts[t0:] = -push * p_speed * rng.uniform(0.0, 1.0)
    if cfg.noise > 0:
        acts += rng.normal(0.0, cfg.noise, size=acts.shape)
    # Per-axis bound: jitter can pass max_action; without it the clip only guards rounding.
    return np.clip(acts, -amax, amax).astype(np.float32)


def _uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    # A fixed value draws nothing, so a caller with a fixed gap or pace keeps its stream.
    return lo if lo == hi else rng.uniform(lo, hi)
