"""Trainer of the GNN dynamics model on interaction shards (``qgmg.interactions``).

Samples are (trajectory, step, ω): the graph of the state at that step at the sample's ω, the
logged action, and the next positions. One-step loss on normalised accelerations of free object
vertices, with random-walk noise on the input history (learning-to-simulate). Held-out
trajectories give the validation loss (early stopping) and the final rollout metrics against a
constant-velocity baseline. Checkpoints each epoch (``last.pt``, with optimizer state) and at each
new best (``best.pt``); a rerun in the same folder resumes from ``last.pt``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from qgmg.config import Config
from qgmg.graph import GraphBatch, GraphBuilder, make_graph, make_resolution
from qgmg.interactions import check_shard
from qgmg.models.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint
from qgmg.models.dynamics import DynamicsModel, RunningStats, integrate, step


@dataclass(eq=False)
class InteractionSet:
    """Shards concatenated, with per-step velocity sequences precomputed.

    ``vseq[n, j]`` is the velocity (displacement per step) of frame j: the H initial-history frames
    (oldest first), then the T logged steps; at step t the newest frame is ``H - 1 + t``.
    """

    particles: np.ndarray  # (M,) stored particles
    col_of: np.ndarray  # (P,) column of each particle in the arrays, -1 if not stored
    pos: np.ndarray  # (N, T+1, M, 3)
    vseq: np.ndarray  # (N, H+T, M, 3)
    ee_pos: np.ndarray  # (N, T+1, 3)
    ee_vseq: np.ndarray  # (N, H+T, 3)
    actions: np.ndarray  # (N, T, 3)
    omega: np.ndarray  # (N, T, K) int8
    history: int
    n_unstable: int = 0

    @property
    def n_trajectories(self) -> int:
        """N."""
        return int(self.pos.shape[0])

    @property
    def steps(self) -> int:
        """T, actions per trajectory."""
        return int(self.actions.shape[1])

    @classmethod
    def from_shards(
        cls, shards: Iterable[Mapping[str, np.ndarray]], n_particles: int, history: int, dt: float
    ) -> InteractionSet:
        """Concatenate shards (same particles and steps); ValueError on inconsistent shards."""
        shards = [dict(s) for s in shards]
        if not shards:
            raise ValueError("no interaction shards were given")
        for s in shards:
            check_shard(s)
        parts = np.asarray(shards[0]["particles"], dtype=np.int64)
        for s in shards[1:]:
            if not np.array_equal(s["particles"], parts):
                raise ValueError("interaction shards store different particles; expected the same")
        if parts.max(initial=-1) >= n_particles or parts.min(initial=0) < 0:
            raise ValueError(f"shard particles out of range for a tree of {n_particles}")
        keys = ("pos", "vel_hist0", "ee_pos", "ee_hist0", "actions", "omega")
        cat = {k: np.concatenate([np.asarray(s[k]) for s in shards]) for k in keys}
        if cat["ee_hist0"].shape[1] < history:
            raise ValueError(
                f"shards hold {cat['ee_hist0'].shape[1]} history frames; need {history}"
            )
        pos = cat["pos"].astype(np.float32)
        v0 = cat["vel_hist0"][:, :, :history][:, :, ::-1].transpose(0, 2, 1, 3) * dt
        vseq = np.concatenate([v0.astype(np.float32), np.diff(pos, axis=1)], axis=1)
        ee = cat["ee_pos"].astype(np.float32)
        e0 = cat["ee_hist0"][:, :history][:, ::-1] * dt
        ee_vseq = np.concatenate([e0.astype(np.float32), np.diff(ee, axis=1)], axis=1)
        col_of = np.full(n_particles, -1, dtype=np.int64)
        col_of[parts] = np.arange(len(parts))
        return cls(
            particles=parts,
            col_of=col_of,
            pos=pos,
            vseq=vseq,
            ee_pos=ee,
            ee_vseq=ee_vseq,
            actions=cat["actions"].astype(np.float32),
            omega=cat["omega"].astype(np.int8),
            history=history,
            n_unstable=int(sum(int(np.asarray(s.get("n_unstable", 0))) for s in shards)),
        )

    def rows(
        self, batch: GraphBatch, traj: np.ndarray, t: np.ndarray
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Row positions, velocity histories, per-graph actions and row target accelerations."""
        ng = batch.node_graph.numpy()
        part = batch.particles.numpy()
        obj = part >= 0
        n, h = batch.n_nodes, self.history
        tr, tt = traj[ng], t[ng]
        frames = (h - 1 + tt)[:, None] - np.arange(h)[None]  # (N, H) newest first
        pos = np.empty((n, 3), np.float32)
        vel = np.empty((n, h, 3), np.float32)
        acc = np.zeros((n, 3), np.float32)
        col = self.col_of[part[obj]]
        if (col < 0).any():
            raise ValueError("a graph vertex is not among the stored particles of the shards")
        o_tr, o_tt = tr[obj], tt[obj]
        pos[obj] = self.pos[o_tr, o_tt, col]
        vel[obj] = self.vseq[o_tr[:, None], frames[obj], col[:, None]]
        acc[obj] = self.vseq[o_tr, h + o_tt, col] - self.vseq[o_tr, h - 1 + o_tt, col]
        e = ~obj
        pos[e] = self.ee_pos[tr[e], tt[e]]
        vel[e] = self.ee_vseq[tr[e][:, None], frames[e]]
        act = self.actions[traj, t]
        t_ = torch.from_numpy
        return t_(pos), t_(vel), t_(act), t_(acc)

    def truth(self, batch: GraphBatch, traj: np.ndarray, t: np.ndarray) -> torch.Tensor:
        """True positions (N, 3) of the object rows at step ``t`` (effector rows: capsule)."""
        ng = batch.node_graph.numpy()
        part = batch.particles.numpy()
        obj = part >= 0
        out = np.empty((batch.n_nodes, 3), np.float32)
        out[obj] = self.pos[traj[ng][obj], t[ng][obj], self.col_of[part[obj]]]
        out[~obj] = self.ee_pos[traj[ng][~obj], t[ng][~obj]]
        return torch.from_numpy(out)


