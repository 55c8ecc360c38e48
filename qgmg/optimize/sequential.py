"""A paired sequential test: is a candidate's cost within a tolerance of a reference's?

Stage 2's evidence rule judges a simplification by the paired differences d_r = c_cand(r) -
c_ref(r) of episodes planned on the same MPPI seeds (common random numbers). After each batch of
episodes it forms a one-sided Student-t bound on mean(d): accept when the upper bound is within
``eps_tol``, reject when the lower bound is above it, and otherwise ask for more episodes until
``r_max``, where an open decision is a rejection (not shown to be within tolerance). The t
quantile is computed here (no scipy): the regularised incomplete beta by its continued fraction,
inverted by bisection.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

ACCEPT, REJECT = "accept", "reject"


def _betacf(a: float, b: float, x: float) -> float:
    """The continued fraction of the regularised incomplete beta (modified Lentz)."""
    tiny = 1e-300

    def clamp(v: float) -> float:
        return v if abs(v) > tiny else tiny

    c, d = 1.0, 1.0 / clamp(1.0 - (a + b) * x / (a + 1.0))
    h = d
    for m in range(1, 300):
        even = m * (b - m) * x / ((a + 2 * m - 1.0) * (a + 2 * m))
        odd = -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1.0))
        for num in (even, odd):
            d = 1.0 / clamp(1.0 + num * d)
            c = clamp(1.0 + num / c)
            h *= d * c
        if abs(d * c - 1.0) < 1e-14:
            break
    return h


def betainc(a: float, b: float, x: float) -> float:
    """I_x(a, b), the regularised incomplete beta function, for a, b > 0 and 0 <= x <= 1."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    ln = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(ln) * _betacf(a, b, x) / a
    return 1.0 - math.exp(ln) * _betacf(b, a, 1.0 - x) / b


def t_cdf(t: float, df: int) -> float:
    """P(T <= t) for Student's t with ``df`` degrees of freedom."""
    tail = 0.5 * betainc(df / 2.0, 0.5, df / (df + t * t))
    return 1.0 - tail if t >= 0 else tail


@lru_cache(maxsize=1024)
def t_quantile(p: float, df: int) -> float:
    """The ``p`` quantile of Student's t with ``df`` >= 1 degrees of freedom (0 < p < 1)."""
    if not 0.0 < p < 1.0 or df < 1:
        raise ValueError(f"t_quantile: need 0 < p < 1 and df >= 1, got p={p}, df={df}")
    lo, hi = -1e3, 1e3
    for _ in range(200):  # bisection: t_cdf is monotone, 200 halvings reach float precision
        mid = 0.5 * (lo + hi)
        if t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@dataclass(frozen=True)
class PairedBound:
    """The paired differences' mean and one-sided bounds at the test's confidence (m)."""

    n: int  # paired episodes
    mean: float
    lower: float
    upper: float


def paired_bound(diffs: np.ndarray, confidence: float, sd_floor: float) -> PairedBound:
    """mean(d) -/+ t_{confidence, n-1} * max(sd(d), sd_floor) / sqrt(n); needs n >= 2.

    The floor keeps two episodes that happen to agree from deciding on a near-zero spread: one
    episode's noise is known to be millimetres wide, whatever a pair of them shows."""
    d = np.asarray(diffs, np.float64)
    if d.size < 2:
        raise ValueError(f"paired_bound: need at least 2 paired episodes, got {d.size}")
    sd = max(float(np.std(d, ddof=1)), float(sd_floor))
    half = t_quantile(float(confidence), int(d.size - 1)) * sd / math.sqrt(d.size)
    m = float(d.mean())
    return PairedBound(int(d.size), m, m - half, m + half)


def decide(bound: PairedBound, eps_tol: float, final: bool) -> str | None:
    """ACCEPT when the upper bound is within ``eps_tol``, REJECT when the lower bound is above
    it or (``final``: no more episodes) when it is still open; None while it is open."""
    if bound.upper <= eps_tol:
        return ACCEPT
    if bound.lower > eps_tol or final:
        return REJECT
    return None
