"""Normalisation of the dynamics model's inputs and targets, and the statistics behind it.

``Standardiser`` is one feature-wise ``(x - mean) / std`` whose stats are buffers (saved with
the weights); ``RunningStats`` accumulates rows in float64; ``normaliser_stats`` computes the
dynamics model's four sets of stats (node, edge and global inputs, the target) from training
minibatches as a JSON-able dict, which ``DynamicsModel.set_stats`` installs. The dict may be
computed once, stored (a run's ``stats.json``) and handed to the trainer: every value is a Python
float, which holds the float64 result exactly, so a JSON round trip installs the same weights.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

# The normalisers of a dynamics model, in the order their stats are accumulated and stored.
STATS_KINDS = ("node", "edge", "global", "target")


class Standardiser(nn.Module):
    """Feature-wise standardisation ``(x - mean) / std``, the stats kept as buffers (so they are
    saved in the state dict); the dynamics model has one per input kind and one for its target."""

    def __init__(self, size: int, eps: float) -> None:
        super().__init__()
        self.eps = float(eps)
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("std", torch.ones(size))

    def set(self, mean: np.ndarray | torch.Tensor, std: np.ndarray | torch.Tensor) -> None:
        """Install stats; std is floored at ``eps`` so constant features stay finite."""
        mean = torch.as_tensor(mean, dtype=torch.float32).reshape(self.mean.shape)
        std = torch.as_tensor(std, dtype=torch.float32).reshape(self.std.shape)
        if not (torch.isfinite(mean).all() and torch.isfinite(std).all()):
            raise ValueError("normalisation stats must be finite")
        self.mean.copy_(mean)
        self.std.copy_(std.clamp_min(self.eps))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def inverse(self, y: torch.Tensor) -> torch.Tensor:
        """Back from normalised units."""
        return y * self.std + self.mean


class RunningStats:
    """Float64 running mean/std over rows, for normalisation stats from training data."""

    def __init__(self, size: int) -> None:
        self.n = 0
        self.s = np.zeros(size)
        self.ss = np.zeros(size)

    def add(self, x: torch.Tensor | np.ndarray) -> None:
        """Accumulate rows (n, size)."""
        x = np.asarray(torch.as_tensor(x).detach().cpu(), dtype=np.float64)
        self.n += len(x)
        self.s += x.sum(0)
        self.ss += (x * x).sum(0)

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """(mean, std); ValueError if nothing was added."""
        if self.n == 0:
            raise ValueError("no rows were added to compute normalisation stats from")
        mean = self.s / self.n
        return mean, np.sqrt(np.maximum(self.ss / self.n - mean * mean, 0.0))


Minibatch = Callable[[np.ndarray], tuple[Any, torch.Tensor, torch.Tensor]]
"""samples (n, 2) -> (graph with nodes/edges/globals, target accelerations (N, 3), free (N,))."""


def normaliser_stats(
    samples: np.ndarray,
    minibatch: Minibatch,
    sizes: Mapping[str, int],
    seed: int,
    n_samples: int,
    batch: int,
) -> dict[str, dict[str, list[float]]]:
    """The dynamics normaliser's stats from ``n_samples`` of the training ``samples``.

    The samples are drawn with ``(seed, 11)`` without replacement and read ``batch`` at a time
    through ``minibatch`` (the trainer's graphs, without noise); node, edge and global inputs
    are standardised, targets (free vertices only) scaled but not centred, so that zero
    acceleration stays zero. Returns ``{kind: {"mean": [...], "std": [...]}}`` for each of
    ``STATS_KINDS`` (floats; std before ``Standardiser``'s floor).
    """
    rng = np.random.default_rng([seed, 11])
    k = min(n_samples, len(samples))
    pick = samples[rng.choice(len(samples), k, replace=False)]
    acc = {kind: RunningStats(int(sizes[kind])) for kind in STATS_KINDS}
    for i in range(0, len(pick), batch):
        g, target, free = minibatch(pick[i : i + batch])
        acc["node"].add(g.nodes)
        acc["edge"].add(g.edges)
        acc["global"].add(g.globals)
        acc["target"].add(target[free])
    out = {kind: acc[kind].result() for kind in STATS_KINDS}
    mean, std = out["target"]
    out["target"] = (np.zeros(3), np.sqrt(mean * mean + std * std))
    return {kind: {"mean": m.tolist(), "std": s.tolist()} for kind, (m, s) in out.items()}


def check_stats(stats: Any, sizes: Mapping[str, int]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``stats`` (as ``normaliser_stats`` returns it, or read back from JSON) as float64 arrays
    per kind, or ValueError naming the first kind or field that is missing, mis-sized or not a
    finite number."""
    if not isinstance(stats, Mapping):
        raise ValueError(f"normaliser stats must be a dict of {STATS_KINDS}, got {stats!r:.80}")
    missing = [kind for kind in STATS_KINDS if kind not in stats]
    if missing:
        raise ValueError(f"normaliser stats lack {missing}: expected the kinds {STATS_KINDS}")
    out = {}
    for kind in STATS_KINDS:
        part = stats[kind]
        pair = []
        for field in ("mean", "std"):
            values = part.get(field) if isinstance(part, Mapping) else None
            ok = isinstance(values, (list, tuple)) and len(values) == int(sizes[kind])
            ok = ok and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                for v in values
            )
            if not ok:
                raise ValueError(
                    f"normaliser stats {kind}.{field} must be a list of {sizes[kind]} finite "
                    f"numbers, got {values!r:.80}"
                )
            pair.append(np.asarray(values, dtype=np.float64))
        if (pair[1] < 0).any():
            raise ValueError(f"normaliser stats {kind}.std must be >= 0")
        out[kind] = (pair[0], pair[1])
    return out