@dataclass
class TrainResult:
    """What a training run produced."""

    best_path: Path
    last_path: Path
    epochs: int  # epochs run in total (over resumes)
    best_epoch: int
    best_val_loss: float
    stopped_early: bool
    history: list[dict[str, float]] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)
    loss_png: Path | None = None
    rollout_png: Path | None = None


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


class _Trainer:
    def __init__(self, data: InteractionSet, tree: Any, cfg: Config) -> None:
        self.data, self.cfg = data, cfg
        self.builder = GraphBuilder(tree, make_resolution(tree, cfg.graph), cfg.graph, cfg.sim)
        b = self.builder
        self.geometry = (b.axis, b.half_length, b.contact_radius)
        n, t = data.n_trajectories, data.steps
        rng = np.random.default_rng([cfg.seed, 7])
        order = rng.permutation(n)
        n_val = int(round(cfg.train.val_frac * n))
        if cfg.train.val_frac > 0 and n >= 2:
            n_val = min(max(n_val, 1), n - 1)
        self.val_traj = np.sort(order[:n_val])
        self.train_traj = np.sort(order[n_val:])
        grid = np.stack(np.meshgrid(self.train_traj, np.arange(t), indexing="ij"), -1)
        self.train_samples = grid.reshape(-1, 2)
        vgrid = np.stack(np.meshgrid(self.val_traj, np.arange(t), indexing="ij"), -1)
        vs = vgrid.reshape(-1, 2)
        if len(vs) > cfg.train.val_max_samples:
            vs = vs[rng.choice(len(vs), cfg.train.val_max_samples, replace=False)]
        self.val_samples = vs

    def batch(self, samples: np.ndarray) -> tuple[GraphBatch, np.ndarray, np.ndarray]:
        traj, t = samples[:, 0], samples[:, 1]
        return self.builder.batch(list(self.data.omega[traj, t])), traj, t

    def graph(self, samples: np.ndarray, rng: np.random.Generator | None = None):
        """Inputs and normalised-space targets of a minibatch (noise if ``rng`` is given)."""
        batch, traj, t = self.batch(samples)
        pos, vel, act, acc = self.data.rows(batch, traj, t)
        if rng is not None and self.cfg.model.noise_std > 0:
            nv, nx = random_walk_noise(rng, vel, batch.free, self.cfg.model.noise_std)
            vel, pos = vel + nv, pos + nx
            # Target: reach the true next position from the noisy one with its noisy velocity,
            # up to the position noise (learning-to-simulate): a - noise of the newest frame.
            acc = acc - nv[:, 0]
        g = make_graph(batch, pos, vel, act, *self.geometry)
        return g, acc, batch.free

    def stats(self, model: DynamicsModel) -> None:
        rng = np.random.default_rng([self.cfg.seed, 11])
        k = min(self.cfg.train.stats_samples, len(self.train_samples))
        pick = self.train_samples[rng.choice(len(self.train_samples), k, replace=False)]
        node = RunningStats(model.node_norm.mean.numel())
        edge = RunningStats(model.edge_norm.mean.numel())
        glob = RunningStats(model.global_norm.mean.numel())
        target = RunningStats(3)
        bs = self.cfg.train.batch_graphs
        for i in range(0, len(pick), bs):
            g, acc, free = self.graph(pick[i : i + bs])
            node.add(g.nodes)
            edge.add(g.edges)
            glob.add(g.globals)
            target.add(acc[free])
        model.set_stats(node, edge, glob, target)

    def loss(self, model: DynamicsModel, samples, rng=None) -> torch.Tensor:
        g, acc, free = self.graph(samples, rng)
        err = model(g)[free] - model.target_norm(acc[free])
        if self.cfg.train.loss == "l2":
            return (err**2).sum(1).mean()
        return err.norm(dim=1).mean()

    def val_loss(self, model: DynamicsModel) -> float:
        if len(self.val_samples) == 0:
            return float("nan")
        total, count = 0.0, 0
        bs = self.cfg.train.batch_graphs
        with torch.no_grad():
            for i in range(0, len(self.val_samples), bs):
                s = self.val_samples[i : i + bs]
                total += float(self.loss(model, s)) * len(s)
                count += len(s)
        return total / count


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
    batch = builder.batch(list(data.omega[traj, t0]))
    pos, vel, _, _ = data.rows(batch, traj, t0)
    geometry = (builder.axis, builder.half_length, builder.contact_radius)
    free = batch.free
    x0, v0 = pos.clone(), vel[:, 0].clone()
    err_m, err_cv = [], []
    with torch.inference_mode():
        rest = model.rest_output(batch)
        for j in range(steps):
            act = torch.from_numpy(data.actions[traj, t0 + j])
            pos, vel = step(model, batch, pos, vel, act, geometry, rest)
            true = data.truth(batch, traj, t0 + j + 1)
            cv = x0 + (j + 1) * v0
            err_m.append(float((pos - true)[free].norm(dim=1).mean()))
            err_cv.append(float((cv - true)[free].norm(dim=1).mean()))
    return {
        "model": err_m,
        "constant_velocity": err_cv,
        "batch": batch,
        "start": x0,
        "pred": pos,
        "true": true,
        "cv": cv,
    }


