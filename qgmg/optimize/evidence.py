"""Stage 2 decided by evidence: a fixed reference, paired episodes, an ordered search.

Algorithm 1 (``qgmg.optimize.stage2``) judges each candidate by one episode against the lowest
cost seen so far, a minimum of noisy costs; one episode's noise is as wide as eps_tol, so its
labels are partly luck. Here:

- the **reference** is the prior itself, planned on the query's MPPI seeds 0, 1, ...; a
  candidate plans on the same seeds (common random numbers), so each seed gives one paired
  difference d_r = c_cand(r) - c_ref(r);
- a candidate is **accepted** when the one-sided upper bound on mean(d) is within ``eps_tol``
  and **rejected** when the lower bound is above it (``qgmg.optimize.sequential``). Episodes
  are added ``r_step`` at a time from ``r0`` while the decision is open, up to ``r_max``, where
  an open decision is a rejection; the reference grows with the candidates that need it;
- every candidate is compared with the reference, never with the current omega*, so accepted
  removals do not add up: the label itself is what was shown to be within eps_tol;
- the **search is ordered**: the prior's segments are tried for removal least important first
  (the caller's order, e.g. ``qgmg.queries.removal_order``), in groups of ``k_max0`` that grow
  by one on an acceptance (to ``k_max_max``) and halve on a rejection; a single segment whose
  removal is rejected is kept for good. The search ends when every segment of the prior is
  decided ("decided"), at all zeros ("all_zero"), or at the ``max_episodes`` budget ("budget").
"""

from __future__ import annotations

import math
import time

import numpy as np

from qgmg.config import Stage2Config
from qgmg.graph import check_omega
from qgmg.optimize.sequential import ACCEPT, REJECT, decide, paired_bound
from qgmg.optimize.stage2 import Stage2Result, Stage2Step, as_cost

EpisodeAsk = tuple[np.ndarray, int]
"""One episode a search wants: (omega, index of the query's MPPI seed)."""


def check_evidence_config(cfg: Stage2Config) -> None:
    """The evidence rule's settings must describe a test that can decide."""
    if not 2 <= cfg.r0 <= cfg.r_max:
        raise ValueError(f"stage2: need 2 <= r0 <= r_max, got r0={cfg.r0}, r_max={cfg.r_max}")
    if not 0.5 <= cfg.confidence < 1.0:
        raise ValueError(f"stage2: confidence must be in [0.5, 1), got {cfg.confidence}")
    if not 1 <= cfg.k_max0 <= cfg.k_max_max:
        raise ValueError(
            f"stage2: need 1 <= k_max0 <= k_max_max, got {cfg.k_max0}, {cfg.k_max_max}"
        )


