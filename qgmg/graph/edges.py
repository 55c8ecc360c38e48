"""Edges: k-NN grown until connected (object mesh) and effector-object contact edges."""

from __future__ import annotations

import numpy as np
import torch

from qgmg.union_find import connected_components


def n_components(n: int, senders: np.ndarray, receivers: np.ndarray) -> int:
    """Number of connected components of an undirected graph on ``n`` nodes."""
    return len(np.unique(component_labels(n, senders, receivers))) if n else 0


def component_labels(n: int, senders: np.ndarray, receivers: np.ndarray) -> np.ndarray:
    """Connected-component label (its smallest node) of each of ``n`` nodes."""
    return connected_components(n, np.stack([senders, receivers], 1))


def _symmetric(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both directions of the undirected pairs (a, b), without repeats, self loops dropped."""
    pairs = np.sort(np.stack([a, b], 1), axis=1)
    pairs = np.unique(pairs[pairs[:, 0] != pairs[:, 1]], axis=0)
    s = np.concatenate([pairs[:, 0], pairs[:, 1]])
    r = np.concatenate([pairs[:, 1], pairs[:, 0]])
    return s.astype(np.int64), r.astype(np.int64)


def knn_edges(points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Symmetrised k-NN edges (senders, receivers): both directions, no self loops or repeats."""
    n = len(points)
    k = min(k, n - 1)
    if k < 1:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    d2 = ((points[:, None, :] - points[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d2, np.inf)
    nbr = np.argpartition(d2, k - 1, axis=1)[:, :k]
    return _symmetric(np.repeat(np.arange(n), k), nbr.reshape(-1))


def knn_connected(points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, int]:
    """k-NN edges grown until the graph is connected; returns (s, r, largest k used).

    Every vertex starts with its ``k`` nearest neighbours. While the graph is split, each
    component but the largest grows the k of its vertex nearest to any other component until
    that vertex's neighbours reach out of the component. Growing k only there keeps the graph
    sparse: a far collapsed vertex (a segment's representative) does not make every vertex take
    more neighbours, as one k for all would.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {points.shape}")
    if k < 1:
        raise ValueError(f"knn k must be >= 1, got {k}")
    n = len(points)
    if n <= 1:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), 0
    d2 = ((points[:, None, :] - points[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d2, np.inf)
    order = np.argsort(d2, axis=1, kind="stable")[:, : n - 1]  # neighbours, nearest first
    kk = np.full(n, min(k, n - 1))
    while True:
        a = np.repeat(np.arange(n), kk)
        b = np.concatenate([order[i, : kk[i]] for i in range(n)])
        s, r = _symmetric(a, b)
        labels = component_labels(n, s, r)
        roots, counts = np.unique(labels, return_counts=True)
        if len(roots) == 1:
            return s, r, int(kk.max())
        for root in roots[roots != roots[np.argmax(counts)]]:
            members = np.flatnonzero(labels == root)
            outside = labels[order[members]] != root  # (m, n-1): neighbour is elsewhere
            first = outside.argmax(1)  # rank of each member's nearest outside neighbour
            dist = d2[members, order[members, first]]
            i = int(np.argmin(dist))
            kk[members[i]] = max(kk[members[i]], first[i] + 1)


def segment_closest(
    points: torch.Tensor, centre: torch.Tensor, axis: torch.Tensor, half_length: float
) -> torch.Tensor:
    """Closest points on segments ``centre ± half_length * axis`` to ``points`` (row-wise)."""
    t = ((points - centre) * axis).sum(-1, keepdim=True).clamp(-half_length, half_length)
    return centre + t * axis


def contact_pairs(
    obj_pos: torch.Tensor,
    obj_graph: torch.Tensor,
    ee_pos: torch.Tensor,
    axis: torch.Tensor,
    half_length: float,
    radius: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Object rows within ``radius`` of their graph's capsule axis segment.

    Returns (object row indices, their graph ids, the closest axis points (n, 3)).
    """
    centre = ee_pos.index_select(0, obj_graph)
    close = segment_closest(obj_pos, centre, axis, half_length)
    near = ((obj_pos - close) ** 2).sum(-1) < radius * radius
    idx = torch.nonzero(near).flatten()
    return idx, obj_graph.index_select(0, idx), close.index_select(0, idx)
