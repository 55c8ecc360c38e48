"""Trainer of the diffusion model generator over plain arrays of (s_1, s_G, ω*) examples.

Paper, "Query-Guided Model Generator / Training": t ~ U{1..T}, ε ~ N(0, I), x_0 = 2ω* - 1, loss
||ε - ε_θ(√ᾱ_t x_0 + √(1-ᾱ_t) ε, s_1, s_G, t)||², batches of 64, 10% held out, stop once the
validation loss rises (here: ``patience`` epochs without a new best). The validation loss uses the
same seeded (t, ε) draws every epoch, so epochs are compared on equal terms.

``out_dir`` receives ``last.pt`` (weights + optimiser + RNG + history, every epoch), ``best.pt``
(the best validation weights) and ``generator_loss.png``; a rerun resumes from ``last.pt``.
"""

from __future__ import annotations

import json
import math
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from qgmg import config as C
from qgmg.models.generator import (
    FORMAT_VERSION,
    ModelGenerator,
    Normaliser,
    QueryLayout,
    Schedule,
    q_sample,
    to_signed,
)

LAST, BEST, PLOT = "last.pt", "best.pt", "generator_loss.png"
# Config fields that may change between a run and its resume (they do not shape the model).
_RESUMABLE = ("max_epochs", "patience")


@dataclass
class GeneratorData:
    """Training examples: query point clouds and their stage-2 ω*."""

    s1: np.ndarray  # (N, P, 3) float32 start particle positions
    sg: np.ndarray  # (N, P, 3) float32 goal particle positions
    ee1: np.ndarray  # (N, 3) float32 start end-effector positions
    eeg: np.ndarray  # (N, 3) float32 goal end-effector positions
    omega_star: np.ndarray  # (N, K) int8 in {0, 1}
    labels: np.ndarray | None = None  # (N,) int query class: stratifies the validation split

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

    def __len__(self) -> int:
        return int(np.asarray(self.s1).shape[0])

    def fingerprint(self) -> int:
        """A CRC of ω* and the shapes: a resume must see the same examples."""
        om = np.ascontiguousarray(np.asarray(self.omega_star, dtype=np.int8))
        head = json.dumps([list(np.asarray(self.s1).shape), list(om.shape)]).encode()
        return zlib.crc32(om.tobytes(), zlib.crc32(head))


@dataclass
class TrainResult:
    """What a training run produced (paths inside ``out_dir``) and how it went."""

    generator: ModelGenerator  # the best-validation weights, loaded
    best_path: Path
    last_path: Path
    plot_path: Path
    history: list[dict[str, float]]  # per epoch: epoch, train, val, seconds
    best_epoch: int
    best_val: float
    stopped_early: bool
    resumed: bool
    n_train: int
    n_val: int
    seconds: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


def split_indices(
    n: int, val_frac: float, seed: int, labels: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Seeded train/validation split of round(val_frac * n) examples; with labels, the held-out
    count is shared over the classes in proportion (largest remainder), one kept for training each.
    """
    if not 0.0 <= val_frac < 1.0:
        raise ValueError(f"val_frac must be in [0, 1), got {val_frac}")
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


def diffusion_loss(
    net: torch.nn.Module,
    schedule: Schedule,
    batch: Any,
    x0: torch.Tensor,
    t: torch.Tensor,
    noise: torch.Tensor,
) -> torch.Tensor:
    """The simplified DDPM loss mean ||ε - ε_θ(x_t, s_1, s_G, t)||² over a batch (per element)."""
    x_t = q_sample(schedule, x0, t, noise)
    return torch.mean((net(x_t, t, batch) - noise) ** 2)


def plot_losses(history: list[dict[str, float]], path: Path) -> None:
    """Training and validation loss per epoch as a PNG (no pyplot state, safe in workers)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ep = [h["epoch"] for h in history]
    ax.plot(ep, [h["train"] for h in history], label="train")
    val = [h["val"] for h in history]
    if any(math.isfinite(v) for v in val):
        ax.plot(ep, val, label="validation")
        best = int(np.nanargmin(np.where(np.isfinite(val), val, np.nan)))
        ax.axvline(ep[best], color="grey", ls=":", lw=1, label=f"best (epoch {int(ep[best])})")
    ax.set_xlabel("epoch")
    ax.set_ylabel("||ε - ε_θ||² (per element)")
    ax.set_yscale("log")
    ax.set_title("diffusion model generator")
    ax.legend()
    fig.subplots_adjust(left=0.14, right=0.97, bottom=0.12, top=0.92)  # tight_layout is slow
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp)
    tmp.replace(path)


