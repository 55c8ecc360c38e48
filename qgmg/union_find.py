"""Connected components of an undirected graph by union-find (used by the tree and the graphs).

It sits below ``sim`` and ``graph`` so both can use it: numpy only, no qgmg imports.
"""

from __future__ import annotations

import numpy as np


def connected_components(n: int, edges: np.ndarray) -> np.ndarray:
    """Component label of each of ``n`` nodes under undirected ``edges`` (E, 2).

    A component is labelled by its smallest node, so labels are canonical: the same graph gives
    the same labels whatever the edge order, and a connected graph is labelled all 0.
    """
    edges = np.asarray(edges)
    if edges.size and (edges.ndim != 2 or edges.shape[1] != 2):
        raise ValueError(f"edges must be (E, 2) node pairs, got shape {edges.shape}")
    if edges.size and (edges.min() < 0 or edges.max() >= n):
        raise ValueError(f"edges name nodes outside [0, {n})")
    root = np.arange(n)

    def find(i: int) -> int:
        while root[i] != i:
            root[i] = root[root[i]]  # path halving keeps the trees shallow
            i = root[i]
        return i

    for i, j in edges.reshape(-1, 2).tolist():
        ri, rj = find(i), find(j)
        if ri != rj:
            root[max(ri, rj)] = min(ri, rj)  # the smaller root wins: labels are minima
    return np.array([find(i) for i in range(n)], dtype=np.int64)
