"""Procedural, seeded tree: skeleton -> particles -> K segments, rest pose, particle graph.

The skeleton (trunk + recursive branches with randomised angles, lengths and bends, radii tapering
to the tips) is drawn from ``cfg.seed`` alone. Particles are then placed through the branch volumes
on cross-sections ("slices") a spacing ``h`` apart, each slice a centre particle plus rings of
spacing ``h``; ``h`` is bisected so the count is close to ``cfg.n_particles``. Because the skeleton
does not depend on ``h``, the same seed gives visibly the same tree at any particle count.

Segments are unions of whole slices: 0 is the trunk base, 1 the top of the tree (trunk above the
highest fork), then each main branch (a child of the trunk, in fork order) is cut along its axis
into base / middle / tip pieces, its side branches going with the piece they fork from.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from qgmg.config import TreeConfig
from qgmg.union_find import connected_components


@dataclass(frozen=True, eq=False)
class Tree:
    """A tree as data: rest pose, radii, segments, particle adjacency, pins, skeleton slices.

    A slice is a cross-section of a branch: its particles lie in the plane through
    ``slice_center`` perpendicular to ``slice_tangent``. The slices of a branch split its axis
    into consecutive pieces (``slice_length``, which sum to the branch's length beyond the
    parent's volume), so a slice's wood (``slice_volume``) does not depend on the spacing.
    """

    rest: np.ndarray  # (P, 3) float32 rest positions (the equilibrium pose)
    radius: np.ndarray  # (P,) float32 branch radius at each particle (>= thin_min * h)
    segment: np.ndarray  # (P,) int32 segment label in [0, K)
    edges: np.ndarray  # (E, 2) int32 particle adjacency (neighbours within edge_radius * h), i < j
    pinned: np.ndarray  # (P,) bool, particles fixed to the base
    n_segments: int  # K
    seed: int
    branch: np.ndarray  # (P,) int32 branch id (0 = trunk)
    depth: np.ndarray  # (P,) int32 branching level (0 = trunk)
    reach: np.ndarray  # (P,) float32 skeleton distance from the base / the largest such distance
    slice_of: np.ndarray  # (P,) int32 cross-section each particle was sampled on
    slice_parent: np.ndarray  # (S,) int32 neighbouring slice toward the base (-1 at the root)
    slice_center: np.ndarray  # (S, 3) float32 slice centres on the branch axes
    slice_radius: np.ndarray  # (S,) float32 true branch radius at each slice (not clamped)
    slice_tangent: np.ndarray  # (S, 3) float32 unit branch axis at each slice (base to tip)
    slice_length: np.ndarray  # (S,) float32 metres of branch axis each slice stands for
    slice_volume: np.ndarray  # (S,) float32 wood volume of that length of branch (m^3)
    segment_names: tuple[str, ...] = field(default=())  # K human-readable names
    spacing: float = 0.0  # particle spacing h (metres)

    @property
    def n_particles(self) -> int:
        """P, the number of particles."""
        return int(self.rest.shape[0])

    def save(self, path: str | Path) -> None:
        """Write the tree to an ``.npz`` file (no pickles)."""
        arrays = {}
        for f in fields(self):
            value = getattr(self, f.name)
            arrays[f.name] = np.asarray(value if f.name != "segment_names" else list(value))
        with open(path, "wb") as fh:
            np.savez(fh, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> Tree:
        """Read a tree written by ``save``; ValueError if fields are missing."""
        with np.load(path, allow_pickle=False) as data:
            missing = [f.name for f in fields(cls) if f.name not in data.files]
            if missing:
                raise ValueError(f"{path}: not a saved Tree, missing fields {missing}")
            kw = {f.name: data[f.name] for f in fields(cls)}
        kw["n_segments"] = int(kw["n_segments"])
        kw["seed"] = int(kw["seed"])
        kw["spacing"] = float(kw["spacing"])
        kw["segment_names"] = tuple(str(s) for s in kw["segment_names"])
        return cls(**kw)


# --------------------------------------------------------------------------------------------
# skeleton
# --------------------------------------------------------------------------------------------


@dataclass
class _Branch:
    points: np.ndarray  # (n, 3) polyline of the axis
    arc: np.ndarray  # (n,) arc length at each point
    r0: float  # radius at the base
    r1: float  # radius at the tip
    depth: int
    parent: int  # parent branch id, -1 for the trunk
    fork_arc: float  # arc position of the fork on the parent
    t_start: float  # arc where particle sampling starts (outside the parent's volume)

    @property
    def length(self) -> float:
        return float(self.arc[-1])

    def radius_at(self, t: np.ndarray) -> np.ndarray:
        return self.r0 + (self.r1 - self.r0) * np.clip(t / self.length, 0.0, 1.0)

    def point_at(self, t: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(t, self.arc, self.points[:, d]) for d in range(3)], axis=-1)

    def tangent_at(self, t: np.ndarray) -> np.ndarray:
        seg = np.diff(self.points, axis=0)
        seg /= np.linalg.norm(seg, axis=1, keepdims=True)
        idx = np.clip(np.searchsorted(self.arc, t, side="right") - 1, 0, len(seg) - 1)
        return seg[idx]


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _perp_basis(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to ``t``; for a vertical ``t`` they are x and y."""
    ref = np.array([1.0, 0.0, 0.0]) if abs(t[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = _unit(ref - np.dot(ref, t) * t)
    return e1, np.cross(t, e1)


def _grow(rng: np.random.Generator, start, direction, length: float, cfg: TreeConfig):
    """A bent polyline from ``start``: random wander plus a mild upward (phototropic) pull."""
    n = max(2, int(np.ceil(length / cfg.skeleton_step)))
    step = length / n
    up = np.array([0.0, 0.0, 1.0])
    d = _unit(np.asarray(direction, dtype=np.float64))
    pts = [np.asarray(start, dtype=np.float64)]
    for _ in range(n):
        pts.append(pts[-1] + step * d)
        wander = rng.normal(size=3) * cfg.curvature * np.sqrt(step)
        pull = cfg.up_pull * step * (up - np.dot(up, d) * d)
        d = _unit(d + wander - np.dot(wander, d) * d + pull)
    pts_arr = np.array(pts)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts_arr, axis=0), axis=1))])
    return pts_arr, arc


