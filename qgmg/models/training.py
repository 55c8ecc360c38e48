"""The one trainer skeleton both models use: epochs, validation, early stop, resume, progress.

A model's trainer is a ``Task``: it owns the data, the network, its own random draws and what a
batch's loss is; ``fit`` owns everything else, the same way for every model:

- Adam (fused where the device has the kernel) over ``task.module``'s parameters, the learning
  rate of each epoch from ``task.lr_at``, gradient clipping, and ``task.after_step`` after every
  optimiser step (where a task keeps a ``WeightAverage``);
- after each epoch the validation loss (the training loss when nothing is held out), or the
  ``score`` of a task's optional ``epoch_figures`` (lower is better), decides the best epoch;
  the figures' other entries join the epoch's history. An improvement must beat the best by the
  fraction ``min_improvement``, and ``patience`` epochs without one stop the run early;
- ``best.pt`` at each new best, ``last.pt`` after every epoch with the optimiser, the loop's and
  the task's state; a rerun in the same folder resumes from ``last.pt``, and refuses (with an
  error naming the key) a config or data that differ from the stored run's, except the keys a
  resume may change;
- a tqdm bar over batches (or nothing), and ``loss.png``: training and validation loss per epoch.

Epochs are numbered from 1; ``best_epoch`` 0 means no epoch has scored yet.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn

from qgmg import config
from qgmg.models.checkpoint import Format, checkpoint_config, read_checkpoint

LAST, BEST, LOSS_PNG = "last.pt", "best.pt", "loss.png"


@dataclass(frozen=True)
class LoopSpec:
    """The loop's numbers (from the model's config section) and what a resume may change."""

    max_epochs: int
    patience: int
    lr: float
    grad_clip: float  # 0: no clipping
    min_improvement: float = 0.0  # a new best must be below best * (1 - this)
    plot_every: int = 0  # redraw loss.png every this many epochs (0: at the end only)
    guarded: tuple[str, ...] = ()  # config sections a resume must match, e.g. ("model", "train")
    resumable: tuple[str, ...] = ()  # "section.field" keys within them a resume may change

    @classmethod
    def from_section(
        cls, section: Any, guarded: tuple[str, ...], resumable: tuple[str, ...]
    ) -> LoopSpec:
        """The loop's numbers from a model's config section (``train`` or ``generator``): its
        max_epochs, patience, lr, grad_clip and, where it has them, min_improvement and
        plot_every."""
        return cls(
            max_epochs=section.max_epochs,
            patience=section.patience,
            lr=section.lr,
            grad_clip=section.grad_clip,
            min_improvement=getattr(section, "min_improvement", 0.0),
            plot_every=getattr(section, "plot_every", 0),
            guarded=guarded,
            resumable=resumable,
        )


class Task(Protocol):
    """One model's side of training (see the module docstring for the loop's side)."""

    name: str  # "dynamics", "generator": progress label and picture title
    loss_label: str  # what the loss is, for the picture's y axis
    fmt: Format  # its checkpoint format
    cfg: config.Config  # the full config it trains with
    module: nn.Module  # the network whose parameters are optimised

    def start(self) -> None:
        """Prepare a fresh run (e.g. normalisation statistics); not called on a resume."""
        ...

    def n_batches(self) -> int:
        """Training batches per epoch."""
        ...

    def lr_at(self, epoch: int) -> float:
        """The learning rate of ``epoch`` (1-based)."""
        ...

    def train_batches(self, epoch: int) -> Iterator[tuple[torch.Tensor, int]]:
        """(loss with its graph, rows it averages over) of each batch of ``epoch``, in order;
        the loop steps the optimiser after each."""
        ...

    def after_step(self) -> None:
        """Called after every optimiser step (e.g. to update a ``WeightAverage``)."""
        ...

    def validate(self) -> float:
        """Mean loss over the held-out examples (NaN when none are held out)."""
        ...

    def fingerprint(self) -> int:
        """A checksum of the training data: a resume must train on the same."""
        ...

    def save(self, path: Path, meta: dict[str, Any], resume: dict[str, Any] | None) -> None:
        """Write ``module`` as a checkpoint of ``fmt`` (with ``resume`` for last.pt)."""
        ...

    def state(self) -> dict[str, Any]:
        """The task's own state a resume needs (e.g. a random generator's), checkpoint-safe."""
        ...

    def restore(self, blob: dict[str, Any]) -> None:
        """Take up the weights and task state of a ``last.pt`` (``module`` may be replaced)."""
        ...

    def load_best(self, path: Path) -> Any:
        """The trained model held by ``best.pt``."""
        ...

    def finish(self, best: Any, out_dir: Path) -> tuple[dict[str, Any], dict[str, Path]]:
        """Figures of the trained model and pictures of them written to ``out_dir``."""
        ...


@dataclass
class LoopState:
    """Where a training run is: saved in last.pt, so a resume carries on exactly."""

    epoch: int = 0  # epochs done
    # Per epoch: epoch, train_loss, val_loss. No wall times: this state is part of last.pt,
    # whose bytes are part of the stage's identity, so a retrain that reproduces the model bit
    # for bit must write the same file (the trainer's summary keeps the time it took).
    history: list[dict[str, float]] = field(default_factory=list)
    best_val: float = math.inf
    best_epoch: int = 0
    bad: int = 0  # epochs since the last improvement
    stopped: bool = False  # early stop reached


@dataclass
class TrainResult:
    """What a training run produced (paths inside its folder) and how it went."""

    model: Any  # the best weights, loaded
    best_path: Path
    last_path: Path
    loss_png: Path
    history: list[dict[str, float]]  # per epoch: epoch, train_loss, val_loss
    epochs: int  # epochs run in total, over resumes
    best_epoch: int
    best_val: float
    stopped_early: bool
    resumed: bool
    seconds: float  # this call's wall time
    # This call's epochs' wall times, for benchmarks (never saved: see LoopState.history).
    epoch_seconds: list[float] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)  # the model's own figures
    pictures: dict[str, Path] = field(default_factory=dict)  # the model's own pictures


def clone_weights(module: nn.Module) -> list[torch.Tensor]:
    """Detached copies of ``module``'s parameters, in ``parameters()`` order."""
    return [p.detach().clone() for p in module.parameters()]


