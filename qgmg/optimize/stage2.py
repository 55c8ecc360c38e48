"""Stage 2: closed-loop simplification, the paper's Algorithm 1.

Starting from stage 1's prior, each iteration runs one closed-loop MPC episode at a candidate
resolution and accepts it when its task cost is within eps_tol of the best cost seen; the next
candidate zeroes up to K_max random full-resolution segments of the accepted resolution. The
episode is deterministic for a given resolution (the caller plans every candidate with the same
MPPI noise), so a candidate drawn again reuses its measured cost instead of rerunning it. The
paper writes the while condition inverted; it is run here as "while omega* changed within the last
I_grace iterations and |omega*|_1 > 0" (plus a cap of max_iterations episodes).

The episode itself is the caller's ``evaluate_omega`` closure, so the algorithm can be tested
against a synthetic cost and run against the real MPC episode unchanged. ``label_queries`` is stage
2 as the pipeline runs it: the common-random-number MPPI seeds, each candidate's cost the mean over
R episodes, the do-nothing reference and the feasibility test, around any episode runner (the
worker's lockstep, or a benchmark's).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from qgmg.config import Stage2Config
from qgmg.graph import check_omega
from qgmg.seeds import derive

if TYPE_CHECKING:
    from qgmg.planning.episode import EpisodeResult, EpisodeSpec
    from qgmg.queries import Query

EvaluateOmega = Callable[[np.ndarray], float]
"""Runs one closed-loop MPC episode at a (K,) int8 resolution; returns its task cost (m)."""

RunCandidates = Callable[[list[tuple[int, np.ndarray]]], list[tuple[float, float]]]
"""Runs the episodes of (query index, candidate omega) pairs, all together; returns for each its
(task cost, do-nothing cost): the cost the mean over the query's R seeds (m)."""

RunEpisodes = Callable[[list["EpisodeSpec"]], list["EpisodeResult"]]
"""Runs closed-loop episodes side by side (e.g. ``qgmg.workers.run_lockstep``); results in the
order of the specs."""

STOP_REASONS = (
    "grace",  # i_grace rejections in a row, at least one of them of an untried candidate
    "exhausted",  # i_grace rejections in a row, all repeats: no untried candidate within redraws
    "all_zero",  # omega* reached all zeros: nothing left to simplify
    "max_iterations",  # the cap of max_iterations iterations (repeats included)
    "infeasible",  # stopped after the prior by the caller: the query is no label
)
"""Why Algorithm 1 stopped (``Stage2Result.stop_reason``, the ``stage2.stop_reason`` column).
"exhausted" is only a finer label of a stop by grace: the run itself is the same."""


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


