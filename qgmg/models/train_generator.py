"""Trainer of the diffusion model generator over plain arrays of (s_1, s_G, ω*) examples.

Paper, "Query-Guided Model Generator / Training": t ~ U{1..T}, ε ~ N(0, I), x_0 = 2ω* - 1, loss
||ε - ε_θ(√ᾱ_t x_0 + √(1-ᾱ_t) ε, s_1, s_G, t)||², batches of 64, 10% held out, stop once the
validation loss rises (here: ``patience`` epochs without a new best). The held-out queries are
whole push trajectories where the data says which (``GeneratorData.groups``): queries cut from
one trajectory share s1 and the push, and a sibling on the training side would flatter the
validation loss. The validation loss uses the same seeded (t, ε) draws every epoch, so epochs
are compared on equal terms. The loop itself (checkpoints, resume, early stop, ``loss.png``) is
``qgmg.models.training``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import zlib
from collections.abc import Iterator
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from qgmg import config
from qgmg.models.diffusion import diffusion_loss, to_signed
from qgmg.models.generator import GENERATOR_FORMAT, ModelGenerator
from qgmg.models.query_graph import QueryLayout, QueryScales
from qgmg.models.training import (
    LoopSpec,
    TrainResult,
    WeightAverage,
    clone_weights,
    fit,
    load_weights,
    resolve_device,
)

# Config keys a resume may change: how long to train, and how planning uses the samples (they
# do not shape the model or its training draws).
RESUMABLE = (
    "generator.max_epochs",
    "generator.patience",
    "generator.plot_every",
    "generator.votes",
    "generator.sample_steps",
)


@dataclass
class GeneratorData:
    """Training examples: query point clouds and their stage-2 ω*."""

    s1: np.ndarray  # (N, P, 3) float32 start particle positions
    sg: np.ndarray  # (N, P, 3) float32 goal particle positions
    ee1: np.ndarray  # (N, 3) float32 start end-effector positions
    eeg: np.ndarray  # (N, 3) float32 goal end-effector positions
    omega_star: np.ndarray  # (N, K) int8 in {0, 1}
    labels: np.ndarray | None = None  # (N,) int query class: stratifies the validation split
    # (N,) int64 id of the push trajectory each query was cut from: the validation split holds
    # out whole trajectories (sibling queries share s1 and the push). None: split by query.
    groups: np.ndarray | None = None

    def check(self, n_particles: int, k: int) -> None:
        """Raise ValueError naming the first array whose shape, dtype or values are wrong."""
        s1, sg, om = np.asarray(self.s1), np.asarray(self.sg), np.asarray(self.omega_star)
        if s1.ndim != 3 or s1.shape[1:] != (n_particles, 3):
            raise ValueError(f"s1 must be (N, P, 3) with P = {n_particles}, got {s1.shape}")
        n = s1.shape[0]
        if n < 1:
            raise ValueError("the generator needs at least one training example")
        if sg.shape != s1.shape:
            raise ValueError(f"sG must have the shape of s1 {s1.shape}, got {sg.shape}")
        if not (np.isfinite(s1).all() and np.isfinite(sg).all()):
            raise ValueError("s1 / sG hold non-finite positions")
        for name in ("ee1", "eeg"):
            ee = np.asarray(getattr(self, name))
            if ee.shape != (n, 3):
                raise ValueError(f"{name} must be (N, 3) = ({n}, 3), got {ee.shape}")
            if not np.isfinite(ee).all():
                raise ValueError(f"{name} holds non-finite positions")
        if om.shape != (n, k):
            raise ValueError(f"omega_star must be (N, K) = ({n}, {k}), got {om.shape}")
        if not np.issubdtype(om.dtype, np.integer) and om.dtype != bool:
            raise ValueError(f"omega_star must be an integer array, got dtype {om.dtype}")
        if not np.isin(om, (0, 1)).all():
            raise ValueError("omega_star must hold only 0/1 values")
        if self.labels is not None and np.asarray(self.labels).shape != (n,):
            raise ValueError(f"labels must be (N,) = ({n},), got {np.asarray(self.labels).shape}")
        if self.groups is not None:
            groups = np.asarray(self.groups)
            if groups.shape != (n,):
                raise ValueError(f"groups must be (N,) = ({n},), got {groups.shape}")
            if not np.issubdtype(groups.dtype, np.integer):
                raise ValueError(f"groups must be integer trajectory ids, got dtype {groups.dtype}")

    def __len__(self) -> int:
        return int(np.asarray(self.s1).shape[0])

    @classmethod
    def from_labels(cls, labels: Any) -> GeneratorData:
        """The examples of a ``qgmg.data.LabelDataset``, in its order: positions and ω* from its
        items, the query class (coded in sorted order) and trajectory id from its table."""
        names = ("s1_pos", "sg_pos", "s1_ee_pos", "sg_ee_pos", "omega_star")
        cols: dict[str, list[np.ndarray]] = {n: [] for n in names}
        for i in range(len(labels)):
            item = labels[i]
            for n in names:
                cols[n].append(item[n].numpy())
        table = labels.table
        classes = table.column("query_class_label").to_pylist()
        codes = {lab: i for i, lab in enumerate(sorted(set(classes)))}
        k = labels.k

        def stack(n: str, shape: tuple[int, ...], dtype: Any) -> np.ndarray:
            return np.stack(cols[n]).astype(dtype) if cols[n] else np.zeros(shape, dtype)

        return cls(
            s1=stack("s1_pos", (0, 0, 3), np.float32),
            sg=stack("sg_pos", (0, 0, 3), np.float32),
            ee1=stack("s1_ee_pos", (0, 3), np.float32),
            eeg=stack("sg_ee_pos", (0, 3), np.float32),
            omega_star=stack("omega_star", (0, k), np.int8),
            labels=np.asarray([codes[c] for c in classes], np.int64),
            groups=np.asarray(table.column("trajectory_id").to_pylist(), np.int64),
        )

    def fingerprint(self) -> int:
        """A CRC of ω* and the shapes, and of the trajectory ids where there are some: a resume
        must see the same examples, cut from the same trajectories (its stored split holds out
        whole ones). Without ``groups`` it is the CRC it always was."""
        om = np.ascontiguousarray(np.asarray(self.omega_star, dtype=np.int8))
        head = json.dumps([list(np.asarray(self.s1).shape), list(om.shape)]).encode()
        crc = zlib.crc32(om.tobytes(), zlib.crc32(head))
        if self.groups is not None:
            crc = zlib.crc32(np.ascontiguousarray(self.groups, dtype="<i8").tobytes(), crc)
        return crc

    def take(self, rows: np.ndarray) -> GeneratorData:
        """The examples ``rows`` (in that order), with their labels and trajectory ids."""
        rows = np.asarray(rows, dtype=np.int64)

        def pick(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else np.asarray(a)[rows]

        return GeneratorData(
            s1=pick(self.s1),
            sg=pick(self.sg),
            ee1=pick(self.ee1),
            eeg=pick(self.eeg),
            omega_star=pick(self.omega_star),
            labels=pick(self.labels),
            groups=pick(self.groups),
        )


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


def _layout(tree_or_layout: Any, cfg: config.Config) -> QueryLayout:
    if isinstance(tree_or_layout, QueryLayout):
        return tree_or_layout
    if hasattr(tree_or_layout, "rest") and hasattr(tree_or_layout, "segment"):
        return QueryLayout.from_tree(tree_or_layout, cfg)
    raise ValueError(
        f"expected a Tree or a QueryLayout, got {type(tree_or_layout).__name__} (BuildGraph's "
        "k-NN edges are built on the tree's rest pose, so a Resolution alone is not enough)"
    )


class GeneratorTask:
    """The generator's side of ``training.fit``: split, input scales, noised batches, loss."""

    name = "generator"
    fmt = GENERATOR_FORMAT
    loss_label = "||ε - ε_θ||² (per element)"

    def __init__(
        self, data: GeneratorData, layout: QueryLayout, cfg: config.Config, device: torch.device
    ) -> None:
        gcfg = cfg.generator
        self.cfg, self.layout, self.device = cfg, layout, device
        self.positions = layout.query_positions(data.s1, data.sg, data.ee1, data.eeg)  # once
        self.x0 = to_signed(np.asarray(data.omega_star, dtype=np.int8))
        self._fingerprint = data.fingerprint()
        train_idx, val_idx = split_indices(
            len(data), gcfg.val_frac, cfg.seed, data.labels, data.groups
        )
        scales = QueryScales.fit(layout, self.positions[train_idx])
        self.gen = ModelGenerator.create(layout, scales, cfg, device, seed=cfg.seed)
        self.rng = torch.Generator().manual_seed(cfg.seed)
        self._use_split(train_idx, val_idx)
        self._average()

    def _average(self, steps: int = 0) -> None:
        """A weight average of the current network (``generator.ema_decay``; none at 0)."""
        decay = self.cfg.generator.ema_decay
        self.average = WeightAverage(self.gen.net, decay, steps) if decay > 0 else None

    def _averaged(self):
        """A block in which the network holds the weights that are validated and kept."""
        return self.average.swapped() if self.average is not None else nullcontext()

    def _use_split(self, train_idx: np.ndarray, val_idx: np.ndarray) -> None:
        """Fix the split and the validation draws (the same every epoch and after a resume)."""
        self.train_idx, self.val_idx = train_idx, val_idx
        reps = self.cfg.generator.val_repeats
        vgen = torch.Generator().manual_seed(self.cfg.seed + 1)
        n_rows = len(val_idx) * reps
        self.val_draws = (
            torch.randint(1, self.gen.schedule.steps + 1, (n_rows,), generator=vgen),
            torch.randn(n_rows, self.layout.n_segments, generator=vgen),
        )

    @property
    def module(self) -> torch.nn.Module:
        """ε_θ, the network trained."""
        return self.gen.net

    def start(self) -> None:
        """Nothing to prepare: the input scales are fitted on the training split up front."""

    def n_batches(self) -> int:
        """Batches of ``generator.batch`` training examples per epoch."""
        return math.ceil(len(self.train_idx) / self.cfg.generator.batch)

    def lr_at(self, epoch: int) -> float:
        """A constant ``generator.lr``."""
        return self.cfg.generator.lr

    def train_batches(self, epoch: int) -> Iterator[tuple[torch.Tensor, int]]:
        """The epoch's shuffled batches, each with fresh (t, ε) draws from the run's generator."""
        dev, k, bs = self.device, self.layout.n_segments, self.cfg.generator.batch
        order = torch.randperm(len(self.train_idx), generator=self.rng).numpy()
        for a in range(0, len(order), bs):
            rows = self.train_idx[order[a : a + bs]]
            batch = self.gen.batches.build(self.positions[rows])
            t = torch.randint(1, self.gen.schedule.steps + 1, (len(rows),), generator=self.rng)
            eps = torch.randn(len(rows), k, generator=self.rng)
            x0 = self.x0[rows].to(dev)
            loss = diffusion_loss(
                self.gen.net, self.gen.schedule, batch, x0, t.to(dev), eps.to(dev)
            )
            yield loss, len(rows)

    def after_step(self) -> None:
        """Update the weight average, if there is one."""
        if self.average is not None:
            self.average.update()

    @torch.no_grad()
    def validate(self) -> float:
        """Mean loss over the held-out queries, each with ``val_repeats`` fixed (t, ε) draws, of
        the weights that would be kept (the average, with ``generator.ema_decay``)."""
        if len(self.val_idx) == 0:
            return math.nan
        with self._averaged():
            return self._validate()

    def _validate(self) -> float:
        gen, repeats = self.gen, self.cfg.generator.val_repeats
        t_all, eps_all = self.val_draws
        total, count = 0.0, 0
        per = max(1, self.cfg.generator.batch // repeats)  # queries per forward (each repeated)
        for a in range(0, len(self.val_idx), per):
            idx = self.val_idx[a : a + per]
            rows = slice(a * repeats, (a + len(idx)) * repeats)
            batch = gen.batches.build(self.positions[idx], repeats=repeats)
            x = self.x0[idx].to(self.device).repeat_interleave(repeats, 0)
            t = t_all[rows].to(self.device)
            eps = eps_all[rows].to(self.device)
            loss = diffusion_loss(gen.net, gen.schedule, batch, x, t, eps)
            total += float(loss) * x.numel()
            count += x.numel()
        return total / count

    def fingerprint(self) -> int:
        """The examples' checksum (ω* and the shapes)."""
        return self._fingerprint

    def save(self, path: Path, meta: dict[str, Any], resume: dict[str, Any] | None) -> None:
        """A generator checkpoint of the weights it samples with: the average where there is
        one (a resume's own weights are in ``state``)."""
        with self._averaged():
            self.gen.save(path, meta, resume)

    def state(self) -> dict[str, Any]:
        """The random generator of the batches' draws, the split and, with a weight average,
        the weights being trained and the average's step count."""
        out = {
            "rng": self.rng.get_state(),
            "train_idx": torch.from_numpy(self.train_idx),
            "val_idx": torch.from_numpy(self.val_idx),
        }
        if self.average is not None:
            # Copies: ``save`` writes this state while the network holds the average.
            out["weights"] = clone_weights(self.gen.net)
            out["average_steps"] = self.average.steps
        return out

    def restore(self, blob: dict[str, Any]) -> None:
        """The stored weights, input scales, split and draws: authoritative for a resume."""
        stored = QueryLayout.from_dict(blob["model"]["layout"])
        same = all(
            np.array_equal(getattr(stored, a), getattr(self.layout, a))
            for a in ("particles", "segment", "mesh_senders", "mesh_receivers")
        )
        if not same or stored.n_particles != self.layout.n_particles:
            raise ValueError("out_dir holds a generator run for another tree or graph resolution")
        self.gen = ModelGenerator.from_checkpoint(blob, self.device)
        self.gen.cfg = self.cfg  # a resume may change the RESUMABLE keys
        st = blob["resume"]["task"]
        self.rng.set_state(st["rng"])
        self._use_split(st["train_idx"].numpy(), st["val_idx"].numpy())
        # The checkpoint's weights are the average (what samples); training goes on from its
        # own weights, kept beside it.
        self._average(int(st.get("average_steps", 0)))  # absent where there is no average
        if self.average is not None:  # ema_decay is guarded: this run stored its weights
            load_weights(self.gen.net, st["weights"])

    def load_best(self, path: Path) -> ModelGenerator:
        """The best checkpoint's generator, on the device."""
        return ModelGenerator.load(path, self.device)

    def finish(self, best: Any, out_dir: Path) -> tuple[dict[str, Any], dict[str, Path]]:
        """The split's sizes (no pictures beyond the loss curve)."""
        return {"n_train": len(self.train_idx), "n_val": len(self.val_idx)}, {}


def fit_generator(
    data: GeneratorData,
    tree_or_layout: Any,
    cfg: config.Config,
    out_dir: str | Path,
    *,
    device: str | torch.device = "cpu",
    progress: bool = True,
    seed: int | None = None,
) -> TrainResult:
    """Train ε_θ on ``data`` (resuming from ``out_dir/last.pt`` if there); returns the best model.

    ``tree_or_layout`` is the Tree the examples come from (or its ``QueryLayout``). ``seed``, if
    given, is the training seed instead of ``cfg.seed`` (the network's initial weights, the split,
    the batches' and the validation's draws): it replaces ``cfg.seed`` in the config the
    checkpoints record, so a resume with another seed is refused. None (or ``cfg.seed``) trains
    exactly what ``cfg`` alone does.
    """
    if seed is not None and check_seed(seed) != cfg.seed:
        cfg = dataclasses.replace(cfg, seed=int(seed))
    layout = _layout(tree_or_layout, cfg)
    data.check(layout.n_particles, layout.n_segments)
    task = GeneratorTask(data, layout, cfg, resolve_device(device))
    spec = LoopSpec.from_section(cfg.generator, ("generator",), RESUMABLE)
    return fit(task, spec, out_dir, progress=progress)
