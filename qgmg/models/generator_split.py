"""Which labels the generator trains on and which it validates on: seeded splits that hold out
whole push trajectories, stratified by class, and nested seeded subsets of trajectories."""

from __future__ import annotations

from typing import Any

import numpy as np

from qgmg import config


def split_indices(
    n: int,
    val_frac: float,
    seed: int,
    labels: np.ndarray | None = None,
    groups: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Seeded train/validation split of about round(val_frac * n) examples (sorted row indices).

    Without ``groups``, by example: exactly that many held out; with labels, the held-out
    count is shared over the classes in proportion (largest remainder), one kept for training each.

    With ``groups`` ((N,) ids, e.g. the push trajectory each query was cut from), whole groups are
    held out, so no group is on both sides (``_split_groups``).
    """
    if not 0.0 <= val_frac < 1.0:
        raise ValueError(f"val_frac must be in [0, 1), got {val_frac}")
    if groups is not None:
        return _split_groups(n, val_frac, seed, labels, groups)
    rng = np.random.default_rng(seed)
    lab = np.zeros(n, dtype=np.int64) if labels is None else np.asarray(labels)
    classes = np.unique(lab)
    groups = [rng.permutation(np.flatnonzero(lab == c)) for c in classes]
    sizes = np.array([len(g) for g in groups])
    room = sizes - 1  # every class keeps a training example
    total = min(int(round(val_frac * n)), int(room.sum()))
    share = val_frac * sizes
    quota = np.minimum(np.floor(share).astype(np.int64), room)
    while quota.sum() < total:
        gap = np.where(quota < room, share - quota, -np.inf)
        quota[int(np.argmax(gap))] += 1
    val = [g[:q] for g, q in zip(groups, quota, strict=True)]
    val_idx = np.sort(np.concatenate(val)).astype(np.int64)
    train_idx = np.setdiff1d(np.arange(n), val_idx).astype(np.int64)
    return train_idx, val_idx


def _split_groups(
    n: int, val_frac: float, seed: int, labels: np.ndarray | None, groups: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``split_indices`` by whole groups, stratified by class as far as whole groups allow.

    Each group counts for the class most of its examples have (ties: the lowest class). Each
    class's groups are drawn in a seeded order; groups are then held out one at a time, each from
    the class whose held-out examples fall furthest below its share (val_frac x the examples of
    its groups), and only while that brings the held-out total nearer round(val_frac * n) (if the
    neediest class's next group overshoots, the next neediest is tried). Each class keeps at
    least its last group for training, so every class with a group of its own keeps training
    examples (a class that is the majority of no group may end up held out entirely). The split
    depends only on the seed and on which examples each group holds, not on the rows' order.
    """
    g = np.asarray(groups)
    if g.shape != (n,):
        raise ValueError(f"groups must be (N,) = ({n},), got {g.shape}")
    lab = np.zeros(n, dtype=np.int64) if labels is None else np.asarray(labels)
    if lab.shape != (n,):
        raise ValueError(f"labels must be (N,) = ({n},), got {lab.shape}")
    _, of_group = np.unique(g, return_inverse=True)
    classes, of_class = np.unique(lab, return_inverse=True)
    n_groups, n_classes = int(of_group.max(initial=-1)) + 1, len(classes)
    sizes = np.bincount(of_group, minlength=n_groups)
    counts = np.zeros((n_groups, n_classes), dtype=np.int64)
    np.add.at(counts, (of_group, of_class), 1)
    group_class = counts.argmax(axis=1)  # majority class of each group (ties: the lowest)
    rng = np.random.default_rng(seed)
    queues = [rng.permutation(np.flatnonzero(group_class == c)) for c in range(n_classes)]
    share = val_frac * np.bincount(group_class, weights=sizes, minlength=n_classes)
    held = np.zeros(n_classes)
    taken = np.zeros(n_classes, dtype=np.int64)  # groups held out per class (queue prefixes)
    target, total = int(round(val_frac * n)), 0
    while True:
        room = [c for c in range(n_classes) if taken[c] < len(queues[c]) - 1]
        room.sort(key=lambda c: held[c] - share[c])  # neediest first (stable: ties by class)
        for c in room:
            size = int(sizes[queues[c][taken[c]]])
            if abs(total + size - target) < abs(total - target):
                taken[c] += 1
                held[c] += size
                total += size
                break
        else:
            break
    out = np.concatenate([q[:t] for q, t in zip(queues, taken, strict=True)] + [np.empty(0, int)])
    is_val = np.isin(of_group, out)
    return np.flatnonzero(~is_val).astype(np.int64), np.flatnonzero(is_val).astype(np.int64)


# The stream of the label subset's draws (``trajectory_subset``): apart from the split's.
_SUBSET_STREAM = 0x5B5E7


def trajectory_subset(groups: np.ndarray, fraction: float, seed: int) -> np.ndarray:
    """Sorted rows of a seeded subset of whole groups (trajectories) holding about ``fraction``
    of the rows; ``fraction`` 1.0 is every row.

    The groups are put in one seeded order (it depends only on the seed and the set of group
    ids), and the subset is the prefix of that order whose row count is nearest fraction * N (at
    least one group; ties: the shorter). Subsets are nested: for one seed, the groups of a smaller
    fraction are among those of a larger one. Another seed draws another order.
    """
    g = np.asarray(groups)
    if g.ndim != 1 or len(g) == 0:
        raise ValueError(f"groups must be a non-empty (N,) array, got shape {g.shape}")
    fraction = check_fraction(fraction, len(g))
    if fraction == 1.0:
        return np.arange(len(g), dtype=np.int64)
    ids, of_group = np.unique(g, return_inverse=True)
    order = np.random.default_rng([int(seed), _SUBSET_STREAM]).permutation(len(ids))
    cum = np.cumsum(np.bincount(of_group, minlength=len(ids))[order])
    k = int(np.argmin(np.abs(cum - fraction * len(g)))) + 1  # first minimum: the shorter prefix
    return np.flatnonzero(np.isin(of_group, order[:k])).astype(np.int64)


def check_fraction(fraction: float, n: int | None = None) -> float:
    """``fraction`` as a float in (0, 1] (that leaves at least one of ``n`` labels, if given), or
    ValueError naming it."""
    if isinstance(fraction, bool) or not isinstance(fraction, (int, float, np.floating)):
        raise ValueError(f"fraction must be a number in (0, 1], got {fraction!r}")
    fraction = float(fraction)
    if not 0.0 < fraction <= 1.0:  # NaN fails too
        raise ValueError(f"fraction must be in (0, 1] (1.0 = all labels), got {fraction!r}")
    if n is not None and fraction * n < 1.0:
        raise ValueError(
            f"fraction={fraction!r} of {n} labels leaves less than one label to train on; "
            f"the smallest fraction for {n} labels is {1.0 / n:.3g}"
        )
    return fraction


def check_seed(seed: Any) -> int:
    """``seed`` as an int in the config's seed range, or ValueError naming it."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    if not 0 <= int(seed) <= _MAX_SEED:
        raise ValueError(f"seed must be in [0, {_MAX_SEED}], got {seed}")
    return int(seed)


_MAX_SEED = 2**31 - 1  # the range of Config.seed


def train_split(data: Any, cfg: config.Config) -> tuple[np.ndarray, np.ndarray]:
    """The (training, validation) example indices of a ``GeneratorData`` under ``cfg`` (its
    seed): whole trajectories held out, stratified by class."""
    return split_indices(len(data), cfg.generator.val_frac, cfg.seed, data.labels, data.groups)