def _skeleton(cfg: TreeConfig) -> list[_Branch]:
    rng = np.random.default_rng(cfg.seed)
    lean = np.deg2rad(cfg.trunk_lean_deg) * rng.uniform(0.3, 1.0)
    az = rng.uniform(0, 2 * np.pi)
    trunk_dir = np.array([np.sin(lean) * np.cos(az), np.sin(lean) * np.sin(az), np.cos(lean)])
    pts, arc = _grow(rng, np.zeros(3), trunk_dir, cfg.height, cfg)
    r0 = cfg.trunk_radius
    trunk = _Branch(pts, arc, r0, r0 * cfg.tip_ratio, 0, -1, 0.0, 0.0)
    branches = [trunk]
    golden = np.pi * (3.0 - np.sqrt(5.0))

    def spawn(pid: int) -> None:
        parent = branches[pid]
        if parent.depth >= cfg.branch_levels:
            return
        m = cfg.branches_per_level
        lo, hi = (cfg.trunk_fork_lo, cfg.trunk_fork_hi) if parent.depth == 0 else (0.3, 0.8)
        az0 = rng.uniform(0, 2 * np.pi)
        kids = []
        for i in range(m):
            frac = lo + (hi - lo) * (i + 0.5 + rng.uniform(-0.3, 0.3)) / m
            t_fork = frac * parent.length
            tan = parent.tangent_at(np.array([t_fork]))[0]
            e1, e2 = _perp_basis(tan)
            phi = az0 + i * golden + rng.normal(0.0, 0.2)
            ang = np.deg2rad(cfg.branch_angle_deg + rng.normal(0.0, cfg.angle_jitter_deg))
            ang = float(np.clip(ang, np.deg2rad(5.0), np.deg2rad(85.0)))
            side = np.cos(phi) * e1 + np.sin(phi) * e2
            direction = np.cos(ang) * tan + np.sin(ang) * side
            # Lower forks carry longer branches: a roughly conical crown.
            length = parent.length * cfg.length_ratio * (1.2 - 0.5 * (frac - lo) / (hi - lo))
            length *= 1.0 + rng.uniform(-cfg.length_jitter, cfg.length_jitter)
            start = parent.point_at(np.array([t_fork]))[0]
            pts, arc = _grow(rng, start, direction, length, cfg)
            r_parent = float(parent.radius_at(np.array([t_fork]))[0])
            rb = cfg.taper * r_parent
            # Sample from where the axis leaves the parent's volume, so volumes do not overlap.
            t_start = min(r_parent / max(np.sin(ang), 0.3), 0.5 * length)
            b = _Branch(pts, arc, rb, rb * cfg.tip_ratio, parent.depth + 1, pid, t_fork, t_start)
            branches.append(b)
            kids.append(len(branches) - 1)
        for k in kids:
            spawn(k)

    spawn(0)
    return branches