class Algorithm1:
    """Algorithm 1 for one query as a state machine: ``ask`` the next candidate that needs a
    closed-loop episode, ``tell`` its cost, until ``ask`` returns None; then ``result``.

    ``stage2`` drives it with one evaluation call per candidate; lockstep stage 2 drives many
    queries' machines side by side, every candidate's episodes of every query run together.
    The prior itself is always evaluated first (so c* is a measured cost even for an all-zero
    prior). Candidates are drawn by ``propose`` from a numpy Generator seeded by ``seed``; a
    candidate drawn again reuses its measured cost without being asked for.
    """

    def __init__(self, omega_prior: np.ndarray, cfg: Stage2Config, seed: int) -> None:
        prior = np.asarray(omega_prior)
        if prior.ndim != 1 or prior.size == 0:
            raise ValueError(
                f"stage2: omega_prior must be a (K,) 0/1 vector, got shape {prior.shape}"
            )
        prior = check_omega(prior, prior.size)
        if not cfg.k_max_min <= cfg.k_max0 <= cfg.k_max_max:
            raise ValueError(
                f"stage2: need k_max_min <= k_max0 <= k_max_max, got "
                f"{cfg.k_max_min}, {cfg.k_max0}, {cfg.k_max_max}"
            )
        self.cfg = cfg
        self.t0 = time.perf_counter()
        self.rng = np.random.default_rng(seed)
        self.omega_star = prior.copy()
        self.candidate: np.ndarray | None = prior.copy()
        self.k_max = int(cfg.k_max0)
        self.c_star = self.cost_star = math.inf
        self.rejections = 0  # iterations in a row without a change of omega*
        self.costs: dict[bytes, float] = {}  # every candidate evaluated so far, by its bytes
        self.history: list[Stage2Step] = []
        self.stop_reason = ""

    def ask(self) -> np.ndarray | None:
        """The next candidate to run episodes for, or None when the algorithm has stopped."""
        while self.candidate is not None and self.candidate.tobytes() in self.costs:
            self._step(reused=True)  # a repeat: its cost is known, no episode needed
        return None if self.candidate is None else self.candidate.copy()

    def tell(self, cost: float) -> None:
        """The closed-loop cost of the candidate ``ask`` returned."""
        if self.candidate is None:
            raise ValueError("stage2: tell() after the algorithm stopped")
        self.costs[self.candidate.tobytes()] = _as_cost(cost)
        self._step(reused=False)

    def _step(self, reused: bool) -> None:
        cfg, candidate = self.cfg, self.candidate
        cost = self.costs[candidate.tobytes()]
        if not self.history or cost < self.c_star:
            self.c_star = cost
        # The first candidate (the prior) is accepted by definition (c^1 = c*). Later ones must
        # also be finite: with every episode failed so far, c* = inf would accept anything.
        accepted = not self.history or (math.isfinite(cost) and cost <= self.c_star + cfg.eps_tol)
        if accepted:
            # Every candidate after the first is a strict reduction of omega*, so an acceptance
            # always changes omega* (the first one re-accepts the prior and starts the count).
            self.omega_star, self.cost_star = candidate, cost
            self.k_max = min(self.k_max + 1, cfg.k_max_max)
            self.rejections = 0
        else:
            self.k_max = max(self.k_max - 1, cfg.k_max_min)
            self.rejections += 1
        self.history.append(
            Stage2Step(candidate.copy(), cost, bool(accepted), self.c_star, self.k_max, reused)
        )
        if not self.omega_star.any():
            self.stop_reason = "all_zero"
        elif self.rejections >= cfg.i_grace:
            # The rejections that ended it were all repeats (propose found no untried candidate
            # within its redraws): "exhausted". A label only; the stop is the grace rule's.
            streak = self.history[-self.rejections :]
            self.stop_reason = "exhausted" if all(s.reused for s in streak) else "grace"
        elif len(self.history) >= cfg.max_iterations:
            self.stop_reason = "max_iterations"
        else:
            self.candidate = propose(
                self.omega_star, self.k_max, self.rng, self.costs.keys(), cfg.redraws
            )
            return
        self.candidate = None

    def stop(self, reason: str) -> None:
        """End early (e.g. the query turned out infeasible): ``result`` keeps what was seen."""
        self.stop_reason = reason
        self.candidate = None

    def result(self) -> Stage2Result:
        """The outcome once ``ask`` has returned None."""
        if self.candidate is not None:
            raise ValueError("stage2: result() before the algorithm stopped")
        return Stage2Result(
            omega_star=self.omega_star.copy(),
            c_star=self.c_star,
            cost_star=self.cost_star,
            history=list(self.history),
            n_mpc=len(self.costs),
            stop_reason=self.stop_reason,
            wall_s=time.perf_counter() - self.t0,
        )


def stage2(
    evaluate_omega: EvaluateOmega,
    omega_prior: np.ndarray,
    cfg: Stage2Config,
    seed: int,
) -> Stage2Result:
    """Algorithm 1 from ``omega_prior``; one ``evaluate_omega`` call (MPC episode) per distinct
    candidate (see ``Algorithm1``)."""
    algo = Algorithm1(omega_prior, cfg, seed)
    while (candidate := algo.ask()) is not None:
        algo.tell(evaluate_omega(candidate))
    return algo.result()


@dataclass(frozen=True)
class Stage2Label:
    """Algorithm 1's outcome for one query, and whether it is a label at all."""

    result: Stage2Result
    feasible: bool  # MPC at the prior beat doing nothing by the margin (see ``feasibility``)
    reason: str | None  # why not, if not
    prior_cost: float  # the prior's mean closed-loop cost (m)
    nothing_cost: float  # the do-nothing reference of the query (m)