@torch.no_grad()
def load_weights(module: nn.Module, weights: list[torch.Tensor]) -> None:
    """Copy ``weights`` (as ``clone_weights`` gives them) into ``module``'s parameters."""
    for p, w in zip(module.parameters(), weights, strict=True):
        p.copy_(w)


class WeightAverage:
    """An exponential moving average of a module's parameters, updated after each optimiser
    step (Polyak averaging; DDPM samples from such an average, not from the last step's weights).

    ``decay`` is the average's weight on its past per step; early on it is at most (1 + n) /
    (10 + n) after n updates, so the random initial weights fade within tens of steps.
    """

    def __init__(self, module: nn.Module, decay: float, steps: int = 0) -> None:
        if not 0.0 < decay < 1.0:
            raise ValueError(f"a weight average needs 0 < decay < 1, got {decay!r}")
        self.module, self.decay, self.steps = module, float(decay), int(steps)
        self.shadow = clone_weights(module)

    @torch.no_grad()
    def update(self) -> None:
        """Move the average toward the module's current weights."""
        self.steps += 1
        d = min(self.decay, (1 + self.steps) / (10 + self.steps))
        for avg, p in zip(self.shadow, self.module.parameters(), strict=True):
            avg.lerp_(p.detach(), 1.0 - d)

    @contextmanager
    def swapped(self) -> Iterator[nn.Module]:
        """The module holding the averaged weights inside the block, its own again after."""
        own = clone_weights(self.module)
        load_weights(self.module, self.shadow)
        try:
            yield self.module
        finally:
            load_weights(self.module, own)