def resolve_device(device: str | torch.device) -> torch.device:
    """``auto`` -> CUDA when present, else CPU; anything else as given."""
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def _layout(tree_or_layout: Any, cfg: C.Config) -> QueryLayout:
    if isinstance(tree_or_layout, QueryLayout):
        return tree_or_layout
    if hasattr(tree_or_layout, "rest") and hasattr(tree_or_layout, "segment"):
        return QueryLayout.from_tree(tree_or_layout, cfg)
    raise ValueError(
        f"expected a Tree or a QueryLayout, got {type(tree_or_layout).__name__} (BuildGraph's "
        "k-NN edges are built on the tree's rest pose, so a Resolution alone is not enough)"
    )


def _check_resume(ckpt: dict[str, Any], cfg: C.Config, layout: QueryLayout, fp: int) -> None:
    if ckpt.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"out_dir holds a generator checkpoint of format_version "
            f"{ckpt.get('format_version')!r}; this code writes {FORMAT_VERSION}: "
            "use a fresh out_dir"
        )
    old = C.from_dict(json.loads(ckpt["config"]))
    for f in C.GeneratorConfig.__dataclass_fields__:
        if f in _RESUMABLE:
            continue
        a, b = getattr(old.generator, f), getattr(cfg.generator, f)
        if a != b:
            raise ValueError(
                f"out_dir holds a generator run with generator.{f}={a!r}, not {b!r}; "
                "use a fresh out_dir to train with another config"
            )
    if old.seed != cfg.seed:
        raise ValueError(f"out_dir holds a run with seed {old.seed}, not {cfg.seed}")
    stored = QueryLayout.from_dict(ckpt["layout"])
    same = all(
        np.array_equal(getattr(stored, a), getattr(layout, a))
        for a in ("particles", "segment", "mesh_senders", "mesh_receivers")
    )
    if not same or stored.n_particles != layout.n_particles:
        raise ValueError("out_dir holds a generator run for another tree or graph resolution")
    if ckpt["trainer"]["data_fingerprint"] != fp:
        raise ValueError("out_dir holds a generator run trained on other examples")