def feasibility(prior_cost: float, nothing_cost: float, cfg: Stage2Config) -> str | None:
    """Why a query is no label (None if it is one): MPC at the prior must end at least
    ``progress_margin`` below standing still. Where no plan beats doing nothing, every
    reduction "keeps" the cost and omega* would slide to all zeros: a label of nothing."""
    if not cfg.require_progress:
        return None
    c = _as_cost(prior_cost)
    if c <= nothing_cost - cfg.progress_margin:
        return None
    return (
        f"infeasible: MPC at the prior ends at {c:.4f} m, not {cfg.progress_margin:.4f} m below "
        f"the do-nothing cost {nothing_cost:.4f} m"
    )


def stage2_queries(
    run_candidates: RunCandidates, priors: list[np.ndarray], cfg: Stage2Config, seeds: list[int]
) -> list[Stage2Label]:
    """Algorithm 1 for many queries side by side: each round asks every running query for its
    next candidate and runs all of their episodes in one ``run_candidates`` call. Each query's
    iterations stay sequential; its result does not depend on the others (its candidates are
    drawn from its own ``seeds[i]``). A query whose prior is infeasible stops after the prior."""
    algos = [Algorithm1(prior, cfg, seed) for prior, seed in zip(priors, seeds, strict=True)]
    first: dict[int, tuple[float, float]] = {}
    reasons: dict[int, str | None] = {}
    while asks := [(i, c) for i, a in enumerate(algos) if (c := a.ask()) is not None]:
        for (i, _c), (cost, nothing) in zip(asks, run_candidates(asks), strict=True):
            algos[i].tell(cost)
            if i not in first:  # the prior: is this query a label at all?
                first[i] = (cost, nothing)
                reasons[i] = feasibility(cost, nothing, cfg)
                if reasons[i] is not None:
                    algos[i].stop("infeasible")
    return [
        Stage2Label(a.result(), reasons[i] is None, reasons[i], *first[i])
        for i, a in enumerate(algos)
    ]


def mpc_seeds(run_seed: int, query_id: str, repeats: int) -> list[int]:
    """The ``repeats`` (R) MPPI seeds every candidate of a query plans with."""
    # Common random numbers: every candidate of a query plans with the same R MPPI seeds, so
    # their costs differ by the resolution and not by the draw. (Seed 0 is the one a single
    # episode per candidate always used.)
    return [derive(run_seed, "stage2-mpc", query_id)] + [
        derive(run_seed, "stage2-mpc", query_id, r) for r in range(1, repeats)
    ]


def candidate_runner(
    run_episodes: RunEpisodes, queries: list[Query], mpc: list[list[int]], repeats: int
) -> RunCandidates:
    """``stage2_queries``' episode call: each asked (query index, omega) runs as ``repeats``
    closed-loop episodes, one per seed of ``mpc[i]``, all asks' episodes in one
    ``run_episodes`` call; a candidate's cost is the mean over its episodes, its do-nothing cost
    that of the query (the same in each of them)."""
    from qgmg.planning.episode import EpisodeSpec

    def run_candidates(asks: list[tuple[int, np.ndarray]]) -> list[tuple[float, float]]:
        specs = [
            EpisodeSpec(queries[i].s1, queries[i].sg, omega, seed=s)
            for i, omega in asks
            for s in mpc[i]
        ]
        eps = run_episodes(specs)
        r = repeats
        return [
            (
                float(np.mean([e.final_cost for e in eps[j * r : (j + 1) * r]])),
                eps[j * r].nothing_cost,
            )
            for j in range(len(asks))
        ]

    return run_candidates


def label_queries(
    run_episodes: RunEpisodes,
    queries: list[Query],
    priors: list[np.ndarray],
    cfg: Stage2Config,
    run_seed: int,
) -> list[Stage2Label]:
    """Stage 2 as the pipeline runs it: Algorithm 1 for ``queries`` from their stage-1
    ``priors``, side by side (``stage2_queries``), with R = ``cfg.repeats`` episodes per candidate
    on the query's common MPPI seeds and candidates drawn from the query's own seed, both derived
    from ``run_seed`` and the query id; nothing stored."""
    ids = [q.query_id for q in queries]
    mpc = [mpc_seeds(run_seed, q, cfg.repeats) for q in ids]
    run_candidates = candidate_runner(run_episodes, queries, mpc, cfg.repeats)
    return stage2_queries(run_candidates, priors, cfg, [derive(run_seed, "stage2", q) for q in ids])
