"""Stage 2: closed-loop simplification, the paper's Algorithm 1.

Starting from stage 1's prior, each iteration runs one closed-loop MPC episode at a candidate
resolution and accepts it when its task cost is within eps_tol of the best cost seen; the next
candidate zeroes up to K_max random full-resolution segments of the accepted resolution. The
episode is deterministic for a given resolution (the caller plans every candidate with the same
MPPI noise), so a candidate drawn again reuses its measured cost instead of rerunning it. The
paper writes the while condition inverted; it is run here as "while omega* changed within the last
I_grace iterations and |omega*|_1 > 0" (plus a cap of max_iterations episodes).

The episode itself is the caller's ``evaluate_omega`` closure, so the algorithm can be tested
against a synthetic cost and run against the real MPC episode unchanged.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Collection
from dataclasses import dataclass, field

import numpy as np

from qgmg.config import Stage2Config
from qgmg.graph import check_omega

EvaluateOmega = Callable[[np.ndarray], float]
"""Runs one closed-loop MPC episode at a (K,) int8 resolution; returns its task cost (m)."""

STOP_REASONS = ("grace", "all_zero", "max_iterations")


@dataclass(frozen=True)
class Stage2Step:
    """One iteration of Algorithm 1."""

    omega: np.ndarray  # (K,) int8 candidate omega^i that was evaluated
    cost: float  # c^i, its closed-loop task cost (inf when the episode failed)
    accepted: bool  # c^i <= c* + eps_tol, with c* as updated in this same iteration
    c_star: float  # c* after this iteration's update
    k_max: int  # K_max after this iteration's update
    reused: bool = False  # a repeat of an earlier candidate: its cost was reused, no episode run


@dataclass
class Stage2Result:
    """Algorithm 1's output for one planning query."""

    omega_star: np.ndarray  # (K,) int8 the most simplified accepted resolution
    c_star: float  # best task cost seen over all candidates
    cost_star: float  # task cost of omega_star when it was accepted
    history: list[Stage2Step] = field(default_factory=list)
    n_mpc: int = 0  # closed-loop episodes run (len(history) less the reused repeats)
    stop_reason: str = ""  # one of STOP_REASONS
    wall_s: float = 0.0


def _as_cost(value: float) -> float:
    # NaN (e.g. an episode whose world went unstable) must lose every comparison the same way
    # inf does; comparisons with NaN are all False and would silently pass through c* updates.
    c = float(value)
    return c if math.isfinite(c) else math.inf


def propose(
    omega_star: np.ndarray,
    k_max: int,
    rng: np.random.Generator,
    tried: Collection[bytes] | None = None,
    redraws: int = 0,
) -> np.ndarray:
    """omega* with k ~ U{1..min(K_max, |omega*|_1)} of its ones set to 0, uniformly chosen.

    With ``tried``, up to ``redraws`` further draws are made to avoid a candidate already
    evaluated; if every draw was tried before, the last one is returned anyway.
    """
    ones = np.flatnonzero(omega_star)
    if ones.size == 0:
        raise ValueError("propose: omega* is all zeros; there is nothing left to simplify")
    if k_max < 1:
        raise ValueError(f"propose: k_max must be >= 1, got {k_max}")
    n_max = min(int(k_max), int(ones.size))
    cand = omega_star
    for _ in range(int(redraws) + 1):
        k = int(rng.integers(1, n_max + 1))
        cand = omega_star.copy()
        cand[rng.choice(ones, size=k, replace=False)] = 0
        if tried is None or cand.tobytes() not in tried:
            break
    return cand


def stage2(
    evaluate_omega: EvaluateOmega,
    omega_prior: np.ndarray,
    cfg: Stage2Config,
    seed: int,
) -> Stage2Result:
    """Algorithm 1 from ``omega_prior``; one ``evaluate_omega`` call (MPC episode) per iteration.

    The prior itself is always evaluated first (so c* is a measured cost even for an all-zero
    prior). Candidates are drawn by ``propose`` from a numpy Generator seeded by ``seed``.
    """
    prior = np.asarray(omega_prior)
    if prior.ndim != 1 or prior.size == 0:
        raise ValueError(f"stage2: omega_prior must be a (K,) 0/1 vector, got shape {prior.shape}")
    prior = check_omega(prior, prior.size)
    if not cfg.k_max_min <= cfg.k_max0 <= cfg.k_max_max:
        raise ValueError(
            f"stage2: need k_max_min <= k_max0 <= k_max_max, got "
            f"{cfg.k_max_min}, {cfg.k_max0}, {cfg.k_max_max}"
        )
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    omega_star = prior.copy()
    candidate = prior.copy()
    k_max = int(cfg.k_max0)
    c_star = cost_star = math.inf
    rejections = 0  # iterations in a row without a change of omega*
    costs: dict[bytes, float] = {}  # every candidate evaluated so far, by its bytes
    history: list[Stage2Step] = []
    while True:
        key = candidate.tobytes()
        reused = key in costs
        if not reused:
            costs[key] = _as_cost(evaluate_omega(candidate.copy()))
        cost = costs[key]
        if not history or cost < c_star:
            c_star = cost
        # The first candidate (the prior) is accepted by definition (c^1 = c*). Later ones must
        # also be finite: with every episode failed so far, c* = inf would accept anything.
        accepted = not history or (math.isfinite(cost) and cost <= c_star + cfg.eps_tol)
        if accepted:
            # Every candidate after the first is a strict reduction of omega*, so an acceptance
            # always changes omega* (the first one re-accepts the prior and starts the count).
            omega_star, cost_star = candidate, cost
            k_max = min(k_max + 1, cfg.k_max_max)
            rejections = 0
        else:
            k_max = max(k_max - 1, cfg.k_max_min)
            rejections += 1
        history.append(Stage2Step(candidate.copy(), cost, bool(accepted), c_star, k_max, reused))
        if not omega_star.any():
            reason = "all_zero"
        elif rejections >= cfg.i_grace:
            reason = "grace"
        elif len(history) >= cfg.max_iterations:
            reason = "max_iterations"
        else:
            candidate = propose(omega_star, k_max, rng, costs.keys(), cfg.redraws)
            continue
        break
    return Stage2Result(
        omega_star=omega_star.copy(),
        c_star=c_star,
        cost_star=cost_star,
        history=history,
        n_mpc=len(costs),
        stop_reason=reason,
        wall_s=time.perf_counter() - t0,
    )
