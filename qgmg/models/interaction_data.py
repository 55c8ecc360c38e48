"""The interaction-shard layout the dynamics model trains on, and its reader.

A shard holds whole trajectories of random pushes (``qgmg.interactions`` writes them): consecutive
states, so velocity histories are real, of only the particles that can ever be a vertex, plus a
random omega per sample. The layout lives here, below both the writer (a job-level module) and the
trainer, and its version is saved with every model trained on it.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np
import torch

from qgmg.graph import GraphBatch

# Version of the layout below (the data_schema_version of dynamics checkpoints).
LAYOUT_VERSION = 1
KEYS = ("particles", "pos", "vel_hist0", "ee_pos", "ee_hist0", "actions", "omega")


def split_rng(seed: int) -> np.random.Generator:
    """The dynamics trainer's generator: its first draw is the trajectory split."""
    return np.random.default_rng([seed, 7])


def trajectory_split(
    n: int, val_frac: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The dynamics trainer's split of ``n`` trajectories (in shard order) into sorted
    (train, validation) indices, drawn from ``split_rng(seed)``: round(val_frac * n) held out,
    at least one of each when ``val_frac`` > 0 and n >= 2. ``qgmg.data.InteractionDataset``
    splits the same way."""
    order = rng.permutation(n)
    n_val = int(round(val_frac * n))
    if val_frac > 0 and n >= 2:
        n_val = min(max(n_val, 1), n - 1)
    return np.sort(order[n_val:]), np.sort(order[:n_val])


def check_shard(arrays: dict[str, np.ndarray]) -> tuple[int, int]:
    """Validate a shard's keys and shapes; returns (trajectories N, steps T)."""
    missing = [k for k in KEYS if k not in arrays]
    if missing:
        raise ValueError(f"interaction shard is missing arrays {missing}; expected {list(KEYS)}")
    pos = arrays["pos"]
    if pos.ndim != 4 or pos.shape[3] != 3:
        raise ValueError(f"shard pos must be (N, T+1, M, 3), got {pos.shape}")
    n, t1, m, _ = pos.shape
    t, h = t1 - 1, arrays["ee_hist0"].shape[1] if arrays["ee_hist0"].ndim == 3 else -1
    expected = {
        "particles": (m,),
        "vel_hist0": (n, m, h, 3),
        "ee_pos": (n, t1, 3),
        "ee_hist0": (n, h, 3),
        "actions": (n, t, 3),
    }
    for k, shape in expected.items():
        if arrays[k].shape != shape:
            raise ValueError(f"shard {k} has shape {arrays[k].shape}; expected {shape}")
    om = arrays["omega"]
    if om.ndim != 3 or om.shape[:2] != (n, t):
        raise ValueError(f"shard omega must be (N, T, K) = ({n}, {t}, K), got {om.shape}")
    return n, t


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

    def fingerprint(self) -> int:
        """A CRC of the stored particles, actions and omegas: a resume must see the same data."""
        crc = 0
        for a in (self.particles, self.actions, self.omega):
            crc = zlib.crc32(np.ascontiguousarray(a).tobytes(), crc)
        return crc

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
