"""Trainer of the GNN dynamics model on interaction shards (``qgmg.models.interaction_data``).

Samples are (trajectory, step, ω): the graph of the state at that step at the sample's ω, the
logged action, and the next positions. One-step loss on normalised accelerations of free object
vertices, with random-walk noise on the input history (learning-to-simulate). Held-out
trajectories give the validation loss (early stopping) and the final rollout metrics against a
constant-velocity baseline. The loop itself (checkpoints, resume, early stop, ``loss.png``) is
``qgmg.models.training``; the model and its batches live on the ``device`` given (CPU here, CUDA
on a GPU node), while graphs are assembled on the CPU.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from qgmg.config import Config
from qgmg.graph import Graph, GraphBatch, GraphBuilder, make_graph, make_resolution, rest_graph
from qgmg.models.dynamics import (
    DYNAMICS_FORMAT,
    DynamicsModel,
    load_dynamics,
    save_dynamics,
    step,
)
from qgmg.models.interaction_data import InteractionSet, split_rng, trajectory_split
from qgmg.models.normalise import check_stats, normaliser_stats
from qgmg.models.training import LoopSpec, TrainResult, fit, resolve_device

# Config keys a resume may change: how long to train, and how inference and the physics run.
RESUMABLE = (
    "train.max_epochs",
    "train.patience",
    "model.bf16",
    "model.chunk_graphs",
    "sim.arch",
    "sim.threads",
    "sim.parallel_items",
)
_LOSS_LABEL = {
    "norm": "mean vertex acceleration error (normalised)",
    "l2": "mean squared acceleration error (normalised)",
}


def random_walk_noise(
    rng: np.random.Generator, vel: torch.Tensor, free: torch.Tensor, std: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Noise on the velocity history (N, H, 3) as a random walk in time, and on the position.

    Per-frame increments of std ``std / sqrt(H)`` accumulate from the oldest frame to the newest
    (whose noise then has std ``std``); the position noise integrates the velocity noise. Only
    free object rows are perturbed. Returns (velocity noise, position noise).
    """
    n, h, _ = vel.shape
    inc = rng.normal(0.0, std / math.sqrt(h), size=(n, h, 3)).astype(np.float32)
    nv = np.cumsum(inc[:, ::-1], axis=1)[:, ::-1]  # frame j: sum of increments j..H-1
    nv *= free.numpy()[:, None, None]
    return torch.from_numpy(nv.copy()), torch.from_numpy(nv.sum(1))


def omega_batches(
    ids: np.ndarray, group: int, groups_per_batch: int, rng: np.random.Generator
) -> list[np.ndarray]:
    """An epoch's minibatches (indices into ``ids``, each index once), drawn with ``rng``.

    Samples are shuffled, then cut into groups of up to ``group`` samples of the same ω
    (``ids``: an ω id per sample); the groups are shuffled and ``groups_per_batch`` of them
    make a batch. A group shares one rest twin, so its samples' twins cost one graph; with
    ``group`` 1 this is a plain shuffle in batches of ``groups_per_batch``.
    """
    perm = rng.permutation(len(ids))
    if group == 1:
        return [perm[i : i + groups_per_batch] for i in range(0, len(perm), groups_per_batch)]
    order = perm[np.argsort(ids[perm], kind="stable")]  # by ω, shuffled within each ω
    sid = ids[order]
    new_run = np.r_[True, sid[1:] != sid[:-1]]
    run_start = np.flatnonzero(new_run)[np.cumsum(new_run) - 1]
    new_group = new_run | ((np.arange(len(sid)) - run_start) % group == 0)
    groups = np.split(order, np.flatnonzero(new_group)[1:])
    groups = [groups[i] for i in rng.permutation(len(groups))]
    k = groups_per_batch
    return [np.concatenate(groups[i : i + k]) for i in range(0, len(groups), k)]


