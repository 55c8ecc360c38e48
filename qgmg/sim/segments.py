"""A tree's K segments, unions of whole slices: 0 is the trunk base, 1 the top of the tree
(trunk above the highest fork), then each main branch (a child of the trunk, in fork order) cut
along its axis into base / middle / tip pieces, its side branches going with the piece they
fork from."""

from __future__ import annotations

import numpy as np

from qgmg.config import TreeConfig
from qgmg.sim.particles import Slices
from qgmg.sim.skeleton import Branch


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


def segment_slices(branches: list[Branch], slices: Slices, cfg: TreeConfig):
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