@torch.no_grad()
def _validation_loss(
    gen: ModelGenerator,
    positions: np.ndarray,
    x0: torch.Tensor,
    draws: tuple[torch.Tensor, torch.Tensor],
    batch_size: int,
    repeats: int,
) -> float:
    """Mean loss over the held-out queries, each with ``repeats`` fixed (t, ε) draws."""
    gen.net.eval()
    t_all, eps_all = draws
    total, count = 0.0, 0
    per = max(1, batch_size // repeats)  # queries per forward (each repeated)
    for a in range(0, len(positions), per):
        pos = positions[a : a + per]
        rows = slice(a * repeats, (a + len(pos)) * repeats)
        batch = gen.batches.build(pos, repeats=repeats)
        x = x0[a : a + len(pos)].repeat_interleave(repeats, 0)
        t = t_all[rows].to(gen.device)
        eps = eps_all[rows].to(gen.device)
        loss = diffusion_loss(gen.net, gen.schedule, batch, x, t, eps)
        total += float(loss) * x.numel()
        count += x.numel()
    return total / count


def train_generator(
    data: GeneratorData,
    tree_or_layout: Any,
    cfg: C.Config,
    out_dir: str | Path,
    *,
    device: str | torch.device = "cpu",
    progress: bool = True,
) -> TrainResult:
    """Train ε_θ on ``data`` (resuming from ``out_dir/last.pt`` if there); returns the best model.

    ``tree_or_layout`` is the Tree the examples come from (or its ``QueryLayout``).
    """
    from tqdm.auto import tqdm

    start = time.perf_counter()
    gcfg = cfg.generator
    dev = resolve_device(device)
    layout = _layout(tree_or_layout, cfg)
    data.check(layout.n_particles, layout.n_segments)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    last_path, best_path, plot_path = out / LAST, out / BEST, out / PLOT

    positions = layout.query_positions(data.s1, data.sg, data.ee1, data.eeg)  # built once
    x0_all = to_signed(np.asarray(data.omega_star, dtype=np.int8))
    fp = data.fingerprint()
    train_idx, val_idx = split_indices(len(data), gcfg.val_frac, cfg.seed, data.labels)
    norm = Normaliser.fit(layout, positions[train_idx])
    gen = ModelGenerator.create(layout, norm, cfg, dev, seed=cfg.seed)
    opt = torch.optim.Adam(gen.net.parameters(), lr=gcfg.lr)
    rng = torch.Generator().manual_seed(cfg.seed)
    history: list[dict[str, float]] = []
    best_val, best_epoch, stopped, resumed = math.inf, 0, False, False

    if last_path.exists():
        try:
            ckpt = torch.load(last_path, map_location="cpu", weights_only=True)
        except Exception as e:  # truncated or foreign: refuse rather than silently restart
            raise ValueError(f"{last_path}: not a readable generator checkpoint ({e})") from e
        _check_resume(ckpt, cfg, layout, fp)
        tr = ckpt["trainer"]
        # The stored normaliser and split are authoritative for a resumed run.
        gen = ModelGenerator.from_checkpoint(ckpt, dev)
        gen.cfg = cfg  # allow a new max_epochs / patience
        opt = torch.optim.Adam(gen.net.parameters(), lr=gcfg.lr)
        opt.load_state_dict(ckpt["optimizer"])
        rng.set_state(tr["rng"])
        history = [dict(h) for h in tr["history"]]
        best_val, best_epoch, stopped = (
            float(tr["best_val"]),
            int(tr["best_epoch"]),
            bool(tr["stopped"]),
        )
        train_idx, val_idx = tr["train_idx"].numpy(), tr["val_idx"].numpy()
        resumed = True

    # Validation draws: fixed per run (same seed every epoch and after a resume).
    reps = gcfg.val_repeats
    vgen = torch.Generator().manual_seed(cfg.seed + 1)
    n_rows = len(val_idx) * reps
    val_draws = (
        torch.randint(1, gen.schedule.steps + 1, (n_rows,), generator=vgen),
        torch.randn(n_rows, layout.n_segments, generator=vgen),
    )
    val_pos, val_x0 = positions[val_idx], x0_all[val_idx].to(dev)
    tr_pos = positions[train_idx]
    tr_x0 = x0_all[train_idx].to(dev)

    def save_last(epoch: int) -> None:
        extra = {
            "optimizer": opt.state_dict(),
            "trainer": {
                "epoch": epoch,
                "history": history,
                "best_val": best_val,
                "best_epoch": best_epoch,
                "stopped": stopped,
                "rng": rng.get_state(),
                "train_idx": torch.from_numpy(train_idx),
                "val_idx": torch.from_numpy(val_idx),
                "data_fingerprint": fp,
            },
        }
        gen.save(last_path, extra)

    first = len(history) + 1
    epochs = range(first, gcfg.max_epochs + 1) if not stopped else range(0)
    bar = tqdm(epochs, desc="generator", unit="epoch", disable=not progress, dynamic_ncols=True)
    for epoch in bar:
        t0 = time.perf_counter()
        gen.net.train()
        order = torch.randperm(len(train_idx), generator=rng).numpy()
        total, count = 0.0, 0
        for a in range(0, len(order), gcfg.batch):
            rows = order[a : a + gcfg.batch]
            batch = gen.batches.build(tr_pos[rows])
            x0 = tr_x0[rows]
            t = torch.randint(1, gen.schedule.steps + 1, (len(rows),), generator=rng)
            eps = torch.randn(len(rows), layout.n_segments, generator=rng)
            loss = diffusion_loss(gen.net, gen.schedule, batch, x0, t.to(dev), eps.to(dev))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if gcfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(gen.net.parameters(), gcfg.grad_clip)
            opt.step()
            total += loss.item() * len(rows)
            count += len(rows)
        train_loss = total / count
        if len(val_idx):
            val_loss = _validation_loss(gen, val_pos, val_x0, val_draws, gcfg.batch, reps)
        else:
            val_loss = math.nan
        score = val_loss if len(val_idx) else train_loss  # no held-out set: track training loss
        history.append(
            {
                "epoch": float(epoch),
                "train": train_loss,
                "val": val_loss,
                "seconds": time.perf_counter() - t0,
            }
        )
        if score < best_val:
            best_val, best_epoch = score, epoch
            gen.save(best_path, {"trainer": {"epoch": epoch, "val": score}})
        stopped = epoch - best_epoch >= gcfg.patience
        save_last(epoch)
        if epoch % gcfg.plot_every == 0 or stopped or epoch == gcfg.max_epochs:
            plot_losses(history, plot_path)
        bar.set_postfix(
            train=f"{train_loss:.4f}", val=f"{val_loss:.4f}", best=f"{best_val:.4f}", refresh=False
        )
        if stopped:
            break
    bar.close()
    if not plot_path.exists():
        plot_losses(history, plot_path)
    best = ModelGenerator.load(best_path, dev)
    return TrainResult(
        generator=best,
        best_path=best_path,
        last_path=last_path,
        plot_path=plot_path,
        history=history,
        best_epoch=best_epoch,
        best_val=best_val,
        stopped_early=stopped,
        resumed=resumed,
        n_train=len(train_idx),
        n_val=len(val_idx),
        seconds=time.perf_counter() - start,
    )
