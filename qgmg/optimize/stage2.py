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

import dataclasses
import math
import time
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from qgmg.config import Stage2Config
from qgmg.graph import check_omega
from qgmg.seeds import STAGE2_CANDIDATES, STAGE2_MPC

if TYPE_CHECKING:
    from qgmg.planning.episode import EpisodeResult, EpisodeSpec
    from qgmg.queries import Query

EvaluateOmega = Callable[[np.ndarray], float]
"""Runs one closed-loop MPC episode at a (K,) int8 resolution; returns its task cost (m)."""


class Outcome(NamedTuple):
    """What stage 2 needs of one episode."""

    cost: float  # its final task cost (m)
    nothing_cost: float  # the query's do-nothing cost (m)
    planning_s: float = 0.0  # its planning time (s)


RunAsks = Callable[[list[tuple[int, np.ndarray, int]]], list[Outcome]]
"""Runs the episodes of (query index, omega, seed index) triples, all together; returns an
``Outcome`` (or a tuple of its fields) for each, in order."""

RunEpisodes = Callable[[list["EpisodeSpec"]], list["EpisodeResult"]]
"""Runs closed-loop episodes side by side (e.g. ``qgmg.workers.run_lockstep``); results in the
order of the specs."""

STOP_REASONS = (
    "grace",  # i_grace rejections in a row, at least one of them of an untried candidate
    "exhausted",  # i_grace rejections in a row, all repeats: no untried candidate within redraws
    "all_zero",  # omega* reached all zeros: nothing left to simplify
    "max_iterations",  # the cap of max_iterations iterations (repeats included)
    "infeasible",  # stopped after the prior by the caller: the query is no label
    "decided",  # evidence rule: every segment of the prior was kept or removed on evidence
    "budget",  # evidence rule: the stage2.max_episodes budget ran out, the rest kept
)
"""Why Algorithm 1 stopped (``Stage2Result.stop_reason``, the ``stage2.stop_reason`` column).
"exhausted" is only a finer label of a stop by grace: the run itself is the same. The paper's rule
stops by the first five, the evidence rule (``qgmg.optimize.evidence``) by "decided", "all_zero",
"budget" or "infeasible"."""


@dataclass(frozen=True)
class Stage2Step:
    """One iteration of Algorithm 1."""

    omega: np.ndarray  # (K,) int8 candidate omega^i that was evaluated
    cost: float  # c^i, its closed-loop task cost (inf when the episode failed)
    accepted: bool  # c^i <= c* + eps_tol, with c* as updated in this same iteration
    c_star: float  # c* after this iteration's update
    k_max: int  # K_max after this iteration's update
    reused: bool = False  # a repeat of an earlier candidate: its cost was reused, no episode run
    episodes: int = 1  # episodes behind ``cost`` (the paper's rule: R, the same for all)
    upper: float = math.nan  # evidence rule: the one-sided bound on mean(cand - ref) (m)


@dataclass
class Stage2Result:
    """Algorithm 1's output for one planning query."""

    omega_star: np.ndarray  # (K,) int8 the most simplified accepted resolution
    c_star: float  # best task cost seen over all candidates
    cost_star: float  # task cost of omega_star when it was accepted
    history: list[Stage2Step] = field(default_factory=list)
    n_mpc: int = 0  # closed-loop episodes run (Algorithm1: one per distinct candidate)
    stop_reason: str = ""  # one of STOP_REASONS
    wall_s: float = 0.0
    n_seeds: int = 1  # distinct MPPI seeds the query's episodes planned with


def as_cost(value: float) -> float:
    """A cost as comparisons may use it: NaN and inf alike are inf."""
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
        self.costs[self.candidate.tobytes()] = as_cost(cost)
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
class EpisodeRecord:
    """One closed-loop episode stage 2 ran for a query (a ``stage2_episodes`` row)."""

    omega: np.ndarray  # (K,) int8 the resolution it planned with
    seed_index: int  # which of the query's MPPI seeds (``mpc_seeds``) it planned with
    cost: float  # its final task cost (m; inf when it failed)
    planning_s: float  # its MPPI planning time (s; measured in lockstep, so shared)
    reference: bool  # an episode of the fixed reference (the prior), not of a candidate


@dataclass(frozen=True)
class Stage2Label:
    """Algorithm 1's outcome for one query, and whether it is a label at all."""

    result: Stage2Result
    feasible: bool  # MPC at the prior beat doing nothing by the margin (see ``feasibility``)
    reason: str | None  # why not, if not
    prior_cost: float  # the prior's mean closed-loop cost (m)
    nothing_cost: float  # the do-nothing reference of the query (m)
    episodes: tuple[EpisodeRecord, ...] = ()  # every episode run for it, in order
    seeds: tuple[int, ...] = ()  # the query's MPPI seeds, by seed index


