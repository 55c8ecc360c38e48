"""The solver's static data for one tree: shape-matching clusters and their memberships.

A cluster is a run of consecutive slices of the skeleton (hop distance <= a reach from a centre
slice, so clusters at a fork reach into the parent and the children); the reach shrinks from
``cluster_reach`` on the trunk to ``cluster_reach_tip`` on the deepest branches, so the trunk is
stiffer; centres are every ``cluster_stride * reach`` slices of each branch plus its tip slice.
Overlapping clusters chain into bending-resistant rods, as in FleX soft bodies. Both the Taichi
world and the numpy reference read this layout, so they run the same algorithm.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from qgmg.config import SimConfig
from qgmg.sim.tree import Tree


@dataclass(frozen=True, eq=False)
class Layout:
    """Flat (CSR) arrays; C clusters, Mc cluster memberships, E edges."""

    rest: np.ndarray  # (P, 3) float32
    pinned: np.ndarray  # (P,) bool
    stiff: np.ndarray  # (P,) float32 shape-matching blend per particle (stiffer toward the base)
    home: np.ndarray  # (P,) int32 the cluster whose rotation carries the particle's prestress
    cl_ptr: np.ndarray  # (C+1,) int32 members of cluster k are cl_idx[cl_ptr[k]:cl_ptr[k+1]]
    cl_idx: np.ndarray  # (Mc,) int32 particle ids
    cl_w: np.ndarray  # (Mc,) float32 fit weights, summing to 1 per cluster (pins weigh more)
    cl_q: np.ndarray  # (Mc, 3) float32 rest offsets from the cluster's rest centroid
    cl_c0: np.ndarray  # (C, 3) float32 rest centroids
    cl_s: np.ndarray  # (C, 3, 3) float32 sum_m w q q^T, exactly symmetric (A at rest)
    pm_ptr: np.ndarray  # (P+1,) int32 memberships of particle i are pm_*[pm_ptr[i]:pm_ptr[i+1]]
    pm_cl: np.ndarray  # (Mc,) int32 cluster id of each membership
    pm_q: np.ndarray  # (Mc, 3) float32 the particle's rest offset in that cluster
    pm_w: np.ndarray  # (Mc,) float32 the particle's fit weight in that cluster
    edges: np.ndarray  # (E, 2) int32
    rest_len: np.ndarray  # (E,) float32

    @property
    def n_clusters(self) -> int:
        """C."""
        return int(len(self.cl_ptr) - 1)

    @property
    def n_particles(self) -> int:
        """P."""
        return int(len(self.rest))


def _slice_adjacency(parent: np.ndarray) -> list[list[int]]:
    adj: list[list[int]] = [[] for _ in range(len(parent))]
    for s, p in enumerate(parent):
        if p >= 0:
            adj[s].append(int(p))
            adj[int(p)].append(s)
    return adj


def _hops_within(adj: list[list[int]], start: int, reach: int) -> dict[int, int]:
    seen = {start: 0}
    todo = deque([start])
    while todo:
        s = todo.popleft()
        if seen[s] == reach:
            continue
        for t in adj[s]:
            if t not in seen:
                seen[t] = seen[s] + 1
                todo.append(t)
    return seen


def build_layout(tree: Tree, cfg: SimConfig) -> Layout:
    """Clusters, memberships and per-particle stiffness for ``tree`` under ``cfg``."""
    rest = np.asarray(tree.rest, dtype=np.float32)
    n_p = len(rest)
    n_s = len(tree.slice_parent)
    members_of_slice: list[list[int]] = [[] for _ in range(n_s)]
    for i, s in enumerate(tree.slice_of):
        members_of_slice[int(s)].append(i)
    adj = _slice_adjacency(np.asarray(tree.slice_parent))
    slice_branch = np.zeros(n_s, dtype=np.int64)
    slice_branch[tree.slice_of] = tree.branch
    max_depth = max(int(tree.depth.max()), 1)
    slice_depth = np.zeros(n_s, dtype=np.int64)
    slice_depth[tree.slice_of] = tree.depth
    centres, reaches = [], []
    for b in np.unique(slice_branch):
        ss = np.flatnonzero(slice_branch == b)  # a branch's slices are numbered base to tip
        frac = slice_depth[ss[0]] / max_depth
        reach = int(round(cfg.cluster_reach + (cfg.cluster_reach_tip - cfg.cluster_reach) * frac))
        stride = max(1, int(round(cfg.cluster_stride * reach)))
        pick = list(ss[::stride])
        if pick[-1] != ss[-1]:
            pick.append(ss[-1])
        centres.extend(int(s) for s in pick)
        reaches.extend([reach] * len(pick))

    pin_w = np.where(tree.pinned, cfg.pin_weight, 1.0)
    cl_ptr, cl_idx, cl_w, cl_q, cl_c0, cl_hop = [0], [], [], [], [], []
    for c, reach in zip(centres, reaches, strict=True):
        hops = _hops_within(adj, c, reach)
        ids = np.array(sorted(i for s in hops for i in members_of_slice[s]), dtype=np.int64)
        w = pin_w[ids] / pin_w[ids].sum()
        c0 = (w[:, None] * rest[ids].astype(np.float64)).sum(0).astype(np.float32)
        cl_idx.extend(ids)
        cl_w.extend(w)
        # float32 arithmetic, as the kernels compute x - c0: the rest pose fits exactly.
        cl_q.extend(rest[ids] - c0)
        cl_c0.append(c0)
        cl_hop.extend(hops[int(tree.slice_of[i])] for i in ids)
        cl_ptr.append(len(cl_idx))
    cl_idx_a = np.array(cl_idx, dtype=np.int32)
    cl_q_a = np.array(cl_q, dtype=np.float32)
    cl_of = np.repeat(np.arange(len(centres)), np.diff(cl_ptr))
    wq = np.array(cl_w, dtype=np.float64)[:, None] * cl_q_a
    cl_s = np.zeros((len(centres), 3, 3))
    np.add.at(cl_s, cl_of, wq[:, :, None] * cl_q_a[:, None, :].astype(np.float64))
    cl_s = 0.5 * (cl_s + cl_s.transpose(0, 2, 1))
    # Memberships grouped by particle (stable: clusters in id order).
    order = np.argsort(cl_idx_a, kind="stable")
    counts = np.bincount(cl_idx_a, minlength=n_p)
    if (counts == 0).any():
        raise ValueError("sim: some particles are in no shape-matching cluster")
    pm_ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
    hop = np.array(cl_hop)[order]
    home = np.empty(n_p, dtype=np.int32)
    for i in range(n_p):
        lo, hi = pm_ptr[i], pm_ptr[i + 1]
        home[i] = cl_of[order[lo + int(np.argmin(hop[lo:hi]))]]
    reach = np.asarray(tree.reach, dtype=np.float32)
    stiff = cfg.stiffness_base + (cfg.stiffness - cfg.stiffness_base) * reach
    edges = np.asarray(tree.edges, dtype=np.int32)
    rest_len = np.linalg.norm(rest[edges[:, 0]] - rest[edges[:, 1]], axis=1).astype(np.float32)
    return Layout(
        rest=rest,
        pinned=np.asarray(tree.pinned, dtype=bool),
        stiff=stiff.astype(np.float32),
        home=home,
        cl_ptr=np.array(cl_ptr, dtype=np.int32),
        cl_idx=cl_idx_a,
        cl_w=np.array(cl_w, dtype=np.float32),
        cl_q=cl_q_a,
        cl_c0=np.array(cl_c0, dtype=np.float32),
        cl_s=cl_s.astype(np.float32),
        pm_ptr=pm_ptr,
        pm_cl=cl_of[order].astype(np.int32),
        pm_q=cl_q_a[order],
        pm_w=np.array(cl_w, dtype=np.float32)[order],
        edges=edges,
        rest_len=rest_len,
    )