# --------------------------------------------------------------------------------------------
# particles
# --------------------------------------------------------------------------------------------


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


def _slice_arcs(b: _Branch, h: float) -> np.ndarray:
    n = int(np.floor((b.length - b.t_start) / h)) + 1
    return b.t_start + h * np.arange(max(n, 1))


def _count(branches: list[_Branch], h: float, cfg: TreeConfig) -> int:
    total = 0
    cum = np.cumsum([0] + [_ring_sizes(j) for j in range(1, 1000)])
    for b in branches:
        rings = np.minimum(_ring_counts(b.radius_at(_slice_arcs(b, h)), h, cfg), len(cum) - 1)
        total += int(np.sum(np.where(rings > 0, 1 + cum[rings], 3)))
    return total


def _tune_spacing(branches: list[_Branch], cfg: TreeConfig) -> float:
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
class _Slices:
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


def _slice_spans(b: _Branch, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis length and wood volume each slice at arcs ``ts`` stands for: the branch from
    ``t_start`` to its tip, cut halfway between neighbouring slices (Simpson's rule is exact
    for the squared radius of a linear taper)."""
    cuts = np.concatenate([[b.t_start], 0.5 * (ts[1:] + ts[:-1]), [b.length]])
    lo, hi = cuts[:-1], cuts[1:]
    r_lo, r_mid, r_hi = b.radius_at(lo), b.radius_at(0.5 * (lo + hi)), b.radius_at(hi)
    volume = np.pi * (hi - lo) / 6.0 * (r_lo**2 + 4.0 * r_mid**2 + r_hi**2)
    return hi - lo, volume


def _sample(branches: list[_Branch], h: float, cfg: TreeConfig):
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
        e1, _ = _perp_basis(tans[0])
        ids = []
        for k, (t, c, tan, r, nr) in enumerate(zip(ts, centers, tans, radii, rings, strict=True)):
            # Parallel-transport the cross-section frame so ring particles form straight fibres.
            e1 = _unit(e1 - np.dot(e1, tan) * tan)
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
    slices = _Slices(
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


def _edges(pos: np.ndarray, slice_of: np.ndarray, slices: _Slices, h: float, cfg: TreeConfig):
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


# --------------------------------------------------------------------------------------------
# segmentation
# --------------------------------------------------------------------------------------------


def _piece_names(n: int) -> list[str]:
    if n == 1:
        return [""]
    if n == 2:
        return [".base", ".tip"]
    if n == 3:
        return [".base", ".middle", ".tip"]
    return [".base"] + [f".middle{i}" for i in range(1, n - 1)] + [".tip"]


def _allocate(weights: list[int], caps: list[int], extra: int) -> list[int]:
    """Pieces per main branch: one each (largest first), then up to base/middle/tip for the
    largest, then the next, then round-robin; never more than a branch's axis slices."""
    m = len(weights)
    order = sorted(range(m), key=lambda i: (-weights[i], i))
    pieces = [0] * m
    for i in order:
        if extra > 0:
            pieces[i] = 1
            extra -= 1
    for i in order:
        while extra > 0 and pieces[i] < min(3, caps[i]):
            pieces[i] += 1
            extra -= 1
    while extra > 0:
        grew = False
        for i in order:
            if extra > 0 and pieces[i] < caps[i]:
                pieces[i] += 1
                extra -= 1
                grew = True
        if not grew:
            break
    if extra > 0:
        raise ValueError(
            f"tree.n_segments is too large for this tree: {extra} segments could not be placed "
            f"(main branches have {caps} axis slices); lower tree.n_segments"
        )
    return pieces


def _segment(branches: list[_Branch], slices: _Slices, cfg: TreeConfig):
    """Segment label per slice, and the segment names."""
    k = cfg.n_segments
    n_s = len(slices.branch)
    seg = np.full(n_s, -1, dtype=np.int64)
    main = [i for i, b in enumerate(branches) if b.depth == 1]
    # main ancestor of every branch (trunk -> -1)
    anc = np.full(len(branches), -1)
    for i, b in enumerate(branches):
        if b.depth == 1:
            anc[i] = i
        elif b.depth > 1:
            anc[i] = anc[b.parent]
    t_top = max(branches[i].fork_arc for i in main)
    trunk = np.flatnonzero(slices.branch == 0)
    top = trunk[slices.arc[trunk] >= t_top]
    if len(top) == 0 or len(top) == len(trunk):
        raise ValueError("tree: the trunk has no slices above or below its highest fork")
    seg[trunk] = 0
    seg[top] = 1
    names = ["trunk", "top"]
    # Each slice of a main branch's subtree hangs off one slice of that main branch's axis.
    axis: dict[int, np.ndarray] = {}
    hang = np.full(n_s, -1)
    for mb in main:
        axis[mb] = np.flatnonzero(slices.branch == mb)
        hang[axis[mb]] = axis[mb]
    for bid in range(len(branches)):
        b = branches[bid]
        if b.depth < 2:
            continue
        ss = np.flatnonzero(slices.branch == bid)
        root = slices.first[bid]
        p = slices.parent[root]
        hang[ss] = hang[p]  # parents are sampled before children, so hang[p] is set
    weights = [
        int(sum(len(slices.members[s]) for s in np.flatnonzero(np.isin(hang, axis[mb]))))
        for mb in main
    ]
    caps = [len(axis[mb]) for mb in main]
    pieces = _allocate(weights, caps, k - 2)
    for idx, mb in enumerate(main):
        sub = np.flatnonzero(np.isin(hang, axis[mb]))
        n = pieces[idx]
        if n == 0:
            # Too few segments for every branch: it joins the trunk segment it forks from.
            seg[sub] = seg[slices.parent[slices.first[mb]]]
            continue
        ax = axis[mb]
        w = np.array([len(slices.members[s]) for s in ax], dtype=np.float64)
        for s in sub:
            if slices.branch[s] != mb:
                w[np.searchsorted(ax, hang[s])] += len(slices.members[s])
        cum = np.cumsum(w) / w.sum()
        cuts = [int(np.searchsorted(cum, q / n)) + 1 for q in range(1, n)]
        for c in range(len(cuts)):
            lo_c = cuts[c - 1] + 1 if c > 0 else 1
            cuts[c] = int(np.clip(cuts[c], lo_c, len(ax) - (n - 1 - c)))
        piece_of_axis = np.searchsorted(np.array(cuts), np.arange(len(ax)), side="right")
        first_id = len(names)
        for s in sub:
            seg[s] = first_id + piece_of_axis[np.searchsorted(ax, hang[s])]
        names.extend(f"branch{idx}{suffix}" for suffix in _piece_names(n))
    assert (seg >= 0).all() and len(names) == k
    return seg, tuple(names)


# --------------------------------------------------------------------------------------------
# public
# --------------------------------------------------------------------------------------------


def make_tree(cfg: TreeConfig) -> Tree:
    """Build the tree of ``cfg`` (pure: same config, bit-identical tree)."""
    if not isinstance(cfg, TreeConfig):
        raise ValueError(f"make_tree expects a TreeConfig, got {type(cfg).__name__}")
    if cfg.trunk_fork_lo >= cfg.trunk_fork_hi:
        raise ValueError(
            f"tree.trunk_fork_lo={cfg.trunk_fork_lo} must be below "
            f"tree.trunk_fork_hi={cfg.trunk_fork_hi}"
        )
    branches = _skeleton(cfg)
    h = _tune_spacing(branches, cfg)
    return _assemble(branches, h, cfg, lambda slices: _segment(branches, slices, cfg))


def make_rod(cfg: TreeConfig, length: float, radius: float, spacing: float) -> Tree:
    """A straight vertical rod of one ``radius`` (m), pinned at its base like a trunk, sampled
    like the tree's branches at ``spacing`` (m): one segment. A beam to check the material
    against (tip stiffness 3EI/L^3, first mode 0.56 sqrt(EI/(rho A)) / L^2)."""
    for name, value in (("length", length), ("radius", radius), ("spacing", spacing)):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"make_rod: {name} must be a positive number of metres, got {value}")
    if spacing > 0.5 * length:
        raise ValueError(f"make_rod: spacing {spacing} m leaves fewer than 3 slices on {length} m")
    n = max(2, int(np.ceil(length / cfg.skeleton_step)))
    pts = np.zeros((n + 1, 3))
    pts[:, 2] = np.linspace(0.0, length, n + 1)
    rod = _Branch(pts, pts[:, 2].copy(), float(radius), float(radius), 0, -1, 0.0, 0.0)

    def one_segment(slices: _Slices):
        return np.zeros(len(slices.branch), dtype=np.int64), ("rod",)

    return _assemble([rod], float(spacing), replace(cfg, n_segments=1), one_segment)