def _eval_starts(tr: _Trainer, steps: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng([tr.cfg.seed, 13])
    pool = tr.val_traj if len(tr.val_traj) else tr.train_traj
    n = tr.cfg.train.eval_rollouts
    traj = pool[rng.integers(0, len(pool), n)]
    t0 = rng.integers(0, tr.data.steps - steps + 1, n)
    return traj, t0


def _lr_at(cfg: Config, epoch: int) -> float:
    frac = cfg.train.lr_final_frac
    c = 0.5 * (1 + math.cos(math.pi * min(epoch / max(cfg.train.max_epochs, 1), 1.0)))
    return cfg.train.lr * (frac + (1 - frac) * c)


def train_dynamics(
    shards: Iterable[Mapping[str, np.ndarray]] | Callable[[], Iterable[Mapping[str, np.ndarray]]],
    tree: Any,
    cfg: Config,
    out_dir: str | Path,
    *,
    progress: bool = True,
) -> TrainResult:
    """Train (or resume) on the shards; checkpoints, ``loss.png`` and ``rollout.png`` in out_dir."""
    from tqdm import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if callable(shards):
        shards = shards()
    data = InteractionSet.from_shards(
        shards, tree.n_particles, cfg.graph.velocity_history, cfg.sim.dt
    )
    if data.omega.shape[2] != tree.n_segments:
        raise ValueError(
            f"shards hold K={data.omega.shape[2]} omegas, the tree K={tree.n_segments}"
        )
    tr = _Trainer(data, tree, cfg)
    torch.manual_seed(cfg.seed)
    model = DynamicsModel(cfg.model, cfg.graph, tree.n_segments)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.train.lr)
    last, best = out / "last.pt", out / "best.pt"
    state = {"epoch": 0, "history": [], "best_val": math.inf, "best_epoch": -1, "bad": 0}
    state["stopped"] = False
    if last.exists():
        blob = read_checkpoint(last)
        model.load_state_dict(blob["state_dict"])
        opt.load_state_dict(blob["extra"]["optimizer"])
        state = json.loads(blob["extra"]["trainer"])
    else:
        tr.stats(model)
    bs = cfg.train.batch_graphs
    n_batches = math.ceil(len(tr.train_samples) / bs)
    bar = tqdm(
        total=cfg.train.max_epochs * n_batches,
        initial=state["epoch"] * n_batches,
        disable=not progress,
        desc="train dynamics",
        unit="batch",
    )
    while not state["stopped"] and state["epoch"] < cfg.train.max_epochs:
        epoch = state["epoch"]
        rng = np.random.default_rng([cfg.seed, 17, epoch])
        for group in opt.param_groups:
            group["lr"] = _lr_at(cfg, epoch)
        model.train()
        perm = tr.train_samples[rng.permutation(len(tr.train_samples))]
        total = 0.0
        for i in range(n_batches):
            samples = perm[i * bs : (i + 1) * bs]
            loss = tr.loss(model, samples, rng)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.train.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
            opt.step()
            total += float(loss.detach())
            bar.update(1)
            bar.set_postfix(  # refresh=False: the bar's own mininterval paces the output
                epoch=epoch,
                loss=f"{float(loss.detach()):.4f}",
                best=f"{state['best_val']:.4f}",
                refresh=False,
            )
        model.eval()
        val = tr.val_loss(model)
        state["history"].append({"epoch": epoch, "train_loss": total / n_batches, "val_loss": val})
        state["epoch"] = epoch + 1
        score = val if math.isfinite(val) else total / n_batches
        if score < state["best_val"] * (1.0 - cfg.train.min_improvement):
            state["best_val"], state["best_epoch"], state["bad"] = score, epoch, 0
            save_checkpoint(best, model, cfg, meta={"epoch": epoch, "val_loss": score})
        else:
            state["bad"] += 1
            state["stopped"] = state["bad"] >= cfg.train.patience
        extra = {"optimizer": opt.state_dict(), "trainer": json.dumps(state)}
        save_checkpoint(last, model, cfg, meta={"epoch": epoch}, extra=extra)
    bar.close()
    best_model, _, _ = load_checkpoint(best)
    metrics, rollout = _final_metrics(best_model, tr)
    result = TrainResult(
        best_path=best,
        last_path=last,
        epochs=state["epoch"],
        best_epoch=state["best_epoch"],
        best_val_loss=state["best_val"],
        stopped_early=state["stopped"],
        history=state["history"],
        metrics=metrics,
    )
    result.loss_png = plot_losses(state["history"], out / "loss.png", cfg.train.loss)
    result.rollout_png = plot_rollout(rollout, metrics, out / "rollout.png")
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    return result