class DynamicsTask:
    """The dynamics model's side of ``training.fit``: data split, batches, loss, final figures."""

    name = "dynamics"
    fmt = DYNAMICS_FORMAT

    def __init__(
        self,
        data: InteractionSet,
        tree: Any,
        cfg: Config,
        device: str | torch.device = "cpu",
        stats: Mapping[str, Any] | None = None,
    ) -> None:
        """``stats``: the normaliser's stats if computed beforehand (``data_stats``'s dict, e.g.
        read back from a run's ``stats.json``); None computes them when a fresh run starts."""
        self.data, self.cfg = data, cfg
        self.device = torch.device(device)
        self.loss_label = _LOSS_LABEL[cfg.train.loss]
        self.builder = GraphBuilder(tree, make_resolution(tree, cfg.graph), cfg.graph, cfg.sim)
        b = self.builder
        self.geometry = (b.axis, b.half_length, b.contact_radius)
        n, t = data.n_trajectories, data.steps
        rng = split_rng(cfg.seed)  # the split first, then the validation subset
        self.train_traj, self.val_traj = trajectory_split(n, cfg.train.val_frac, rng)
        grid = np.stack(np.meshgrid(self.train_traj, np.arange(t), indexing="ij"), -1)
        self.train_samples = grid.reshape(-1, 2)
        vgrid = np.stack(np.meshgrid(self.val_traj, np.arange(t), indexing="ij"), -1)
        vs = vgrid.reshape(-1, 2)
        if len(vs) > cfg.train.val_max_samples:
            vs = vs[rng.choice(len(vs), cfg.train.val_max_samples, replace=False)]
        self.val_samples = vs
        # Samples of the same ω share a rest twin (DynamicsModel.forward_twinned): ids of the
        # distinct ω, so a batch knows which of its graphs can share one.
        k = data.omega.shape[2]
        _, ids = np.unique(data.omega.reshape(-1, k), axis=0, return_inverse=True)
        self.omega_id = ids.reshape(n, t)
        self.group = min(cfg.train.omega_group, cfg.train.batch_graphs)
        self.groups_per_batch = max(1, cfg.train.batch_graphs // self.group)
        self.train_omega_id = self.omega_id[tuple(self.train_samples.T)]  # every epoch's groups
        counts = np.bincount(self.train_omega_id)
        self.n_groups = int(np.sum(-(-counts // self.group)))
        torch.manual_seed(cfg.seed)  # the initial weights
        self.module = DynamicsModel(
            cfg.model, cfg.graph, tree.n_segments, cfg.sim.velocity_history
        ).to(self.device)
        if stats is not None:
            check_stats(stats, self.module.stats_sizes())  # refused before any training
        self.stats = stats
        self._fresh = True

    # ---- batches ---------------------------------------------------------------------------

    def batch(self, samples: np.ndarray) -> tuple[GraphBatch, np.ndarray, np.ndarray]:
        """The flat batch (CPU) of the samples' graphs, and their trajectories and steps."""
        traj, t = samples[:, 0], samples[:, 1]
        return self.builder.batch(list(self.data.omega[traj, t])), traj, t

    def graph(self, samples: np.ndarray, rng: np.random.Generator | None = None):
        """Inputs and targets of a minibatch on the device (noise if ``rng`` is given)."""
        batch, traj, t = self.batch(samples)
        pos, vel, act, acc = self.data.rows(batch, traj, t)
        if rng is not None and self.cfg.model.noise_std > 0:
            nv, nx = random_walk_noise(rng, vel, batch.free, self.cfg.model.noise_std)
            vel, pos = vel + nv, pos + nx
            # Target: reach the true next position from the noisy one with its noisy velocity,
            # up to the position noise (learning-to-simulate): a - noise of the newest frame.
            acc = acc - nv[:, 0]
        dev = self.device
        batch = batch.to(dev)
        g = make_graph(batch, pos.to(dev), vel.to(dev), act.to(dev), *self.geometry)
        return g, acc.to(dev), batch.free

    def twins(self, samples: np.ndarray, batch: GraphBatch) -> tuple[Graph, torch.Tensor]:
        """The rest twins of the samples' distinct ω (on the device) and each row's twin row.

        ``batch`` is the samples' flat batch; a graph's twin is the rest graph of its ω, whose
        rows are laid out as its own (the same topology).
        """
        ids = self.omega_id[samples[:, 0], samples[:, 1]]
        _, first, which = np.unique(ids, return_index=True, return_inverse=True)
        rest = self.builder.batch(list(self.data.omega[samples[first, 0], samples[first, 1]]))
        ng = batch.node_graph.cpu().numpy()
        local = np.arange(batch.n_nodes) - batch.node_offsets[ng]
        rows = torch.from_numpy(rest.node_offsets[which[ng]] + local).to(self.device)
        return rest_graph(rest.to(self.device), self.cfg.sim.velocity_history), rows

    def loss(self, samples: np.ndarray, rng: np.random.Generator | None = None) -> torch.Tensor:
        """The one-step loss of a minibatch in normalised units (free object vertices)."""
        model = self.module
        g, acc, free = self.graph(samples, rng)
        twins, rows = self.twins(samples, g.batch)
        err = model.forward_twinned(g, twins, rows)[free] - model.target_norm(acc[free])
        if self.cfg.train.loss == "l2":
            return (err**2).sum(1).mean()
        return err.norm(dim=1).mean()

    # ---- training.Task ---------------------------------------------------------------------

    def data_stats(self) -> dict[str, dict[str, list[float]]]:
        """The normaliser's stats from ``train.stats_samples`` of the training split's samples
        (``normaliser_stats``), as a JSON-able dict."""
        tc = self.cfg.train
        sizes = self.module.stats_sizes()
        return normaliser_stats(
            self.train_samples, self.graph, sizes, self.cfg.seed, tc.stats_samples, tc.batch_graphs
        )

    def start(self) -> None:
        """A fresh run: normalisation stats as given, or from a sample of the training data."""
        self.module.set_stats(self.stats if self.stats is not None else self.data_stats())

    def n_batches(self) -> int:
        """Minibatches per epoch: ``train.batch_graphs`` samples each (the last may hold fewer),
        as groups of up to ``train.omega_group`` samples of one ω."""
        return math.ceil(self.n_groups / self.groups_per_batch)

    def lr_at(self, epoch: int) -> float:
        """Cosine decay from ``train.lr`` to ``lr_final_frac`` of it at ``max_epochs``."""
        tc = self.cfg.train
        c = 0.5 * (1 + math.cos(math.pi * min((epoch - 1) / max(tc.max_epochs, 1), 1.0)))
        return tc.lr * (tc.lr_final_frac + (1 - tc.lr_final_frac) * c)

    def train_batches(self, epoch: int) -> Iterator[tuple[torch.Tensor, int]]:
        """The epoch's shuffled minibatches; its draws are seeded by (seed, epoch), so a resume
        draws what an uninterrupted run would have."""
        rng = np.random.default_rng([self.cfg.seed, 17, epoch - 1])
        groups = omega_batches(self.train_omega_id, self.group, self.groups_per_batch, rng)
        for pick in groups:
            samples = self.train_samples[pick]
            yield self.loss(samples, rng), len(samples)

    def after_step(self) -> None:
        """Nothing: the dynamics model keeps its last weights."""

    def validate(self) -> float:
        """Mean loss over the held-out samples (no noise); NaN if nothing is held out."""
        if len(self.val_samples) == 0:
            return float("nan")
        total, count = 0.0, 0
        bs = self.cfg.train.batch_graphs
        with torch.no_grad():
            for i in range(0, len(self.val_samples), bs):
                s = self.val_samples[i : i + bs]
                total += float(self.loss(s)) * len(s)
                count += len(s)
        return total / count

    def fingerprint(self) -> int:
        """The interaction data's checksum."""
        return self.data.fingerprint()

    def save(self, path: Path, meta: dict[str, Any], resume: dict[str, Any] | None) -> None:
        """A dynamics checkpoint of the current weights."""
        save_dynamics(path, self.module, self.cfg, meta, resume)

    def state(self) -> dict[str, Any]:
        """Nothing beyond the weights: every epoch's draws derive from the seed."""
        return {}

    def restore(self, blob: dict[str, Any]) -> None:
        """The stored weights (and normalisation stats, which are buffers)."""
        self.module.load_state_dict(blob["state_dict"])

    def load_best(self, path: Path) -> DynamicsModel:
        """The best checkpoint's model, on the device."""
        model, _cfg, _meta = load_dynamics(path)
        return model.to(self.device)

    def finish(self, best: DynamicsModel, out_dir: Path) -> tuple[dict[str, Any], dict[str, Path]]:
        """Held-out one-step and rollout errors against constant velocity; ``rollout.png`` and
        ``metrics.json`` in ``out_dir``."""
        metrics, rollout = final_metrics(best, self)
        (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
        return metrics, {"rollout": plot_rollout(rollout, metrics, out_dir / "rollout.png")}


Shards = Iterable[Mapping[str, np.ndarray]] | Callable[[], Iterable[Mapping[str, np.ndarray]]]
"""Interaction shards, or a callable that returns them (read when needed)."""


def _interaction_set(shards: Shards, tree: Any, cfg: Config) -> InteractionSet:
    """The shards' samples in memory, checked against the tree."""
    if callable(shards):
        shards = shards()
    data = InteractionSet.from_shards(
        shards, tree.n_particles, cfg.sim.velocity_history, cfg.sim.dt
    )
    if data.omega.shape[2] != tree.n_segments:
        raise ValueError(
            f"shards hold K={data.omega.shape[2]} omegas, the tree K={tree.n_segments}"
        )
    return data


def dynamics_stats(
    shards: Shards, tree: Any, cfg: Config, device: str | torch.device = "cpu"
) -> dict[str, dict[str, list[float]]]:
    """The normaliser stats ``fit_dynamics`` computes on these shards' training split, as a
    JSON-able dict: ``fit_dynamics(..., stats=)`` trains the same model from them. The graphs'
    features are computed on ``device``: pass the trainer's (a GPU's float rounding may differ
    from the CPU's). Leaves torch's global random state as it was (building the task seeds the
    initial weights)."""
    data = _interaction_set(shards, tree, cfg)
    with torch.random.fork_rng():  # the CPU generator, and CUDA's where there is one
        return DynamicsTask(data, tree, cfg, resolve_device(device)).data_stats()


def fit_dynamics(
    shards: Shards,
    tree: Any,
    cfg: Config,
    out_dir: str | Path,
    *,
    device: str | torch.device = "cpu",
    progress: bool = True,
    stats: Mapping[str, Any] | None = None,
) -> TrainResult:
    """Train (or resume) on the shards on ``device`` (``auto``: CUDA when present); checkpoints,
    ``loss.png``, ``rollout.png`` and ``metrics.json`` in ``out_dir``. ``stats``: the normaliser
    stats of ``dynamics_stats`` (or its dict read back from JSON) instead of computing them; a
    resume keeps the stats it stored."""
    data = _interaction_set(shards, tree, cfg)
    task = DynamicsTask(data, tree, cfg, resolve_device(device), stats)
    guarded = ("tree", "sim", "graph", "model", "train")
    spec = LoopSpec.from_section(cfg.train, guarded, RESUMABLE)
    return fit(task, spec, out_dir, progress=progress)


def rollout_errors(
    model: DynamicsModel,
    builder: GraphBuilder,
    data: InteractionSet,
    traj: np.ndarray,
    t0: np.ndarray,
    steps: int,
) -> dict[str, Any]:
    """Mean free-vertex position error per step of model rollouts and constant velocity.

    Each rollout starts at (traj[i], t0[i]) at that sample's ω, follows the logged actions, and is
    compared with the logged positions. Returns per-step curves (metres) and the final rows.
    """
    if (t0 + steps > data.steps).any():
        raise ValueError(f"rollouts of {steps} steps from t0 must end within {data.steps} steps")
    dev = next(model.parameters()).device
    cpu_batch = builder.batch(list(data.omega[traj, t0]))
    pos, vel, _, _ = data.rows(cpu_batch, traj, t0)
    batch, pos, vel = cpu_batch.to(dev), pos.to(dev), vel.to(dev)
    geometry = (builder.axis, builder.half_length, builder.contact_radius)
    free = batch.free
    x0, v0 = pos.clone(), vel[:, 0].clone()
    err_m, err_cv = [], []
    with torch.inference_mode():
        rest = model.rest_output(batch)
        for j in range(steps):
            act = torch.from_numpy(data.actions[traj, t0 + j]).to(dev)
            pos, vel = step(model, batch, pos, vel, act, geometry, rest)
            true = data.truth(cpu_batch, traj, t0 + j + 1).to(dev)
            cv = x0 + (j + 1) * v0
            err_m.append(float((pos - true)[free].norm(dim=1).mean()))
            err_cv.append(float((cv - true)[free].norm(dim=1).mean()))
    return {
        "model": err_m,
        "constant_velocity": err_cv,
        "batch": cpu_batch,
        "start": x0.cpu(),
        "pred": pos.cpu(),
        "true": true.cpu(),
        "cv": cv.cpu(),
    }


def _eval_starts(task: DynamicsTask, steps: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng([task.cfg.seed, 13])
    pool = task.val_traj if len(task.val_traj) else task.train_traj
    n = task.cfg.train.eval_rollouts
    traj = pool[rng.integers(0, len(pool), n)]
    t0 = rng.integers(0, task.data.steps - steps + 1, n)
    return traj, t0


def one_step_errors(
    model: DynamicsModel, task: DynamicsTask, samples: np.ndarray
) -> tuple[float, float]:
    """Mean free-vertex position error after one step: (model, constant velocity), metres."""
    err_m = err_cv = 0.0
    count = 0
    bs = task.cfg.train.batch_graphs
    with torch.inference_mode():
        for i in range(0, len(samples), bs):
            g, acc, free = task.graph(samples[i : i + bs])
            # Position error of one step = acceleration error (x' = x + v + a).
            pred = model.target_norm.inverse(model(g, model.rest_output(g.batch)))
            err_m += float((pred - acc)[free].norm(dim=1).sum())
            err_cv += float(acc[free].norm(dim=1).sum())
            count += int(free.sum())
    return err_m / max(count, 1), err_cv / max(count, 1)


def final_metrics(
    model: DynamicsModel, task: DynamicsTask
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The held-out figures of a trained model, and the rollout they came from (for its picture)."""
    steps = min(task.cfg.train.rollout_steps, task.data.steps)
    traj, t0 = _eval_starts(task, steps)
    ro = rollout_errors(model, task.builder, task.data, traj, t0, steps)
    samples = task.val_samples if len(task.val_samples) else task.train_samples
    m1, cv1 = one_step_errors(model, task, samples)
    metrics = {
        "rollout_steps": steps,
        "n_rollouts": len(traj),
        "held_out_trajectories": len(task.val_traj),
        "one_step_samples": len(samples),
        "one_step_error_model": m1,
        "one_step_error_constant_velocity": cv1,
        "one_step_ratio": m1 / max(cv1, 1e-12),
        "error_model": ro["model"],
        "error_constant_velocity": ro["constant_velocity"],
        "rollout_ratio": ro["model"][-1] / max(ro["constant_velocity"][-1], 1e-12),
        "n_unstable_dropped": task.data.n_unstable,
    }
    return metrics, ro


def plot_rollout(ro: dict[str, Any], metrics: dict[str, Any], path: Path) -> Path:
    """Predicted vs true vertices after a held-out rollout (two views) and error per step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    batch: GraphBatch = ro["batch"]
    moved = (ro["true"] - ro["start"]).norm(dim=1)
    sums = [float(m.sum()) for m in batch.split(moved)]
    g = int(np.argmax(sums))  # the rollout that moves most
    start, true, pred, cv = (batch.split(ro[k])[g].numpy() for k in ("start", "true", "pred", "cv"))
    fig, axes = plt.subplots(1, 3, figsize=(15, 5))
    for ax, (i, j, name) in zip(axes[:2], ((0, 2, "x-z"), (1, 2, "y-z")), strict=True):
        ax.scatter(start[:, i], start[:, j], s=8, c="0.75", label="start")
        ax.scatter(true[:, i], true[:, j], s=10, c="tab:blue", label="true")
        ax.scatter(pred[:, i], pred[:, j], s=10, c="tab:red", marker="x", label="GNN")
        ax.scatter(cv[:, i], cv[:, j], s=6, c="tab:green", marker=".", label="const. velocity")
        ax.set_aspect("equal")
        ax.set_title(f"after {metrics['rollout_steps']} steps ({name}), {len(true)} vertices")
        ax.legend(loc="best", fontsize=8)
    steps = np.arange(1, metrics["rollout_steps"] + 1)
    axes[2].plot(steps, metrics["error_model"], "o-", c="tab:red", label="GNN")
    axes[2].plot(
        steps, metrics["error_constant_velocity"], "s-", c="tab:green", label="const. vel."
    )
    axes[2].set_xlabel("rollout step")
    axes[2].set_ylabel("mean vertex error (m)")
    axes[2].set_title(f"held-out error, {metrics['n_rollouts']} rollouts")
    axes[2].legend()
    axes[2].grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