class EvidenceSearch:
    """The evidence rule for one query as a state machine: ``ask`` the episodes it needs next,
    ``tell`` their costs in the same order, until ``ask`` returns None; then ``result``."""

    def __init__(self, omega_prior: np.ndarray, order: np.ndarray, cfg: Stage2Config) -> None:
        prior = np.asarray(omega_prior)
        if prior.ndim != 1 or prior.size == 0:
            raise ValueError(
                f"stage2: omega_prior must be a (K,) 0/1 vector, got shape {prior.shape}"
            )
        self.prior = check_omega(prior, prior.size).astype(np.int8)
        order = [int(k) for k in np.asarray(order).reshape(-1)]
        if sorted(order) != list(range(prior.size)):
            raise ValueError(
                f"stage2: the removal order must be a permutation of the K={prior.size} "
                f"segments, got {order}"
            )
        check_evidence_config(cfg)
        self.cfg = cfg
        self.t0 = time.perf_counter()
        self.omega_star = self.prior.copy()
        self.pending = [k for k in order if self.prior[k]]  # undecided, least important first
        self.group = int(cfg.k_max0)
        self.ref: list[float] = []  # the reference's cost on seed r, r = 0, 1, ...
        self.star_costs: list[float] = []  # omega*'s costs as accepted (the reference's first)
        self.cand: np.ndarray | None = None
        self.cand_removed: list[int] = []
        self.cand_costs: list[float] = []
        self.asked: list[EpisodeAsk] = []
        self.roles: list[bool] = []  # per asked episode: the reference's (True) or the candidate's
        self.history: list[Stage2Step] = []
        self.rejected: set[bytes] = set()  # candidates rejected so far, by their bytes
        self.n_episodes = 0
        self.stop_reason = ""
        self.done = False

    # ------------------------------------------------------------------ the machine

    def ask(self) -> list[EpisodeAsk] | None:
        """The episodes to run next, or None when the search has stopped."""
        if self.done:
            return None
        if not self.ref:  # the reference first: it is also the query's feasibility test
            self.asked = [(self.prior.copy(), r) for r in range(self.cfg.r0)]
            self.roles = [True] * len(self.asked)
            return list(self.asked)
        if self.cand is None and not self._next_candidate():
            return None
        n = len(self.cand_costs)
        want = range(n, min(n + (self.cfg.r0 if n == 0 else self.cfg.r_step), self.cfg.r_max))
        # The reference grows with the candidate that needs it: every candidate episode pairs
        # with the reference's episode on the same seed.
        grow = [(self.prior.copy(), r) for r in want if r >= len(self.ref)]
        self.asked = grow + [(self.cand.copy(), r) for r in want]
        self.roles = [True] * len(grow) + [False] * len(want)
        return list(self.asked)

    def tell(self, costs: list[float]) -> None:
        """The costs (m) of the episodes the last ``ask`` returned, in its order."""
        if self.done or len(costs) != len(self.asked):
            raise ValueError(
                f"stage2: tell() needs {len(self.asked)} costs for the episodes asked, "
                f"got {len(costs)}" + (" after the search stopped" if self.done else "")
            )
        self.n_episodes += len(costs)
        for is_ref, c in zip(self.roles, costs, strict=True):
            (self.ref if is_ref else self.cand_costs).append(as_cost(c))
        self.asked, self.roles = [], []
        if self.cand is None:  # the reference's first episodes: omega* is the prior
            self.star_costs = list(self.ref)
            mean = self._mean(self.ref)
            self.history.append(
                Stage2Step(self.prior.copy(), mean, True, mean, self.group, episodes=len(self.ref))
            )
            self._check_budget()
            return
        self._judge()

    def _judge(self) -> None:
        cfg, n = self.cfg, len(self.cand_costs)
        cand, ref = np.asarray(self.cand_costs), np.asarray(self.ref[:n])
        ok = np.isfinite(ref)  # a reference episode that failed pairs with nothing
        if not np.all(np.isfinite(cand)):
            verdict, upper = REJECT, math.inf  # a failed episode at the candidate: no label
        elif ok.sum() < 2:
            verdict, upper = (REJECT if n >= cfg.r_max else None), math.inf
        else:
            bound = paired_bound(cand[ok] - ref[ok], cfg.confidence, cfg.sd_floor)
            verdict, upper = decide(bound, cfg.eps_tol, final=n >= cfg.r_max), bound.upper
        if verdict is None:
            self._check_budget()
            return
        accepted = verdict == ACCEPT
        g = len(self.cand_removed)
        if accepted:
            self.omega_star, self.star_costs = self.cand.copy(), list(self.cand_costs)
            self.pending = self.pending[g:]
            self.group = min(g + 1, cfg.k_max_max)
        else:
            self.rejected.add(self.cand.tobytes())
            if g == 1:
                self.pending = self.pending[1:]  # this segment is needed: kept for good
            else:
                self.group = max(g // 2, 1)  # retry the first half of the same segments
        self.history.append(
            Stage2Step(
                self.cand.copy(),
                self._mean(self.cand_costs),
                accepted,
                self._mean(self.ref),
                self.group,
                episodes=n,
                upper=upper,
            )
        )
        self.cand, self.cand_removed, self.cand_costs = None, [], []
        self._check_budget()

    def _next_candidate(self) -> bool:
        """Form the next candidate, or stop; False when stopped."""
        if not self.omega_star.any():
            return self._stop("all_zero")
        if not self.pending:
            return self._stop("decided")
        if self.done:
            return False
        while True:
            g = min(self.group, len(self.pending))
            removed = self.pending[:g]
            cand = self.omega_star.copy()
            cand[removed] = 0
            if cand.tobytes() not in self.rejected:
                break
            # Rejected before (a group's half can be a group tried earlier): its verdict stands,
            # without episodes.
            if g == 1:
                self.pending = self.pending[1:]
                if not self.pending:
                    return self._stop("decided")
            else:
                self.group = max(g // 2, 1)
        self.cand, self.cand_removed, self.cand_costs = cand, removed, []
        return True

    def _check_budget(self) -> None:
        # The budget is checked between decisions' batches; a candidate still open at the
        # budget is dropped undecided (its segments stay at full resolution).
        if self.n_episodes >= self.cfg.max_episodes and not self.done:
            self.cand = None
            self._stop("budget")

    def _stop(self, reason: str) -> bool:
        self.stop_reason, self.done, self.cand = reason, True, None
        return False

    def stop(self, reason: str) -> None:
        """End early (e.g. the query turned out infeasible): ``result`` keeps what was seen."""
        self._stop(reason)

    @staticmethod
    def _mean(costs: list[float]) -> float:
        return float(np.mean(costs)) if costs else math.inf

    def result(self) -> Stage2Result:
        """The outcome once ``ask`` has returned None."""
        if not self.done:
            raise ValueError("stage2: result() before the search stopped")
        return Stage2Result(
            omega_star=self.omega_star.copy(),
            c_star=self._mean(self.star_costs),
            cost_star=self._mean(self.star_costs),
            history=list(self.history),
            n_mpc=self.n_episodes,
            stop_reason=self.stop_reason,
            wall_s=time.perf_counter() - self.t0,
            n_seeds=len(self.ref),
        )