def one_step_errors(model: DynamicsModel, tr: _Trainer, samples: np.ndarray) -> tuple[float, float]:
    """Mean free-vertex position error after one step: (model, constant velocity), metres."""
    err_m = err_cv = 0.0
    count = 0
    bs = tr.cfg.train.batch_graphs
    with torch.inference_mode():
        for i in range(0, len(samples), bs):
            g, acc, free = tr.graph(samples[i : i + bs])
            # Position error of one step = acceleration error (x' = x + v + a).
            pred = model.target_norm.inverse(model(g, model.rest_output(g.batch)))
            err_m += float((pred - acc)[free].norm(dim=1).sum())
            err_cv += float(acc[free].norm(dim=1).sum())
            count += int(free.sum())
    return err_m / max(count, 1), err_cv / max(count, 1)


def _final_metrics(model: DynamicsModel, tr: _Trainer) -> tuple[dict[str, Any], dict[str, Any]]:
    steps = min(tr.cfg.train.rollout_steps, tr.data.steps)
    traj, t0 = _eval_starts(tr, steps)
    ro = rollout_errors(model, tr.builder, tr.data, traj, t0, steps)
    samples = tr.val_samples if len(tr.val_samples) else tr.train_samples
    m1, cv1 = one_step_errors(model, tr, samples)
    metrics = {
        "rollout_steps": steps,
        "n_rollouts": len(traj),
        "held_out_trajectories": len(tr.val_traj),
        "one_step_samples": len(samples),
        "one_step_error_model": m1,
        "one_step_error_constant_velocity": cv1,
        "one_step_ratio": m1 / max(cv1, 1e-12),
        "error_model": ro["model"],
        "error_constant_velocity": ro["constant_velocity"],
        "rollout_ratio": ro["model"][-1] / max(ro["constant_velocity"][-1], 1e-12),
        "n_unstable_dropped": tr.data.n_unstable,
    }
    return metrics, ro


_LOSS_LABEL = {
    "norm": "mean vertex acceleration error (normalised)",
    "l2": "mean squared acceleration error (normalised)",
}


def plot_losses(history: list[dict[str, float]], path: Path, loss: str = "norm") -> Path:
    """Training and validation loss per epoch (log scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    fig, ax = plt.subplots(figsize=(6, 4))
    ep = [h["epoch"] for h in history]
    ax.plot(ep, [h["train_loss"] for h in history], "o-", label="train (noisy inputs)")
    ax.plot(ep, [h["val_loss"] for h in history], "s-", label="validation (held out)")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel(_LOSS_LABEL[loss])
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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


__all__ = [
    "InteractionSet",
    "TrainResult",
    "integrate",
    "plot_losses",
    "plot_rollout",
    "random_walk_noise",
    "rollout_errors",
    "train_dynamics",
]