def resolve_device(device: str | torch.device) -> torch.device:
    """``auto`` -> CUDA when present, else CPU; anything else as given."""
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def adam(params: Any, lr: float) -> torch.optim.Adam:
    """Adam, its update fused into one kernel per step where this torch build has one for the
    parameters' device (~5x faster than the per-parameter loop on a CPU, the same maths)."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, ValueError):  # no fused kernel for this device or dtype
        return torch.optim.Adam(params, lr=lr)


def check_resume(blob: dict[str, Any], task: Task, spec: LoopSpec, path: Path) -> None:
    """Raise ValueError unless ``last.pt`` at ``path`` is a run of this config on this data."""
    if not isinstance(blob.get("resume"), dict):
        raise ValueError(f"{path}: holds no trainer state to resume from; {_FRESH}")
    old, new = checkpoint_config(blob), task.cfg
    if old.seed != new.seed:
        raise ValueError(f"{path}: a run with seed {old.seed}, not {new.seed}; {_FRESH}")
    for section in spec.guarded:
        a, b = getattr(old, section), getattr(new, section)
        for name in type(a).__dataclass_fields__:
            key = f"{section}.{name}"
            if key not in spec.resumable and getattr(a, name) != getattr(b, name):
                raise ValueError(
                    f"{path}: a {task.name} run with {key}={getattr(a, name)!r}, not "
                    f"{getattr(b, name)!r}; {_FRESH}"
                )
    if blob["resume"]["fingerprint"] != task.fingerprint():
        raise ValueError(f"{path}: a {task.name} run trained on other examples; {_FRESH}")


_FRESH = "use a fresh output folder to train with another config or data"


def fit(task: Task, spec: LoopSpec, out_dir: str | Path, *, progress: bool = True) -> TrainResult:
    """Train ``task`` (resuming from ``out_dir/last.pt`` if there); returns the best model."""
    from tqdm.auto import tqdm

    start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    last, best, png = out / LAST, out / BEST, out / LOSS_PNG
    state, resumed = LoopState(), last.exists()
    if resumed:
        blob = read_checkpoint(last, task.fmt, resume=True)
        check_resume(blob, task, spec, last)
        task.restore(blob)
        state = LoopState(**blob["resume"]["loop"])
    else:
        task.start()
    # After restore: a task may have rebuilt its module around the stored weights.
    opt = adam(task.module.parameters(), spec.lr)
    if resumed:
        opt.load_state_dict(blob["resume"]["optimizer"])
    n_batches = task.n_batches()
    bar = tqdm(
        total=spec.max_epochs * n_batches,
        initial=min(state.epoch, spec.max_epochs) * n_batches,
        disable=not progress,
        desc=f"train {task.name}",
        unit="batch",
        dynamic_ncols=True,
    )
    epoch_seconds: list[float] = []
    while not state.stopped and state.epoch < spec.max_epochs:
        epoch, epoch_start = state.epoch + 1, time.perf_counter()
        for group in opt.param_groups:
            group["lr"] = task.lr_at(epoch)
        task.module.train()
        total, rows = 0.0, 0
        for loss, n in task.train_batches(epoch):
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if spec.grad_clip > 0:
                nn.utils.clip_grad_norm_(task.module.parameters(), spec.grad_clip)
            opt.step()
            task.after_step()
            value = float(loss.detach())
            total, rows = total + value * n, rows + n
            bar.update(1)
            best_so_far = f"{state.best_val:.4f}"
            # refresh=False: the bar's own mininterval paces the output
            bar.set_postfix(epoch=epoch, loss=f"{value:.4f}", best=best_so_far, refresh=False)
        task.module.eval()
        val = task.validate()
        train = total / max(rows, 1)
        extra = getattr(task, "epoch_figures", None)
        figures = dict(extra()) if extra is not None else {}
        selected = figures.pop("score", None)
        state.epoch = epoch
        state.history.append({"epoch": epoch, "train_loss": train, "val_loss": val, **figures})
        epoch_seconds.append(time.perf_counter() - epoch_start)
        score = val if math.isfinite(val) else train  # nothing held out: the training loss
        if selected is not None and math.isfinite(selected):
            score = float(selected)
        if score < state.best_val * (1.0 - spec.min_improvement):
            state.best_val, state.best_epoch, state.bad = score, epoch, 0
            task.save(best, {"epoch": epoch, "score": score}, None)
        else:
            state.bad += 1
            state.stopped = state.bad >= spec.patience
        resume = {
            "optimizer": opt.state_dict(),
            "loop": asdict(state),
            "task": task.state(),
            "fingerprint": task.fingerprint(),
        }
        task.save(last, {"epoch": epoch, "score": score}, resume)
        if spec.plot_every and epoch % spec.plot_every == 0:
            plot_losses(state.history, png, task.loss_label, task.name)
    bar.close()
    if not best.exists():
        raise ValueError(
            f"{out}: no epoch of {task.name} training scored a finite loss; nothing to keep"
        )
    plot_losses(state.history, png, task.loss_label, task.name)
    model = task.load_best(best)
    metrics, pictures = task.finish(model, out)
    return TrainResult(
        model=model,
        best_path=best,
        last_path=last,
        loss_png=png,
        history=state.history,
        epochs=state.epoch,
        best_epoch=state.best_epoch,
        best_val=state.best_val,
        stopped_early=state.stopped,
        resumed=resumed,
        seconds=time.perf_counter() - start,
        epoch_seconds=epoch_seconds,
        metrics=metrics,
        pictures=pictures,
    )


def loss_figure(history: list[dict[str, float]], ylabel: str, title: str):
    """The loss picture as a matplotlib Figure (no pyplot state, so safe in workers): training
    and validation loss per epoch on a log scale, the best validation epoch marked."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    fig = Figure(figsize=(6, 4), dpi=100)
    ax = fig.add_subplot(1, 1, 1)
    ep = [h["epoch"] for h in history]
    ax.plot(ep, [h["train_loss"] for h in history], "o-", ms=3, label="train")
    val = np.array([h["val_loss"] for h in history], dtype=float)
    if np.isfinite(val).any():
        ax.plot(ep, val, "s-", ms=3, label="validation (held out)")
        best = int(np.nanargmin(np.where(np.isfinite(val), val, np.nan)))
        ax.axvline(ep[best], color="grey", ls=":", lw=1, label=f"best (epoch {ep[best]})")
    ax.set_xlabel("epoch")
    ax.set_ylabel(ylabel)
    ax.set_yscale("log")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.subplots_adjust(left=0.14, right=0.97, bottom=0.12, top=0.92)  # tight_layout is slow
    return fig


def plot_losses(history: list[dict[str, float]], path: Path, ylabel: str, title: str) -> Path:
    """Write ``loss_figure`` as a PNG (atomically: temp file + rename); returns ``path``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = loss_figure(history, ylabel, title)
    FigureCanvasAgg(fig)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp)
    tmp.replace(path)
    return path