def feasibility(prior_cost: float, nothing_cost: float, cfg: Stage2Config) -> str | None:
    """Why a query is no label (None if it is one): MPC at the prior must end at least
    ``progress_margin`` below standing still. Where no plan beats doing nothing, every
    reduction "keeps" the cost and omega* would slide to all zeros: a label of nothing."""
    if not cfg.require_progress:
        return None
    c = as_cost(prior_cost)
    if c <= nothing_cost - cfg.progress_margin:
        return None
    return (
        f"infeasible: MPC at the prior ends at {c:.4f} m, not {cfg.progress_margin:.4f} m below "
        f"the do-nothing cost {nothing_cost:.4f} m"
    )


class PaperSearch:
    """The paper's rule (``Algorithm1``) as episode asks: each candidate's R episodes on the
    query's seeds 0..R-1, its cost their mean."""

    def __init__(self, omega_prior: np.ndarray, cfg: Stage2Config, seed: int) -> None:
        self.algo, self.r = Algorithm1(omega_prior, cfg, seed), int(cfg.repeats)

    def ask(self) -> list[tuple[np.ndarray, int]] | None:
        """The next candidate's R episodes, or None when stopped."""
        cand = self.algo.ask()
        return None if cand is None else [(cand, r) for r in range(self.r)]

    def tell(self, costs: list[float]) -> None:
        """The R costs of the last ask."""
        self.algo.tell(float(np.mean(costs)))

    def stop(self, reason: str) -> None:
        """End early (see ``Algorithm1.stop``)."""
        self.algo.stop(reason)

    def result(self) -> Stage2Result:
        """``Algorithm1.result`` with every candidate's R episodes counted."""
        res = self.algo.result()
        return dataclasses.replace(res, n_mpc=res.n_mpc * self.r, n_seeds=self.r)


def make_search(prior: np.ndarray, cfg: Stage2Config, seed: int, order: np.ndarray | None):
    """The search ``cfg.rule`` names for one query: ``PaperSearch`` or ``EvidenceSearch``
    (which needs the removal ``order``; None tries the segments in a random order drawn from
    ``seed``)."""
    if cfg.rule == "paper":
        return PaperSearch(prior, cfg, seed)
    from qgmg.optimize.evidence import EvidenceSearch  # evidence builds on this module

    if order is None:
        order = np.random.default_rng(seed).permutation(np.asarray(prior).size)
    return EvidenceSearch(prior, order, cfg)


def stage2_queries(
    run_asks: RunAsks,
    priors: list[np.ndarray],
    cfg: Stage2Config,
    seeds: list[int],
    orders: list[np.ndarray] | None = None,
    round_episodes: int | None = None,
) -> list[Stage2Label]:
    """Stage 2 for many queries side by side: each round asks every running query's search
    (``make_search``) for the episodes it needs next and runs all of them in one ``run_asks``
    call. With ``round_episodes``, a query's search starts only once the round has room for
    it, so a round stays about that full while the queries ahead of it finish (continuous
    batching: the evidence rule's searches end at very different rounds); None starts all at
    once. Each query's decisions stay sequential; its result does not depend on the others
    (its candidates and seeds are its own). A query whose prior is infeasible stops after the
    prior's first episodes. Every episode is kept in its label's ``episodes``."""
    orders = orders if orders is not None else [None] * len(priors)
    if round_episodes is not None and round_episodes < 1:
        raise ValueError(f"stage2: round_episodes must be >= 1 or None, got {round_episodes}")
    room = len(priors) * max(1, seeds_needed(cfg)) if round_episodes is None else round_episodes
    searches: list[Any] = [None] * len(priors)
    first: dict[int, tuple[float, float]] = {}
    reasons: dict[int, str | None] = {}
    kept: list[list[EpisodeRecord]] = [[] for _ in priors]
    waiting, running = list(range(len(priors))), []
    while True:
        asks = [(i, a) for i in running if (a := searches[i].ask()) is not None]
        n = sum(len(a) for _i, a in asks)
        while waiting and (n < room or not asks):  # admit the next query while there is room
            i = waiting.pop(0)
            searches[i] = make_search(priors[i], cfg, seeds[i], orders[i])
            if (a := searches[i].ask()) is not None:
                asks.append((i, a))
                n += len(a)
        running = [i for i, _a in asks]
        if not asks:
            break
        flat = [(i, omega, r) for i, a in asks for omega, r in a]
        outcomes = [Outcome(*o) for o in run_asks(flat)]
        if len(outcomes) != len(flat):
            raise ValueError(f"stage2: {len(flat)} episodes asked, {len(outcomes)} returned")
        at = 0
        for i, a in asks:
            mine = outcomes[at : at + len(a)]
            at += len(a)
            prior = np.asarray(priors[i])
            kept[i] += [
                EpisodeRecord(
                    np.asarray(om, np.int8),
                    int(r),
                    as_cost(o.cost),
                    float(o.planning_s),
                    bool(np.array_equal(om, prior)),
                )
                for (om, r), o in zip(a, mine, strict=True)
            ]
            searches[i].tell([o.cost for o in mine])
            if i not in first:  # the prior's first episodes: is this query a label at all?
                first[i] = (float(np.mean([o.cost for o in mine])), float(mine[0].nothing_cost))
                reasons[i] = feasibility(first[i][0], first[i][1], cfg)
                if reasons[i] is not None:
                    searches[i].stop("infeasible")
    labels = []
    for i, s in enumerate(searches):
        ref = [e.cost for e in kept[i] if e.reference]
        labels.append(
            Stage2Label(
                s.result(),
                reasons[i] is None,
                reasons[i],
                float(np.mean(ref)),
                first[i][1],
                tuple(kept[i]),
            )
        )
    return labels