def _assemble(branches: list[_Branch], h: float, cfg: TreeConfig, segment_fn) -> Tree:
    pos, rad, slice_of, slices = _sample(branches, h, cfg)
    edges = _edges(pos, slice_of, slices, h, cfg)
    comp = connected_components(len(pos), edges)
    if (comp != 0).any():
        raise ValueError("tree: particle graph is not connected (skeleton sampling failed)")
    seg_of_slice, names = segment_fn(slices)
    sb = slices.branch[slice_of]
    depth = np.array([branches[b].depth for b in sb])
    dist = slices.dist[slice_of]
    trunk_arc = np.where(sb == 0, slices.arc[slice_of], np.inf)
    pinned = trunk_arc <= max(cfg.pin_height, 1.01 * h)
    return Tree(
        rest=pos.astype(np.float32),
        radius=rad.astype(np.float32),
        segment=seg_of_slice[slice_of].astype(np.int32),
        edges=edges,
        pinned=pinned,
        n_segments=int(cfg.n_segments),
        seed=int(cfg.seed),
        branch=sb.astype(np.int32),
        depth=depth.astype(np.int32),
        reach=(dist / dist.max()).astype(np.float32),
        slice_of=slice_of.astype(np.int32),
        slice_parent=slices.parent.astype(np.int32),
        slice_center=slices.center.astype(np.float32),
        slice_radius=slices.radius.astype(np.float32),
        slice_tangent=slices.tangent.astype(np.float32),
        slice_length=slices.length.astype(np.float32),
        slice_volume=slices.volume.astype(np.float32),
        segment_names=names,
        spacing=float(h),
    )
