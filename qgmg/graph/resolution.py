"""Which particles become graph vertices: per-segment full-resolution subsets and representatives.

ω ∈ {0,1}^K picks, per segment k, either its full-resolution subset (ω_k = 1, chosen once per tree
by farthest-point sampling on the rest pose) or one representative particle (ω_k = 0, the particle
nearest the segment's rest centroid). Vertices keep their particle index, so a graph can be rebuilt
from any true state.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from qgmg.config import GraphConfig


def check_omega(omega: Any, k: int) -> np.ndarray:
    """ω as a (K,) int8 array of 0/1; ValueError naming K on a bad length, value or dtype."""
    arr = np.asarray(omega)
    if arr.dtype != bool and not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(
            f"omega must be an integer or bool array of K={k} values in {{0,1}}, "
            f"got dtype {arr.dtype}"
        )
    if arr.shape != (k,):
        raise ValueError(f"omega must have shape (K,) with K={k}, got shape {arr.shape}")
    # min/max rather than np.isin: this runs once per graph of every batch (~30 us against ~4).
    if arr.size and (arr.min() < 0 or arr.max() > 1):
        raise ValueError(f"omega must hold K={k} values in {{0,1}}, got {arr.tolist()}")
    return arr.astype(np.int8)


def farthest_point_sampling(points: np.ndarray, n: int, start: int = 0) -> np.ndarray:
    """Indices of ``n`` points, each farthest from those chosen before, starting at ``start``."""
    m = len(points)
    if not 1 <= n <= m:
        raise ValueError(f"farthest_point_sampling needs 1 <= n <= {m} points, got n={n}")
    chosen = np.empty(n, dtype=np.int64)
    chosen[0] = start
    dist = np.linalg.norm(points - points[start], axis=1)
    for i in range(1, n):
        chosen[i] = int(np.argmax(dist))
        dist = np.minimum(dist, np.linalg.norm(points - points[chosen[i]], axis=1))
    return chosen


def allocate(sizes: np.ndarray, total: int) -> np.ndarray:
    """Split ``total`` over groups in proportion to ``sizes`` (largest remainder), >= 1 each."""
    sizes = np.asarray(sizes, dtype=np.int64)
    if (sizes < 1).any():
        raise ValueError("every segment needs at least one particle")
    total = int(np.clip(total, len(sizes), sizes.sum()))
    share = sizes / sizes.sum() * total
    out = np.clip(np.floor(share).astype(np.int64), 1, sizes)
    # Hand out what is left by largest remainder; take back from the largest if over.
    while out.sum() < total:
        room = np.where(out < sizes, share - out, -np.inf)
        out[int(np.argmax(room))] += 1
    while out.sum() > total:
        room = np.where(out > 1, out - share, -np.inf)
        out[int(np.argmax(room))] -= 1
    return out


@dataclass(frozen=True, eq=False)
class Resolution:
    """Per-segment vertex choices of one tree (computed once; cheap to keep around)."""

    full: tuple[np.ndarray, ...]  # per segment: sorted particle indices of its full resolution
    rep: np.ndarray  # (K,) int64 representative particle of each segment

    @property
    def n_segments(self) -> int:
        """K, the length of ω."""
        return len(self.full)

    def vertices(self, omega: Any) -> np.ndarray:
        """(V,) int64 particle indices of the vertices for ω, ordered by segment."""
        om = check_omega(omega, self.n_segments)
        parts = [self.full[k] if om[k] else self.rep[k : k + 1] for k in range(len(om))]
        return np.concatenate(parts).astype(np.int64)

    def n_vertices(self, omega: Any) -> int:
        """Number of object vertices for ω."""
        om = check_omega(omega, self.n_segments)
        return int(sum(len(self.full[k]) if om[k] else 1 for k in range(len(om))))

    def lift(self, omega: Any, vertex_pos: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """Full-resolution vertex positions from positions at ω, ordered as ``vertices(ones)``.

        ``vertex_pos`` (..., V, 3) are the vertices of ω; ``reference`` (P, 3) particle positions
        (the state the prediction started from). A collapsed segment moves rigidly with its
        representative: each of its full vertices is displaced as the representative was. This
        puts predictions of every resolution on one vertex set, so their errors compare.
        """
        om = check_omega(omega, self.n_segments)
        pos = np.asarray(vertex_pos)
        ref = np.asarray(reference)
        if pos.shape[-2:] != (self.n_vertices(om), 3):
            raise ValueError(
                f"lift: expected (..., {self.n_vertices(om)}, 3) positions for ω, got {pos.shape}"
            )
        parts, at = [], 0
        for k in range(len(om)):
            if om[k]:
                n = len(self.full[k])
                parts.append(pos[..., at : at + n, :])
                at += n
            else:
                moved = pos[..., at : at + 1, :] - ref[self.rep[k]]
                parts.append(ref[self.full[k]] + moved)
                at += 1
        return np.concatenate(parts, axis=-2)

    def candidates(self) -> np.ndarray:
        """Sorted particles that are a vertex for some ω (every full subset and representative)."""
        return np.unique(np.concatenate([*self.full, self.rep])).astype(np.int64)


def make_resolution(tree: Any, cfg: GraphConfig) -> Resolution:
    """Full subsets by farthest-point sampling on the rest pose, sized in proportion to segments."""
    rest = np.asarray(tree.rest, dtype=np.float64)
    seg = np.asarray(tree.segment)
    k = int(tree.n_segments)
    members = [np.flatnonzero(seg == s) for s in range(k)]
    empty = [s for s, m in enumerate(members) if len(m) == 0]
    if empty:
        raise ValueError(f"tree segments {empty} have no particles; expected K={k} non-empty")
    counts = allocate(np.array([len(m) for m in members]), cfg.n_full_vertices)
    full, rep = [], np.empty(k, dtype=np.int64)
    for s, m in enumerate(members):
        pts = rest[m]
        centre = int(np.argmin(np.linalg.norm(pts - pts.mean(0), axis=1)))
        rep[s] = m[centre]
        # Starting at the representative makes the collapsed vertex one of the full ones too.
        full.append(np.sort(m[farthest_point_sampling(pts, int(counts[s]), start=centre)]))
    return Resolution(full=tuple(full), rep=rep)
