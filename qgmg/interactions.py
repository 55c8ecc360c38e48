"""Random interactions (s_t, a_t, s_t+1, ω) from a batched World, for dynamics training.

A trajectory is a random push (``qgmg.sim.push``, ``config.push.interactions``): like the paper's
query sampler it picks a free target particle and a random direction, starts the capsule a small
gap behind the target clear of the whole tree, approaches, and pushes on in a turned direction at
a random speed; with some probability it backs off from a random step on so the branch swings
back; every step gets Gaussian jitter like MPPI's samples. A shard stores
whole trajectories (consecutive states, so velocity histories are real) of only the particles that
can ever be a vertex (``Resolution.candidates``), plus a random ω per sample. Envs that go unstable
are dropped and counted.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from qgmg import records, seeds
from qgmg.config import Config
from qgmg.graph import Resolution
from qgmg.models.interaction_data import KEYS
from qgmg.sim.push import sample_push


def random_omegas(rng: np.random.Generator, n: int, k: int) -> np.ndarray:
    """(n, K) int8 resolutions: per sample p ~ U(0, 1), then ω_k ~ Bernoulli(p).

    A per-sample p spreads the data over every vertex count, from minimal to full, instead of
    concentrating it around K/2 full segments as a fair coin per segment would.
    """
    p = rng.uniform(size=(n, 1))
    return (rng.uniform(size=(n, k)) < p).astype(np.int8)


def collect_interactions(
    world: Any,
    resolution: Resolution,
    cfg: Config,
    rng: np.random.Generator,
    n_trajectories: int,
    reasons: dict[str, int] | None = None,
) -> dict[str, np.ndarray]:
    """Run ``n_trajectories`` random pushes in ``world`` (batches of world.batch); a shard's arrays.

    Returns ``particles`` (M,), ``pos`` (N, T+1, M, 3), ``vel_hist0`` (N, M, H, 3) and
    ``ee_hist0`` (N, H, 3) (the initial histories, m/s as in State), ``ee_pos`` (N, T+1, 3),
    ``actions`` (N, T, 3) as applied (clipped), ``omega`` (N, T, K) int8, and the counts
    ``n_unstable`` and ``n_no_start`` of dropped trajectories (0-d int64). A ``reasons`` dict
    gains the count of unstable trajectories per reason (``qgmg.sim.world.UNSTABLE_REASONS``).
    """
    if n_trajectories < 1:
        raise ValueError(f"n_trajectories must be >= 1, got {n_trajectories}")
    icfg, sim, push_cfg = cfg.interactions, world.cfg, cfg.push.interactions
    tree = world.tree
    if resolution.n_segments != tree.n_segments:
        raise ValueError(
            f"resolution has K={resolution.n_segments}, the world's tree K={tree.n_segments}"
        )
    parts = resolution.candidates()
    steps = icfg.steps_per_trajectory
    b = world.batch
    kept: dict[str, list[np.ndarray]] = {k: [] for k in KEYS if k not in ("particles", "omega")}
    n_unstable = n_no_start = 0
    done = 0
    while done < n_trajectories:
        want = min(b, n_trajectories - done)
        done += want
        drawn = [sample_push(tree, sim, push_cfg, steps, rng) for _ in range(want)]
        n_no_start += sum(p is None for p in drawn)
        plans = [p for p in drawn if p is not None]
        want = len(plans)
        if want == 0:
            continue
        # Envs beyond this round's trajectories idle at the first start; their data is dropped.
        starts = np.stack([p.start for p in plans] + [plans[0].start] * (b - want))
        idle = [np.zeros((steps, 3), np.float32)] * (b - want)
        acts = np.stack([p.actions for p in plans] + idle)
        world.reset(starts)
        s0 = world.get_state()
        pos = np.empty((b, steps + 1, parts.size, 3), np.float32)
        ee = np.empty((b, steps + 1, 3), np.float32)
        pos[:, 0], ee[:, 0] = s0.pos[:, parts], s0.ee_pos
        for t in range(steps):
            world.step(acts[:, t])
            st = world.get_state()
            pos[:, t + 1], ee[:, t + 1] = st.pos[:, parts], st.ee_pos
        ok = ~world.unstable()[:want] & np.isfinite(pos[:want]).all(axis=(1, 2, 3))
        n_unstable += int((~ok).sum())
        if reasons is not None:
            _count_reasons(reasons, world.unstable_reason()[:want][~ok])
        kept["pos"].append(pos[:want][ok])
        kept["ee_pos"].append(ee[:want][ok])
        kept["vel_hist0"].append(s0.vel_hist[:want][ok][:, parts])
        kept["ee_hist0"].append(s0.ee_hist[:want][ok])
        kept["actions"].append(np.clip(acts[:want][ok], -sim.max_action, sim.max_action))
    if not kept["pos"]:
        raise ValueError("no trajectory had a collision-free capsule start; check the geometry")
    out = {k: np.concatenate(v) for k, v in kept.items()}
    n = len(out["pos"])
    out["omega"] = random_omegas(rng, n * steps, tree.n_segments).reshape(n, steps, -1)
    out["particles"] = parts
    out["n_unstable"] = np.array(n_unstable, dtype=np.int64)
    out["n_no_start"] = np.array(n_no_start, dtype=np.int64)
    return out


def collect_shard(
    world: Any, resolution: Resolution, cfg: Config, run_seed: int, shard_id: str, n: int
) -> tuple[dict[str, np.ndarray], int, dict[str, int]]:
    """One interaction shard's ``n`` random pushes, drawn from the shard's own seed: its arrays
    (``collect_interactions``' without the counts), the trajectories dropped, and why (unstable
    reasons, plus ``no_start``: no clear capsule start)."""
    rng = seeds.INTERACTIONS.rng(run_seed, shard_id)
    reasons: dict[str, int] = {}
    arrays = collect_interactions(world, resolution, cfg, rng, n, reasons=reasons)
    no_start = int(arrays.pop("n_no_start"))
    dropped = int(arrays.pop("n_unstable")) + no_start
    return arrays, dropped, {**reasons, **({"no_start": no_start} if no_start else {})}


def shard_row(
    shard_id: str, arrays: dict[str, np.ndarray], dropped: int, run_seed: int, wall_s: float
) -> dict[str, Any]:
    """The interactions table's row of a shard ``collect_shard`` drew."""
    n_traj, steps = arrays["actions"].shape[:2]
    seed = seeds.INTERACTIONS.seed(run_seed, shard_id)
    return records.interactions_row(shard_id, n_traj, steps, dropped, seed, wall_s)


def _count_reasons(counts: dict[str, int], codes: np.ndarray) -> None:
    from qgmg.sim.world import UNSTABLE_REASONS

    for code in codes:
        name = UNSTABLE_REASONS[int(code)]
        counts[name] = counts.get(name, 0) + 1