def mpc_seeds(run_seed: int, query_id: str, repeats: int) -> list[int]:
    """The ``repeats`` MPPI seeds every candidate of a query may plan with, by seed index."""
    # Common random numbers: every candidate of a query plans with the same MPPI seeds, so
    # their costs differ by the resolution and not by the draw. (Seed 0 is the one a single
    # episode per candidate always used.)
    return [STAGE2_MPC.seed(run_seed, query_id)] + [
        STAGE2_MPC.seed(run_seed, query_id, r) for r in range(1, repeats)
    ]


def seeds_needed(cfg: Stage2Config) -> int:
    """How many MPPI seeds a query's episodes may plan with under ``cfg.rule``."""
    return int(cfg.repeats if cfg.rule == "paper" else cfg.r_max)


def episodes_per_round(cfg: Stage2Config) -> int:
    """The episodes a query asks for in one round at first: R (paper) or r0 (evidence); a
    worker's group of queries is sized by it."""
    return int(cfg.repeats if cfg.rule == "paper" else cfg.r0)


def item_size(cfg: Stage2Config, lockstep_episodes: int, batches: int) -> int:
    """Queries per stage-2 work item: ``batches`` lockstep batches' worth of first rounds. A
    worker keeps its rounds full from the item's queries (``stage2_queries``), so an item of
    several batches keeps the lockstep full until its last queries' long searches."""
    return max(1, batches * lockstep_episodes // episodes_per_round(cfg))


def episode_runner(
    run_episodes: RunEpisodes, queries: list[Query], mpc: list[list[int]]
) -> RunAsks:
    """``stage2_queries``' episode call: each asked (query index, omega, seed index) runs as one
    closed-loop episode on that query's seed, all of them in one ``run_episodes`` call."""
    from qgmg.planning.episode import EpisodeSpec

    def run_asks(asks: list[tuple[int, np.ndarray, int]]) -> list[Outcome]:
        specs = [EpisodeSpec(queries[i].s1, queries[i].sg, om, seed=mpc[i][r]) for i, om, r in asks]
        return [Outcome(e.final_cost, e.nothing_cost, e.planning_s) for e in run_episodes(specs)]

    return run_asks


def label_queries(
    run_episodes: RunEpisodes,
    queries: list[Query],
    priors: list[np.ndarray],
    cfg: Stage2Config,
    run_seed: int,
    orders: list[np.ndarray] | None = None,
    round_episodes: int | None = None,
) -> list[Stage2Label]:
    """Stage 2 as the pipeline runs it: the search of ``cfg.rule`` for ``queries`` from their
    stage-1 ``priors``, side by side (``stage2_queries``), every episode on one of the query's
    common MPPI seeds and candidates drawn from the query's own seed, both derived from
    ``run_seed`` and the query id; ``orders`` are the evidence rule's removal orders (see
    ``qgmg.queries.removal_order``); ``round_episodes`` is how full a round is kept
    (``stage2_queries``). Nothing stored."""
    ids = [q.query_id for q in queries]
    mpc = [mpc_seeds(run_seed, q, seeds_needed(cfg)) for q in ids]
    labels = stage2_queries(
        episode_runner(run_episodes, queries, mpc),
        priors,
        cfg,
        [STAGE2_CANDIDATES.seed(run_seed, q) for q in ids],
        orders,
        round_episodes,
    )
    return [dataclasses.replace(lab, seeds=tuple(m)) for lab, m in zip(labels, mpc, strict=True)]
