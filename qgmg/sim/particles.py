"""Particles through a skeleton's branch volumes, and their adjacency.

Particles lie on cross-sections ("slices") a spacing ``h`` apart, each slice a centre particle
plus rings of spacing ``h``; ``tune_spacing`` bisects ``h`` so the count is close to
``cfg.n_particles``. Particles are joined to neighbours within ``edge_radius * h`` whose slices
are skeleton neighbours (``particle_edges``).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from qgmg.config import TreeConfig
from qgmg.sim.skeleton import Branch, perp_basis, unit


def _ring_counts(r: np.ndarray, h: float, cfg: TreeConfig) -> np.ndarray:
    """Rings per slice: ring j (radius j*h) exists while j*h <= r + ring_fill*h."""
    return np.floor(r / h + cfg.ring_fill).astype(np.int64)


def _ring_sizes(j: int) -> int:
    return max(3, int(round(2 * np.pi * j)))


def _ring(m: int, e1: np.ndarray, e2: np.ndarray) -> list[np.ndarray]:
    """m unit directions around a ring, irregularly spaced: a regular ring is symmetric under
    rotation, and a branch twisted by one symmetry step would look like its rest shape."""
    k = np.arange(m)
    phi = 2 * np.pi * (k + 0.4 * ((k * 0.618034) % 1.0)) / m
    return [np.cos(p) * e1 + np.sin(p) * e2 for p in phi]


def _slice_arcs(b: Branch, h: float) -> np.ndarray:
    n = int(np.floor((b.length - b.t_start) / h)) + 1
    return b.t_start + h * np.arange(max(n, 1))


def _count(branches: list[Branch], h: float, cfg: TreeConfig) -> int:
    total = 0
    cum = np.cumsum([0] + [_ring_sizes(j) for j in range(1, 1000)])
    for b in branches:
        rings = np.minimum(_ring_counts(b.radius_at(_slice_arcs(b, h)), h, cfg), len(cum) - 1)
        total += int(np.sum(np.where(rings > 0, 1 + cum[rings], 3)))
    return total


def tune_spacing(branches: list[Branch], cfg: TreeConfig) -> float:
    """Bisect the spacing so the particle count is as close as possible to the target."""
    target = cfg.n_particles
    lo, hi = 1e-3, 2.0 * cfg.height
    if _count(branches, lo, cfg) < target:
        raise ValueError(f"tree.n_particles={target} is too many for this skeleton")
    for _ in range(60):
        mid = np.sqrt(lo * hi)
        if _count(branches, mid, cfg) >= target:
            lo = mid
        else:
            hi = mid
    best = min((lo, hi), key=lambda h: abs(_count(branches, h, cfg) - target))
    n = _count(branches, best, cfg)
    if abs(n - target) > cfg.count_tolerance * target:
        raise ValueError(
            f"tree.n_particles={target}: the closest count this skeleton allows is {n} "
            f"(tolerance {cfg.count_tolerance:.0%}); change tree.n_particles or the skeleton"
        )
    return float(best)


@dataclass
class Slices:
    """A tree's cross-sections in sampling order (each parent slice before its children)."""

    center: np.ndarray  # (S, 3)
    branch: np.ndarray  # (S,)
    arc: np.ndarray  # (S,)
    parent: np.ndarray  # (S,)
    dist: np.ndarray  # (S,) skeleton distance from the root slice
    first: dict[int, int]  # branch -> its first slice
    members: list[list[int]]  # particle ids per slice
    radius: np.ndarray  # (S,) true branch radius
    tangent: np.ndarray  # (S, 3)
    length: np.ndarray  # (S,) branch axis the slice stands for
    volume: np.ndarray  # (S,) wood in that length


