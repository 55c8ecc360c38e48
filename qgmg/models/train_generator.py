"""Trainer of the diffusion model generator over plain arrays of (s_1, s_G, ω*) examples.

Paper, "Query-Guided Model Generator / Training": t ~ U{1..T}, ε ~ N(0, I), x_0 = 2ω* - 1, loss
||ε - ε_θ(√ᾱ_t x_0 + √(1-ᾱ_t) ε, s_1, s_G, t)||², batches of 64, 10% held out, stop once the
validation loss rises (here: ``patience`` epochs without a new best). The held-out queries are
whole push trajectories where the data says which (``GeneratorData.groups``): queries cut from
one trajectory share s1 and the push, and a sibling on the training side would flatter the
validation loss. The validation loss uses the same seeded (t, ε) draws every epoch, so epochs
are compared on equal terms. Each epoch also samples ω for the held-out queries (seeded, with
``generator.fit_steps`` reverse steps and ``votes`` samples each) and logs how they fit ω*
(``qgmg.models.fit``); with ``generator.select = "fit"`` that fit, not the loss, picks the kept
weights and the early stop. The loop itself (checkpoints, resume, early stop, ``loss.png``) is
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
from qgmg.models.fit import contact_omegas, fit_figures, sample_omegas
from qgmg.models.generator import GENERATOR_FORMAT, ModelGenerator
from qgmg.models.generator_split import check_seed, train_split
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

# With select = "fit", the score is 1 - agreement plus this times the validation loss: ties in
# agreement (a count over few held-out segments) go to the lower loss (weight; chosen).
FIT_TIE_BREAK = 1e-3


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


def _contact(
    data: GeneratorData, layout: QueryLayout, cfg: config.Config, tree: Any = None
) -> np.ndarray | None:
    """The ``contact`` rule's ω (N, K) of the examples on ``tree`` (None: ``cfg``'s), or None
    where that is not the layout's tree (no fit figures then)."""
    from qgmg.sim.tree import make_tree

    tree = make_tree(cfg.tree) if tree is None else tree
    if tree.n_particles != layout.n_particles or tree.n_segments != layout.n_segments:
        return None
    return contact_omegas(tree, cfg, np.asarray(data.s1), np.asarray(data.ee1))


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
    # the y label of loss.png, by generator.target
    LOSS_LABELS = {"eps": "||ε - ε_θ||² (per element)", "x0": "BCE(ω, σ(ℓ_θ)) (per element)"}

    def __init__(
        self,
        data: GeneratorData,
        layout: QueryLayout,
        cfg: config.Config,
        device: torch.device,
        scales: QueryScales | None = None,  # fitted on the training split when not given
        tree: Any = None,  # the examples' Tree, for the contact rule (None: cfg's)
    ) -> None:
        self.cfg, self.layout, self.device = cfg, layout, device
        self.target = cfg.generator.target
        self.loss_label = self.LOSS_LABELS[self.target]
        self.positions = layout.query_positions(data.s1, data.sg, data.ee1, data.eeg)  # once
        self.x0 = to_signed(np.asarray(data.omega_star, dtype=np.int8))
        self._fingerprint = data.fingerprint()
        self.omega_star = np.asarray(data.omega_star, dtype=np.int8)
        self.contact = _contact(data, layout, cfg, tree)
        train_idx, val_idx = train_split(data, cfg)
        scales = QueryScales.fit(layout, self.positions[train_idx]) if scales is None else scales
        self.gen = ModelGenerator.create(layout, scales, cfg, device, seed=cfg.seed)
        self.last_val = math.nan  # the latest validation loss (the fit score's tie-break)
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
                self.gen.net, self.gen.schedule, batch, x0, t.to(dev), eps.to(dev), self.target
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
            self.last_val = self._validate()
        return self.last_val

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
            loss = diffusion_loss(gen.net, gen.schedule, batch, x, t, eps, self.target)
            total += float(loss) * x.numel()
            count += x.numel()
        return total / count

    @torch.no_grad()
    def epoch_figures(self) -> dict[str, float]:
        """How the kept weights' ω fit the held-out ω* (``qgmg.models.fit``, scalars only), and
        with ``generator.select = "fit"`` the ``score`` that picks the best epoch."""
        if len(self.val_idx) == 0 or self.contact is None:
            return {}
        g = self.cfg.generator
        with self._averaged():
            sampled = sample_omegas(
                self.gen, self.positions[self.val_idx], g.votes, g.fit_steps, self.cfg.seed + 2
            )
        figs = fit_figures(sampled, self.omega_star[self.val_idx], self.contact[self.val_idx])
        out = {f"val_{k}": v for k, v in figs.items() if isinstance(v, float)}
        if g.select == "fit":
            last = self.last_val if math.isfinite(self.last_val) else 0.0
            out["score"] = 1.0 - figs["agreement"] + FIT_TIE_BREAK * last
        return out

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
        """The split's sizes and the best model's fit to the held-out ω* with the sampling the
        planner uses (``votes``, ``sample_steps``); no pictures beyond the loss curve."""
        out: dict[str, Any] = {"n_train": len(self.train_idx), "n_val": len(self.val_idx)}
        if len(self.val_idx) and self.contact is not None:
            g = self.cfg.generator
            pos = self.positions[self.val_idx]
            sampled = sample_omegas(best, pos, g.votes, g.sample_steps, self.cfg.seed + 2)
            val = self.omega_star[self.val_idx]
            out["val_fit"] = fit_figures(sampled, val, self.contact[self.val_idx])
        return out, {}


def fit_generator(
    data: GeneratorData,
    tree_or_layout: Any,
    cfg: config.Config,
    out_dir: str | Path,
    *,
    device: str | torch.device = "cpu",
    progress: bool = True,
    seed: int | None = None,
    scales: QueryScales | None = None,
) -> TrainResult:
    """Train ε_θ on ``data`` (resuming from ``out_dir/last.pt`` if there); returns the best model.

    ``tree_or_layout`` is the Tree the examples come from (or its ``QueryLayout``). ``seed``, if
    given, is the training seed instead of ``cfg.seed`` (the network's initial weights, the split,
    the batches' and the validation's draws): it replaces ``cfg.seed`` in the config the
    checkpoints record, so a resume with another seed is refused. None (or ``cfg.seed``) trains
    exactly what ``cfg`` alone does. ``scales``: the input scales ``input_scales`` fits, if
    computed beforehand (the run's ``stats.json``).
    """
    if seed is not None and check_seed(seed) != cfg.seed:
        cfg = dataclasses.replace(cfg, seed=int(seed))
    layout = _layout(tree_or_layout, cfg)
    data.check(layout.n_particles, layout.n_segments)
    tree = None if isinstance(tree_or_layout, QueryLayout) else tree_or_layout
    task = GeneratorTask(data, layout, cfg, resolve_device(device), scales, tree)
    spec = LoopSpec.from_section(cfg.generator, ("generator",), RESUMABLE)
    return fit(task, spec, out_dir, progress=progress)


def input_scales(data: GeneratorData, tree_or_layout: Any, cfg: config.Config) -> QueryScales:
    """The input scales ``fit_generator`` fits on ``data``'s training split under ``cfg``."""
    layout = _layout(tree_or_layout, cfg)
    positions = layout.query_positions(data.s1, data.sg, data.ee1, data.eeg)
    return QueryScales.fit(layout, positions[train_split(data, cfg)[0]])
