"""Stage 1: dynamics-accuracy simplification by CMA-ES (paper eq. 3).

CMA-ES searches a continuous omega in [0,1]^K (mean 0.7, population 20, bounds [0,1]). A candidate
is scored by rolling the query's actions from s_1 with the dynamics model at its *binarised*
resolution (omega_k >= threshold -> full resolution) and measuring c_plan between the predicted
final vertices, lifted to full resolution, and the full-resolution goal graph, plus
w_dyn * |omega|_1 of the *continuous* omega. The L1 term
uses the continuous value on purpose: the rollout only sees the binary omega, so without it the
objective is flat inside each binary cell and CMA-ES gets no signal pushing a segment that does
not matter toward 0; with it, such a segment slides down until it crosses the threshold.

Each generation is one batched call: the distinct binary resolutions of the population that have
not been scored before are rolled out together as one flat batch of graphs of different sizes
(scores of a binary omega are cached, the rollout being deterministic).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch

from qgmg.config import Stage1Config
from qgmg.graph import check_omega
from qgmg.seeds import STAGE1

if TYPE_CHECKING:
    from qgmg.config import Config
    from qgmg.models.dynamics_interface import Dynamics
    from qgmg.queries import Query
    from qgmg.sim.tree import Tree

BatchedCost = Callable[[np.ndarray], np.ndarray]
"""Maps distinct binary resolutions (N, K) int8 to their dynamics costs (N,) (one batched call)."""


@dataclass
class Stage1Result:
    """CMA-ES outcome for one planning query."""

    omega_prior: np.ndarray  # (K,) int8 binarised best candidate: stage 2's prior
    omega_continuous: np.ndarray  # (K,) float64 the best candidate itself
    best_objective: float  # cost(binary) + w_dyn * |continuous|_1 of the best candidate
    best_cost: float  # its dynamics term alone (c_plan of the binarised rollout)
    n_evaluations: int  # candidates scored (popsize per generation)
    n_rollouts: int  # distinct binary resolutions actually rolled out
    n_batched_calls: int  # calls of the batched cost (at most one per generation)
    generations: int
    trace: list[float] = field(default_factory=list)  # best objective of each generation
    wall_s: float = 0.0


def binarize(omega: np.ndarray, threshold: float) -> np.ndarray:
    """Continuous omega (..., K) -> int8 resolution: 1 where omega >= threshold."""
    return (np.asarray(omega) >= threshold).astype(np.int8)


def _check_cfg(cfg: Stage1Config, k: int) -> None:
    if k < 1:
        raise ValueError(f"stage 1 needs K >= 1 segments, got {k}")
    if cfg.popsize < 2:
        raise ValueError(f"stage1.popsize must be >= 2, got {cfg.popsize}")
    if not 0.0 <= cfg.mean0 <= 1.0:
        raise ValueError(f"stage1.mean0 must lie in the bounds [0, 1], got {cfg.mean0}")


def cmaes_omega(
    cost: BatchedCost, k: int, cfg: Stage1Config, seed: int, keep: np.ndarray | None = None
) -> Stage1Result:
    """Minimise cost(binarize(omega)) + w_dyn |omega|_1 over [0,1]^K with CMA-ES.

    ``keep`` (K,) 0/1: segments every scored resolution and the prior hold at full resolution
    (the search is over the others).

    ``cost`` is called at most once per generation with the population's distinct, not yet
    scored binary resolutions. Seeded: CMA-ES draws from its own numpy Generator, never from the
    global numpy state. If no candidate ever scores finite, the prior is binarize(mean0).
    """
    import cma

    _check_cfg(cfg, k)
    try:
        keep = np.zeros(k, np.int8) if keep is None else check_omega(keep, k)
    except ValueError as e:
        raise ValueError(f"stage 1: keep must be a resolution like omega ({e})") from None
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    opts = {
        "popsize": int(cfg.popsize),
        "bounds": [0.0, 1.0],
        "maxiter": int(cfg.max_generations),
        # NaN seed: cma leaves the global numpy state alone; its draws come from ``randn``.
        "seed": np.nan,
        "randn": lambda lam, n: rng.standard_normal((lam, n)),
        "verbose": -9,
        "verb_disp": 0,
        "verb_log": 0,
        # cma stops on "flat fitness" (best equal to a quantile of the population): a population
        # inside one binary cell can look flat for a generation, which must not end the run.
        "tolflatfitness": int(cfg.max_generations),
    }
    es = cma.CMAEvolutionStrategy(np.full(k, cfg.mean0), cfg.sigma0, opts)
    scores: dict[bytes, float] = {}
    best_x = np.full(k, cfg.mean0)
    best_f = best_c = math.inf
    trace: list[float] = []
    n_eval = n_calls = 0
    for _gen in range(cfg.max_generations):
        asked = es.ask()
        # BoundTransform already keeps candidates in [0,1]; the clip only guards rounding.
        xs = np.clip(np.asarray(asked, dtype=np.float64), 0.0, 1.0)
        bins = binarize(xs, cfg.threshold) | keep
        keys = [b.tobytes() for b in bins]
        new: dict[bytes, np.ndarray] = {}
        for key, b in zip(keys, bins, strict=True):
            if key not in scores and key not in new:
                new[key] = b
        if new:
            rows = np.stack(list(new.values()))
            out = np.asarray(cost(rows), dtype=np.float64)
            if out.shape != (len(rows),):
                raise ValueError(
                    f"stage 1 cost returned shape {out.shape}, expected ({len(rows)},)"
                )
            n_calls += 1
            scores.update(zip(new.keys(), out.tolist(), strict=True))
        c = np.array([scores[key] for key in keys])
        f = c + cfg.w_dyn * xs.sum(axis=1)
        n_eval += len(xs)
        i = int(np.argmin(np.where(np.isfinite(f), f, np.inf)))
        trace.append(float(f[i]) if math.isfinite(f[i]) else math.inf)
        if f[i] < best_f:
            best_f, best_c, best_x = float(f[i]), float(c[i]), xs[i].copy()
        es.tell(asked, _rank_nonfinite_last(f).tolist())
        if es.stop():
            break
    return Stage1Result(
        omega_prior=binarize(best_x, cfg.threshold) | keep,
        omega_continuous=best_x,
        best_objective=best_f,
        best_cost=best_c,
        n_evaluations=n_eval,
        n_rollouts=len(scores),
        n_batched_calls=n_calls,
        generations=len(trace),
        trace=trace,
        wall_s=time.perf_counter() - t0,
    )


def _rank_nonfinite_last(f: np.ndarray) -> np.ndarray:
    # A rollout that blew up (NaN/inf) must rank below every finite candidate; CMA-ES itself
    # needs finite values for its bookkeeping, so it gets a value just above the worst finite.
    bad = ~np.isfinite(f)
    if not bad.any():
        return f
    finite = f[~bad]
    worst = float(finite.max()) if finite.size else 0.0
    out = f.copy()
    out[bad] = worst + abs(worst) + 1.0
    return out


# --------------------------------------------------------------------------------------------
# the real objective: c_plan of the dynamics' final prediction against the goal
# --------------------------------------------------------------------------------------------


def make_dynamics_cost(
    query: Query, dynamics: Dynamics, delta: float, batch_graphs: int = 0
) -> BatchedCost:
    """The batched stage-1 cost of one query: c_plan(prediction at omega, lifted; goal at 1^K).

    c_plan sums over vertices, so compared on each omega's own vertices a coarse graph would
    always score lower simply for having fewer of them, and CMA-ES would collapse everything
    whatever the accuracy. Every prediction is therefore lifted to the full-resolution vertex
    set (a collapsed segment moves rigidly with its representative, ``Resolution.lift``) and
    scored against the goal there with the eq. 1 mask: one scale for all resolutions, the
    paper's c_plan units, so w_dyn keeps its meaning. Only the final step is compared: the
    query stores s_G, not the true intermediate states, and s_G is what the planner must reach.
    """
    from qgmg.planning.cost import c_plan, moved_mask, vertex_goal_mask

    resolution = dynamics.resolution
    s1 = np.asarray(query.s1.pos[0], dtype=np.float32)
    moved = moved_mask(s1, query.sg.pos[0], delta)
    full = resolution.vertices(np.ones(resolution.n_segments, np.int8))
    mask = torch.from_numpy(vertex_goal_mask(moved, full))
    goal = torch.from_numpy(np.asarray(query.sg.pos[0], dtype=np.float32)[full])
    actions = torch.as_tensor(np.asarray(query.actions, dtype=np.float32))

    def cost(omegas: np.ndarray) -> np.ndarray:
        finals = dynamics.rollout_omegas(query.s1, omegas, actions, batch_graphs)
        out = np.empty(len(omegas))
        for i, (om, final) in enumerate(zip(omegas, finals, strict=True)):
            lifted = torch.from_numpy(resolution.lift(om, np.asarray(final), s1))
            out[i] = float(c_plan(lifted, mask, goal, mask))
        return out

    return cost


def stage1(
    query: Query, dynamics: Dynamics, cfg: Config, seed: int, keep: np.ndarray | None = None
) -> Stage1Result:
    """Stage 1 for one query: CMA-ES over omega, each generation one ``rollout_omegas`` call;
    ``keep``: segments held at full resolution throughout (``stage1.keep_contact``)."""
    cost = make_dynamics_cost(query, dynamics, cfg.plan.delta, cfg.stage1.batch_graphs)
    return cmaes_omega(cost, dynamics.resolution.n_segments, cfg.stage1, seed, keep)


def query_prior(
    query: Query, dynamics: Dynamics, tree: Tree, cfg: Config, run_seed: int
) -> Stage1Result:
    """Stage 1 as the pipeline runs it for one query: CMA-ES seeded from ``run_seed`` and the
    query id, the segment nearest the capsule kept where ``stage1.keep_contact`` asks."""
    keep = None
    if cfg.stage1.keep_contact:
        from qgmg.queries import contact_omega

        keep = contact_omega(tree, cfg, query.s1.pos[0], query.s1.ee_pos[0])
    return stage1(query, dynamics, cfg, STAGE1.seed(run_seed, query.query_id), keep)