def _slice_spans(b: Branch, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis length and wood volume each slice at arcs ``ts`` stands for: the branch from
    ``t_start`` to its tip, cut halfway between neighbouring slices (Simpson's rule is exact
    for the squared radius of a linear taper)."""
    cuts = np.concatenate([[b.t_start], 0.5 * (ts[1:] + ts[:-1]), [b.length]])
    lo, hi = cuts[:-1], cuts[1:]
    r_lo, r_mid, r_hi = b.radius_at(lo), b.radius_at(0.5 * (lo + hi)), b.radius_at(hi)
    volume = np.pi * (hi - lo) / 6.0 * (r_lo**2 + 4.0 * r_mid**2 + r_hi**2)
    return hi - lo, volume


def sample_slices(
    branches: list[Branch], h: float, cfg: TreeConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, Slices]:
    """Particles on slices ``h`` apart along every branch: positions (P, 3), the radius each
    stands for (P,), the slice of each (P,), and the slices."""
    pos, rad, slice_of = [], [], []
    s_center, s_branch, s_arc, s_parent, s_dist, members = [], [], [], [], [], []
    s_radius, s_tangent, s_length, s_volume = [], [], [], []
    first: dict[int, int] = {}
    slices_of_branch: dict[int, list[int]] = {}
    for bid, b in enumerate(branches):
        ts = _slice_arcs(b, h)
        centers = b.point_at(ts)
        tans = b.tangent_at(ts)
        radii = b.radius_at(ts)
        rings = _ring_counts(radii, h, cfg)
        span, vol = _slice_spans(b, ts)
        s_radius.extend(radii)
        s_tangent.extend(tans)
        s_length.extend(span)
        s_volume.extend(vol)
        e1, _ = perp_basis(tans[0])
        ids = []
        for k, (t, c, tan, r, nr) in enumerate(zip(ts, centers, tans, radii, rings, strict=True)):
            # Parallel-transport the cross-section frame so ring particles form straight fibres.
            e1 = unit(e1 - np.dot(e1, tan) * tan)
            e2 = np.cross(tan, e1)
            sid = len(s_center)
            ids.append(sid)
            if k == 0:
                first[bid] = sid
                if b.parent < 0:
                    par, d0 = -1, 0.0
                else:
                    cand = slices_of_branch[b.parent]
                    near = int(np.argmin(np.linalg.norm(np.array(s_center)[cand] - c, axis=1)))
                    par = cand[near]
                    d0 = s_dist[par] + float(np.linalg.norm(s_center[par] - c))
            else:
                par = sid - 1
                d0 = s_dist[par] + float(np.linalg.norm(s_center[par] - c))
            s_center.append(c)
            s_branch.append(bid)
            s_arc.append(t)
            s_parent.append(par)
            s_dist.append(d0)
            if nr == 0:
                # A thin slice is a small triangle, not one point: a line of single points has
                # no torsional stiffness, and side branches would swing freely around it. A
                # branch much thinner than h is drawn a little fatter than it is (radius
                # thin_min * h), so the cross-section is not negligible against the cluster
                # length and a capsule cannot crush it.
                rho = max(cfg.thin_radius * r, cfg.thin_min * h)
                pts = [c + rho * v for v in _ring(3, e1, e2)]
                r = max(r, rho)  # the radius this slice represents
            else:
                pts = [c]
            for j in range(1, int(nr) + 1):
                rho = min(j * h, r)  # an outer ring past the surface sits on it
                pts.extend(c + rho * v for v in _ring(_ring_sizes(j), e1, e2))
            start = len(pos)
            pos.extend(pts)
            rad.extend([r] * len(pts))
            slice_of.extend([sid] * len(pts))
            members.append(list(range(start, len(pos))))
        slices_of_branch[bid] = ids
    slices = Slices(
        np.array(s_center),
        np.array(s_branch),
        np.array(s_arc),
        np.array(s_parent),
        np.array(s_dist),
        first,
        members,
        np.array(s_radius),
        np.array(s_tangent),
        np.array(s_length),
        np.array(s_volume),
    )
    return np.array(pos), np.array(rad), np.array(slice_of), slices


# --------------------------------------------------------------------------------------------
# adjacency
# --------------------------------------------------------------------------------------------


def radius_pairs(x: np.ndarray, r: float) -> np.ndarray:
    """All pairs (i < j) of points within distance ``r`` (cell-grid search), (E, 2) int64."""
    x = np.asarray(x, dtype=np.float64)
    n = len(x)
    cell = np.floor((x - x.min(0)) / r).astype(np.int64) + 1
    dims = cell.max(0) + 2
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    order = np.argsort(key, kind="stable")
    skey = key[order]
    out = []
    for off in itertools.product((-1, 0, 1), repeat=3):
        nk = key + (off[0] * dims[1] + off[1]) * dims[2] + off[2]
        lo = np.searchsorted(skey, nk, "left")
        cnt = np.searchsorted(skey, nk, "right") - lo
        i = np.repeat(np.arange(n), cnt)
        flat = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt) + np.repeat(lo, cnt)
        j = order[flat]
        keep = (i < j) & (np.linalg.norm(x[i] - x[j], axis=1) <= r)
        out.append(np.stack([i[keep], j[keep]], axis=1))
    pairs = np.concatenate(out) if out else np.zeros((0, 2), np.int64)
    return np.unique(pairs, axis=0)


def particle_edges(
    pos: np.ndarray, slice_of: np.ndarray, slices: Slices, h: float, cfg: TreeConfig
):
    """Particle pairs within edge_radius*h whose slices are at most two skeleton links apart.

    Restricting to skeleton neighbours keeps two branches that merely pass close to each other
    unconnected, so pushing one apart from the other is not read as strain.
    """
    pairs = radius_pairs(pos, cfg.edge_radius * h)
    par = slices.parent
    gpar = np.where(par >= 0, par[np.maximum(par, 0)], -1)
    a, b = slice_of[pairs[:, 0]], slice_of[pairs[:, 1]]
    near = (
        (a == b)
        | (par[a] == b)
        | (par[b] == a)
        | (gpar[a] == b)
        | (gpar[b] == a)
        | ((par[a] == par[b]) & (par[a] >= 0))
    )
    pairs = pairs[near]
    # Every slice is tied to its parent slice by at least its closest particle pair.
    extra = []
    for s, p in enumerate(par):
        if p < 0:
            continue
        ms, mp = np.array(slices.members[s]), np.array(slices.members[p])
        d = np.linalg.norm(pos[ms][:, None, :] - pos[mp][None, :, :], axis=2)
        i, j = np.unravel_index(np.argmin(d), d.shape)
        extra.append(sorted((int(ms[i]), int(mp[j]))))
    if extra:
        pairs = np.concatenate([pairs, np.array(extra, dtype=np.int64)])
    return np.unique(pairs, axis=0).astype(np.int32)
