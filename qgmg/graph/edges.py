"""Edges: k-NN grown until connected (object mesh) and effector-object contact edges."""

from __future__ import annotations

import numpy as np
import torch


def n_components(n: int, senders: np.ndarray, receivers: np.ndarray) -> int:
    """Number of connected components of an undirected graph on ``n`` nodes (union-find)."""
    parent = np.arange(n)

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    count = n
    for a, b in zip(senders.tolist(), receivers.tolist()):
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[ra] = rb
            count -= 1
    return count


def knn_edges(points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Symmetrised k-NN edges as (senders, receivers), both directions, no self loops, no repeats."""
    n = len(points)
    k = min(k, n - 1)
    if k < 1:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    d2 = ((points[:, None, :] - points[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d2, np.inf)
    nbr = np.argpartition(d2, k - 1, axis=1)[:, :k]
    a = np.repeat(np.arange(n), k)
    b = nbr.reshape(-1)
    pairs = np.unique(np.sort(np.stack([a, b], 1), axis=1), axis=0)
    s = np.concatenate([pairs[:, 0], pairs[:, 1]])
    r = np.concatenate([pairs[:, 1], pairs[:, 0]])
    return s.astype(np.int64), r.astype(np.int64)


def knn_connected(points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, int]:
    """k-NN edges with k grown from ``k`` until the graph is connected; returns (s, r, k used)."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {points.shape}")
    if k < 1:
        raise ValueError(f"knn k must be >= 1, got {k}")
    n = len(points)
    while True:
        s, r = knn_edges(points, k)
        if n <= 1 or n_components(n, s, r) == 1:
            return s, r, min(k, max(n - 1, 0))
        k += 1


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
