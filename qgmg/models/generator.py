"""The query-guided model generator: a DDPM over ω conditioned on the query graph z_{1-G}.

ε_θ(ω, s_1, s_G, t) (paper, Algorithm "Procedure for ε_θ") runs the shared Encode-Process-Decode
core on z_{1-G} = (BuildGraph(s_1, 1), BuildGraph(s_G, 1)): the full-resolution vertices of s_1
and of s_G with the k-NN edges within each, one end-effector vertex per state (s_t holds the
end-effector, and where it starts decides which segments it pushes) joined to its nearest tree
vertices, and correspondence edges between every z_1 vertex and its z_G twin (both directions,
displacement and direction as attributes). Each tree vertex gets its position, the noisy ω of
its segment and where its state's end-effector is from it (offset and a proximity in (0, 1]), so
the segment under the effector is a per-vertex fact rather than something message passing must
carry from the few vertices joined to it. The global input is a sinusoidal embedding of the
diffusion step. The per-vertex scalar outputs are averaged over each segment's tree vertices (both
copies) to give the K noise predictions.

Schedule and sampler follow Ho et al. (DDPM) with the cosine β schedule of Nichol & Dhariwal:
ω ∈ {0,1} is mapped to {-1,1}, sampling uses the posterior q(x_{t-1} | x_t, x̂_0) with the
fixed-small variance β̃_t and x̂_0 clipped to [-1,1]; the final sample is thresholded at 0.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from qgmg import config as C
from qgmg.graph.resolution import Resolution
from qgmg.models.gnn import EncodeProcessDecode

# Checkpoint identity, the same keys as the dynamics checkpoints (qgmg.models.checkpoint).
FORMAT = "qgmg.generator"
# Of the checkpoint layout written by ModelGenerator.checkpoint; 2 added the end-effector vertices,
# 3 the per-vertex effector offset and proximity.
FORMAT_VERSION = 3
DATA_SCHEMA_VERSION = 1  # of the (s_1, s_G, ω*) examples the generator was trained on

# Edge types of z_{1-G}: within s_1 or s_G (k-NN), correspondence z_1 -> z_G and z_G -> z_1
# (tree twins and the two effector vertices), and effector <-> its nearest tree vertices.
EDGE_WITHIN, EDGE_FORWARD, EDGE_BACKWARD, EDGE_EFFECTOR = 0, 1, 2, 3
N_EDGE_TYPES = 4
# Edge features, as BuildGraph's: d = x_sender - x_receiver (3) scaled per edge type, |d| (1),
# the unit direction d/|d| (3), one-hot type (N_EDGE_TYPES).
EDGE_IN = 3 + 1 + 3 + N_EDGE_TYPES
# Node features from the effector of the vertex's own state: offset (3) and proximity (1).
EFFECTOR_FEATURES = 4


# --------------------------------------------------------------------------------------------
# DDPM schedule, forward noising and the posterior sampling step
# --------------------------------------------------------------------------------------------


def cosine_alpha_bar(t: np.ndarray, steps: int, s: float) -> np.ndarray:
    """Closed-form ᾱ_t = f(t)/f(0), f(t) = cos²(((t/T + s)/(1 + s))·π/2) (Nichol & Dhariwal)."""
    t = np.asarray(t, dtype=np.float64)

    def f(u: np.ndarray | float) -> np.ndarray:
        return np.cos((u / steps + s) / (1.0 + s) * math.pi / 2.0) ** 2

    return f(t) / f(0.0)


@dataclass(frozen=True)
class Schedule:
    """A DDPM noise schedule; row t-1 of every (T,) tensor belongs to diffusion step t ∈ [1, T]."""

    betas: torch.Tensor  # β_t, float64
    alphas: torch.Tensor  # α_t = 1 - β_t
    alpha_bars: torch.Tensor  # ᾱ_t = Π_{i<=t} α_i (recomputed from the capped β)
    alpha_bars_prev: torch.Tensor  # ᾱ_{t-1}, with ᾱ_0 = 1
    posterior_variance: torch.Tensor  # β̃_t = (1 - ᾱ_{t-1})/(1 - ᾱ_t) β_t, fixed small (0 at t=1)

    @property
    def steps(self) -> int:
        """T, the number of diffusion steps."""
        return int(self.betas.shape[0])

    def to(self, device: torch.device | str) -> Schedule:
        """The same schedule with its tensors on ``device`` (avoids a copy per sampling step)."""
        return Schedule(*(getattr(self, f).to(device) for f in self.__dataclass_fields__))

    def at(self, name: str, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """Values of schedule tensor ``name`` at steps t (B,), shaped (B, 1) like ``like``."""
        values: torch.Tensor = getattr(self, name)
        return values.to(like.device)[t - 1].to(like.dtype).unsqueeze(-1)


def cosine_schedule(steps: int, s: float = 0.008, beta_max: float = 0.999) -> Schedule:
    """β_t = min(1 - ᾱ_t/ᾱ_{t-1}, beta_max) from the closed-form cosine ᾱ, t = 1..T."""
    if int(steps) != steps or steps < 1:
        raise ValueError(f"diffusion steps must be an integer >= 1, got {steps!r}")
    if not 0.0 <= s <= 1.0:
        raise ValueError(f"cosine offset s must be in [0, 1], got {s}")
    if not 0.0 < beta_max < 1.0:
        raise ValueError(f"beta_max must be in (0, 1), got {beta_max}")
    ab = cosine_alpha_bar(np.arange(steps + 1), steps, s)
    betas = np.minimum(1.0 - ab[1:] / ab[:-1], beta_max)
    alphas = 1.0 - betas
    alpha_bars = np.cumprod(alphas)
    prev = np.concatenate([[1.0], alpha_bars[:-1]])
    post_var = (1.0 - prev) / (1.0 - alpha_bars) * betas
    t64 = [
        torch.tensor(a, dtype=torch.float64) for a in (betas, alphas, alpha_bars, prev, post_var)
    ]
    return Schedule(*t64)


def schedule_from_config(cfg: C.GeneratorConfig) -> Schedule:
    """The cosine schedule named by a ``GeneratorConfig``."""
    return cosine_schedule(cfg.diffusion_steps, cfg.cosine_s, cfg.beta_max)


def _check_steps(sched: Schedule, t: torch.Tensor, rows: int) -> None:
    if t.dtype != torch.int64 or t.shape != (rows,):
        raise ValueError(f"t must be an int64 tensor of shape ({rows},), got {t.dtype} {t.shape}")
    if rows and (int(t.min()) < 1 or int(t.max()) > sched.steps):
        raise ValueError(f"diffusion steps t must lie in [1, {sched.steps}]")


def q_sample(
    sched: Schedule, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor
) -> torch.Tensor:
    """Forward noising x_t = √ᾱ_t x_0 + √(1 - ᾱ_t) ε, a draw of q(x_t | x_0); x0 (B, K), t (B,)."""
    if noise.shape != x0.shape or x0.ndim != 2:
        raise ValueError(f"x0 and noise must both be (B, K), got {x0.shape} and {noise.shape}")
    _check_steps(sched, t, x0.shape[0])
    ab = sched.at("alpha_bars", t, x0)
    return ab.sqrt() * x0 + (1.0 - ab).sqrt() * noise


def predict_x0(
    sched: Schedule, x_t: torch.Tensor, t: torch.Tensor, eps: torch.Tensor
) -> torch.Tensor:
    """x̂_0 = (x_t - √(1 - ᾱ_t) ε̂) / √ᾱ_t, the clean sample implied by a noise prediction."""
    ab = sched.at("alpha_bars", t, x_t)
    return (x_t - (1.0 - ab).sqrt() * eps) / ab.sqrt()


def posterior_step(
    sched: Schedule,
    x_t: torch.Tensor,
    t: torch.Tensor,
    eps: torch.Tensor,
    noise: torch.Tensor,
    clip: bool = True,
) -> torch.Tensor:
    """One DDPM reverse step: x_{t-1} = μ̃_t(x_t, x̂_0) + √β̃_t · noise, x̂_0 optionally clipped.

    Without clipping this equals the paper's update (1/√α_t)(x_t - β_t/√(1-ᾱ_t) ε̂) + σ_t x.
    """
    if x_t.shape != eps.shape or x_t.shape != noise.shape or x_t.ndim != 2:
        raise ValueError(
            f"x_t, eps and noise must all be (B, K), got {x_t.shape}, {eps.shape}, {noise.shape}"
        )
    _check_steps(sched, t, x_t.shape[0])
    x0 = predict_x0(sched, x_t, t, eps)
    if clip:
        x0 = x0.clamp(-1.0, 1.0)
    beta = sched.at("betas", t, x_t)
    ab = sched.at("alpha_bars", t, x_t)
    ab_prev = sched.at("alpha_bars_prev", t, x_t)
    alpha = sched.at("alphas", t, x_t)
    mean = (ab_prev.sqrt() * beta / (1.0 - ab)) * x0 + (
        alpha.sqrt() * (1.0 - ab_prev) / (1.0 - ab)
    ) * x_t
    var = sched.at("posterior_variance", t, x_t)
    return mean + var.sqrt() * noise


def to_signed(omega: np.ndarray | torch.Tensor) -> torch.Tensor:
    """ω ∈ {0,1} -> x_0 = 2ω - 1 ∈ {-1,1} as float32."""
    return torch.as_tensor(np.asarray(omega), dtype=torch.float32) * 2.0 - 1.0


def to_binary(x: torch.Tensor) -> np.ndarray:
    """A denoised sample thresholded at 0 -> ω as int8 (x > 0 means full resolution)."""
    return (x > 0).to(torch.int8).cpu().numpy()


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10_000.0) -> torch.Tensor:
    """Sinusoidal embedding (B, dim) of integer steps t (B,): [sin(t·f_i), cos(t·f_i)]."""
    if dim < 2 or dim % 2:
        raise ValueError(f"the timestep embedding size must be even and >= 2, got {dim}")
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device) / half)
    args = t.to(torch.float32).unsqueeze(-1) * freqs
    return torch.cat([torch.sin(args), torch.cos(args)], dim=-1)


def mode_baseline(omega_star: np.ndarray) -> np.ndarray:
    """The most frequent row of ω* (N, K) as (K,) int8; ties go to the fewest full segments, then
    the lexicographically smallest ω (the cheaper model first, and always the same answer)."""
    arr = np.asarray(omega_star)
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"omega_star must be a non-empty (N, K) array, got shape {arr.shape}")
    if not np.isin(arr, (0, 1)).all():
        raise ValueError("omega_star must hold only 0/1 values")
    rows, counts = np.unique(arr.astype(np.int8), axis=0, return_counts=True)
    # np.unique sorts rows lexicographically; lexsort keys: last is primary.
    order = np.lexsort((np.arange(len(rows)), rows.sum(1), -counts))
    return rows[order[0]].astype(np.int8)


# --------------------------------------------------------------------------------------------
# z_{1-G}: the query graph, its normalisation and flat batching
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class QueryLayout:
    """The fixed structure of z_{1-G} for one tree: full-resolution vertices and their edges.

    Rows 0..V-1 are the z_1 tree vertices, rows V..2V-1 their z_G twins (same particles, same
    order), row 2V the z_1 end-effector and row 2V+1 the z_G one. Each effector vertex is joined
    (both ways) to its ``effector_k`` nearest tree vertices of the same state; those edges depend
    on the query and are found when a batch is built.
    """

    particles: np.ndarray  # (V,) int64 particle of each vertex, ordered by segment
    segment: np.ndarray  # (V,) int64 segment of each vertex
    mesh_senders: np.ndarray  # (Em,) int64 BuildGraph's full-resolution k-NN edges (both ways)
    mesh_receivers: np.ndarray  # (Em,) int64
    n_segments: int  # K
    n_particles: int  # P of the tree the point clouds come from
    effector_k: int  # tree vertices each effector vertex is joined to

    def __post_init__(self) -> None:
        v = len(self.particles)
        if v == 0 or self.segment.shape != (v,):
            raise ValueError("a query layout needs V >= 1 vertices, each with a segment")
        if self.mesh_senders.shape != self.mesh_receivers.shape:
            raise ValueError("mesh senders and receivers must have the same shape")
        if len(self.mesh_senders) and max(self.mesh_senders.max(), self.mesh_receivers.max()) >= v:
            raise ValueError(f"mesh edges index past the V={v} vertices")
        if int(self.particles.max()) >= self.n_particles:
            raise ValueError(
                f"vertex particle {self.particles.max()} is not in a tree of {self.n_particles}"
            )
        missing = np.setdiff1d(np.arange(self.n_segments), self.segment)
        if len(missing):
            raise ValueError(f"segments {missing.tolist()} have no vertex; expected all K")
        if not 1 <= self.effector_k <= v:
            raise ValueError(f"effector_k must be in [1, V={v}], got {self.effector_k}")

    @classmethod
    def from_tree(
        cls, tree: Any, cfg: C.Config, resolution: Resolution | None = None
    ) -> QueryLayout:
        """BuildGraph's full-resolution topology of ``tree`` (ω = 1^K) as a query layout."""
        from qgmg.graph.build import GraphBuilder
        from qgmg.graph.resolution import make_resolution

        res = resolution if resolution is not None else make_resolution(tree, cfg.graph)
        topo = GraphBuilder(tree, res, cfg.graph, cfg.sim).topology(
            np.ones(res.n_segments, dtype=np.int8)
        )
        return cls(
            particles=np.asarray(topo.particles, dtype=np.int64),
            segment=np.asarray(topo.segment, dtype=np.int64),
            mesh_senders=np.asarray(topo.senders, dtype=np.int64),
            mesh_receivers=np.asarray(topo.receivers, dtype=np.int64),
            n_segments=int(tree.n_segments),
            n_particles=int(tree.n_particles),
            effector_k=min(int(cfg.generator.effector_k), len(topo.particles)),
        )

    @property
    def n_vertices(self) -> int:
        """V, tree vertices per state (z_{1-G} has 2V + 2 nodes with the two effectors)."""
        return int(self.particles.shape[0])

    @property
    def n_nodes(self) -> int:
        """2V + 2: both states' tree vertices, then the z_1 and z_G end-effector vertices."""
        return 2 * self.n_vertices + 2

    def edges(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(senders, receivers, type) of the query-independent edges of one z_{1-G}: mesh of z_1,
        mesh of z_G, then twins both ways (the V tree pairs and the effector pair)."""
        v = self.n_vertices
        s, r = self.mesh_senders, self.mesh_receivers
        twin = np.arange(v + 1, dtype=np.int64)
        twin[v] = 2 * v  # the z_1 effector's twin is the z_G effector at 2V + 1
        senders = np.concatenate([s, s + v, twin, twin + np.r_[np.full(v, v), 1]])
        receivers = np.concatenate([r, r + v, twin + np.r_[np.full(v, v), 1], twin])
        types = np.concatenate(
            [
                np.full(2 * len(s), EDGE_WITHIN),
                np.full(v + 1, EDGE_FORWARD),
                np.full(v + 1, EDGE_BACKWARD),
            ]
        ).astype(np.int64)
        return senders, receivers, types

    def effector_offsets(self, positions: torch.Tensor) -> torch.Tensor:
        """(Q, 2V, 3): from each tree vertex to the end-effector of its own state, for node
        positions (Q, 2V + 2, 3). The effector edges and node features both derive from it."""
        v = self.n_vertices
        ee = positions[:, 2 * v :]  # (Q, 2, 3): the effector at s_1, at s_G
        return torch.cat([ee[:, :1] - positions[:, :v], ee[:, 1:] - positions[:, v : 2 * v]], 1)

    def effector_nearest(self, offsets: torch.Tensor) -> torch.Tensor:
        """(Q, 2k) rows of each effector's k nearest tree vertices, z_1's then z_G's."""
        q, v, k = offsets.shape[0], self.n_vertices, self.effector_k
        dist = offsets.norm(dim=-1).view(q, 2, v)
        first = torch.tensor([0, v], device=offsets.device).view(1, 2, 1)  # z_G rows start at V
        return (dist.topk(k, dim=2, largest=False).indices + first).reshape(q, 2 * k)

    def effector_edges(self, offsets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-query (senders, receivers), each (Q, 4k): every effector vertex to its k nearest
        tree vertices of the same state and back, from ``effector_offsets``."""
        near = self.effector_nearest(offsets)
        k, v = self.effector_k, self.n_vertices
        ee_rows = (2 * v + torch.arange(2, device=near.device)).repeat_interleave(k)
        ee_rows = ee_rows.expand_as(near)
        return torch.cat([ee_rows, near], dim=1), torch.cat([near, ee_rows], dim=1)

    def check_clouds(
        self, s1: Any, sg: Any, ee1: Any = None, eeg: Any = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Point clouds as (Q, P, 3) and effector positions as (Q, 3), float32.

        ``s1`` / ``sg`` are States (their ``ee_pos`` is the effector) or position arrays, a
        (P, 3) pair or (Q, P, 3); with arrays, ``ee1`` / ``eeg`` give the effector, (3,) or (Q, 3).
        """
        a, b = _positions(s1, "s1"), _positions(sg, "sG")
        a = a[None] if a.ndim == 2 else a
        b = b[None] if b.ndim == 2 else b
        want = f"(P, 3) or (Q, P, 3) with P = {self.n_particles}"
        for name, x in (("s1", a), ("sG", b)):
            if x.ndim != 3 or x.shape[1:] != (self.n_particles, 3):
                raise ValueError(f"{name} point cloud must be {want}, got shape {x.shape}")
            if not np.isfinite(x).all():
                raise ValueError(f"{name} point cloud holds non-finite values")
        if a.shape[0] != b.shape[0]:
            raise ValueError(
                f"s1 and sG must hold the same number of queries, got {a.shape[0]} and {b.shape[0]}"
            )
        effectors = []
        for name, state, ee in (("ee1", s1, ee1), ("eeg", sg, eeg)):
            e = _effector(state, ee, name)
            e = e[None] if e.ndim == 1 else e
            if e.shape != (a.shape[0], 3):
                raise ValueError(
                    f"{name} (end-effector position) must be (3,) or (Q, 3) with Q = {a.shape[0]}, "
                    f"got shape {e.shape}"
                )
            if not np.isfinite(e).all():
                raise ValueError(f"{name} (end-effector position) holds non-finite values")
            effectors.append(e)
        return a, b, effectors[0], effectors[1]

    def query_positions(self, s1: Any, sg: Any, ee1: Any = None, eeg: Any = None) -> np.ndarray:
        """Node positions (Q, 2V + 2, 3) float32 of z_{1-G}: the z_1 tree vertices, their z_G
        twins, then the z_1 and z_G end-effectors (arguments as ``check_clouds``)."""
        a, b, e1, eg = self.check_clouds(s1, sg, ee1, eeg)
        return np.concatenate(
            [a[:, self.particles], b[:, self.particles], e1[:, None], eg[:, None]], axis=1
        )

    def to_dict(self) -> dict[str, Any]:
        """Checkpoint-safe form (tensors and ints only)."""
        return {
            "particles": torch.from_numpy(self.particles),
            "segment": torch.from_numpy(self.segment),
            "mesh_senders": torch.from_numpy(self.mesh_senders),
            "mesh_receivers": torch.from_numpy(self.mesh_receivers),
            "n_segments": self.n_segments,
            "n_particles": self.n_particles,
            "effector_k": self.effector_k,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> QueryLayout:
        """Inverse of ``to_dict``."""
        arr = {k: d[k].numpy().astype(np.int64) for k in ("particles", "segment")}
        return cls(
            mesh_senders=d["mesh_senders"].numpy().astype(np.int64),
            mesh_receivers=d["mesh_receivers"].numpy().astype(np.int64),
            n_segments=int(d["n_segments"]),
            n_particles=int(d["n_particles"]),
            effector_k=int(d["effector_k"]),
            **arr,
        )


def _positions(x: Any, name: str) -> np.ndarray:
    if hasattr(x, "pos"):  # a State: (B, P, 3); B = 1 is one cloud
        pos = np.asarray(x.pos, dtype=np.float32)
        return pos[0] if pos.ndim == 3 and pos.shape[0] == 1 else pos
    try:
        return np.asarray(x, dtype=np.float32)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be an array of particle positions or a State") from e


def _effector(state: Any, ee: Any, name: str) -> np.ndarray:
    """The effector position(s) given explicitly, else the State's ``ee_pos``."""
    if ee is None:
        if not hasattr(state, "ee_pos"):
            raise ValueError(
                f"{name}: the end-effector position is part of the query; pass it, (3,) or "
                f"(Q, 3), when the states are plain position arrays"
            )
        ee = state.ee_pos
    try:
        return np.asarray(ee, dtype=np.float32)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be an array of end-effector positions") from e


@dataclass(frozen=True)
class Normaliser:
    """Input scaling fitted on training queries: positions centred and scaled, edges per type."""

    pos_centre: tuple[float, float, float]
    pos_scale: float  # RMS distance of tree vertices from the centre
    within_scale: float  # RMS length of the k-NN edges
    corr_scale: float  # RMS displacement between twins (what moved between s_1 and s_G)
    effector_scale: float  # RMS length of the effector <-> nearest tree vertex edges

    @classmethod
    def fit(cls, layout: QueryLayout, positions: np.ndarray) -> Normaliser:
        """Statistics of query node positions (N, 2V + 2, 3) (the training split)."""
        if positions.ndim != 3 or positions.shape[0] == 0 or positions.shape[1] != layout.n_nodes:
            raise ValueError(
                f"cannot fit a normaliser on positions of shape {positions.shape}; expected "
                f"(N, {layout.n_nodes}, 3) with N >= 1"
            )
        v = layout.n_vertices
        pos = positions.astype(np.float64)
        tree = pos[:, : 2 * v]
        centre = tree.reshape(-1, 3).mean(0)
        pos_scale = max(float(np.sqrt(((tree - centre) ** 2).sum(-1).mean())), 1e-6)
        s, r = layout.mesh_senders, layout.mesh_receivers
        within = ((pos[:, s] - pos[:, r]) ** 2).sum(-1) if len(s) else np.ones(1)
        corr = ((pos[:, v : 2 * v] - pos[:, :v]) ** 2).sum(-1)
        off = layout.effector_offsets(torch.from_numpy(pos))
        near = layout.effector_nearest(off)
        ee = (off.gather(1, near.unsqueeze(-1).expand(-1, -1, 3)) ** 2).sum(-1).numpy()
        floor = 1e-6 * pos_scale  # a set of still queries must not divide by zero
        return cls(
            pos_centre=(float(centre[0]), float(centre[1]), float(centre[2])),
            pos_scale=pos_scale,
            within_scale=max(float(np.sqrt(within.mean())), floor),
            corr_scale=max(float(np.sqrt(corr.mean())), floor),
            effector_scale=max(float(np.sqrt(ee.mean())), floor),
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain floats (checkpoint-safe)."""
        return {
            "pos_centre": list(self.pos_centre),
            "pos_scale": self.pos_scale,
            "within_scale": self.within_scale,
            "corr_scale": self.corr_scale,
            "effector_scale": self.effector_scale,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normaliser:
        """Inverse of ``to_dict``."""
        c = [float(x) for x in d["pos_centre"]]
        return cls(
            (c[0], c[1], c[2]),
            float(d["pos_scale"]),
            float(d["within_scale"]),
            float(d["corr_scale"]),
            float(d["effector_scale"]),
        )


@dataclass
class FlatBatch:
    """G query graphs z_{1-G} concatenated into one flat graph, as tensors ready for ε_θ."""

    # (N, 3 + 1 + K + 1 + 4): position, goal flag, segment, effector flag, effector offset and
    # proximity (zero on the effector vertices themselves)
    static_nodes: torch.Tensor
    node_graph: torch.Tensor  # (N,) int64 graph of each node
    # (N,) int64 graph * K + segment: where a tree vertex's ω sits in x_t.flatten(); the
    # effector vertices point one past the end (G * K), a slot that always holds 0.
    node_slot: torch.Tensor
    slot_count: torch.Tensor  # (G * K,) float32 tree vertices per (graph, segment)
    edges: torch.Tensor  # (E, EDGE_IN)
    senders: torch.Tensor  # (E,) int64
    receivers: torch.Tensor  # (E,) int64
    n_graphs: int


class BatchBuilder:
    """Flat batches of z_{1-G} for one layout and normaliser (index tensors prepared once)."""

    def __init__(
        self, layout: QueryLayout, norm: Normaliser, device: torch.device | str = "cpu"
    ) -> None:
        self.layout = layout
        self.norm = norm
        self.device = torch.device(device)
        dev = self.device
        s, r, types = layout.edges()
        n_dyn = 4 * layout.effector_k  # effector edges per query, both states, both ways
        types = np.concatenate([types, np.full(n_dyn, EDGE_EFFECTOR)])
        self.static_senders = torch.from_numpy(s).to(dev)
        self.static_receivers = torch.from_numpy(r).to(dev)
        self.edge_type = torch.from_numpy(types).to(dev)
        scales = [norm.within_scale, norm.corr_scale, norm.corr_scale, norm.effector_scale]
        self.edge_scale = torch.tensor(scales, device=dev)[self.edge_type].unsqueeze(-1)
        self.type_onehot = nn.functional.one_hot(self.edge_type, N_EDGE_TYPES).to(torch.float32)
        v, k = layout.n_vertices, layout.n_segments
        seg = torch.from_numpy(np.concatenate([layout.segment, layout.segment])).to(dev)
        goal = torch.cat([torch.zeros(v), torch.ones(v), torch.tensor([0.0, 1.0])])
        onehot = torch.cat(
            [nn.functional.one_hot(seg, k).to(torch.float32), torch.zeros(2, k, device=dev)]
        )
        is_effector = torch.cat([torch.zeros(2 * v), torch.ones(2)])
        self.node_static = torch.cat(
            [goal.unsqueeze(-1).to(dev), onehot, is_effector.unsqueeze(-1).to(dev)], dim=-1
        )  # (2V + 2, 1 + K + 1)
        self.node_segment = seg  # (2V,) segments of the tree rows
        self.centre = torch.tensor(norm.pos_centre, dtype=torch.float32, device=dev)
        self.seg_count = torch.bincount(seg, minlength=k).to(torch.float32)

    def _effector_features(self, offsets: torch.Tensor) -> torch.Tensor:
        """(Q, 2V + 2, 4): each tree vertex's offset to its state's effector (in pos_scale units)
        and proximity s / (s + |offset|) with s the effector edge scale; 0 on the effectors."""
        scale = self.norm.effector_scale
        near = scale / (scale + offsets.norm(dim=-1, keepdim=True))
        tree = torch.cat([offsets / self.norm.pos_scale, near], dim=-1)
        return torch.cat([tree, tree.new_zeros(tree.shape[0], 2, EFFECTOR_FEATURES)], dim=1)

    def build(self, positions: np.ndarray | torch.Tensor, repeats: int = 1) -> FlatBatch:
        """A FlatBatch of queries (Q, 2V + 2, 3), each repeated ``repeats`` times (n ω samples)."""
        pos = torch.as_tensor(positions, dtype=torch.float32).to(self.device)
        n_nodes, k = self.layout.n_nodes, self.layout.n_segments
        if pos.ndim != 3 or pos.shape[1:] != (n_nodes, 3):
            raise ValueError(f"query positions must be (Q, {n_nodes}, 3), got {tuple(pos.shape)}")
        q = pos.shape[0]
        offsets = self.layout.effector_offsets(pos)  # once, for the edges and the node features
        es, er = self.layout.effector_edges(offsets)
        senders = torch.cat([self.static_senders.expand(q, -1), es], dim=1)  # (Q, E)
        receivers = torch.cat([self.static_receivers.expand(q, -1), er], dim=1)
        # Edge features of each distinct query once; repeats share them.
        rows = torch.arange(q, device=self.device).unsqueeze(1)
        d = (pos[rows, senders] - pos[rows, receivers]) / self.edge_scale
        length = d.norm(dim=-1, keepdim=True)
        direction = d / length.clamp_min(1e-6)
        onehot = self.type_onehot.expand(q, -1, -1)
        edges = torch.cat([d, length, direction, onehot], dim=-1)
        nodes = torch.cat(
            [
                (pos - self.centre) / self.norm.pos_scale,
                self.node_static.expand(q, -1, -1),
                self._effector_features(offsets),
            ],
            dim=-1,
        )
        if repeats > 1:
            edges = edges.repeat_interleave(repeats, 0)
            nodes = nodes.repeat_interleave(repeats, 0)
            senders = senders.repeat_interleave(repeats, 0)
            receivers = receivers.repeat_interleave(repeats, 0)
        g = nodes.shape[0]
        base = (torch.arange(g, device=self.device) * n_nodes).unsqueeze(1)
        node_graph = torch.arange(g, device=self.device).repeat_interleave(n_nodes)
        tree_slot = node_graph.view(g, n_nodes)[:, :-2] * k + self.node_segment
        sentinel = torch.full((g, 2), g * k, dtype=torch.int64, device=self.device)
        return FlatBatch(
            static_nodes=nodes.reshape(g * n_nodes, -1),
            node_graph=node_graph,
            node_slot=torch.cat([tree_slot, sentinel], dim=1).reshape(-1),
            slot_count=self.seg_count.repeat(g),
            edges=edges.reshape(-1, EDGE_IN),
            senders=(senders + base).reshape(-1),
            receivers=(receivers + base).reshape(-1),
            n_graphs=g,
        )


# --------------------------------------------------------------------------------------------
# ε_θ and the model generator
# --------------------------------------------------------------------------------------------


class EpsilonTheta(nn.Module):
    """ε_θ(x_t, s_1, s_G, t) on a FlatBatch: shared core, a scalar per vertex, segment means."""

    def __init__(self, n_segments: int, cfg: C.GeneratorConfig) -> None:
        super().__init__()
        if cfg.time_embed % 2:
            raise ValueError(f"generator.time_embed must be even, got {cfg.time_embed}")
        self.n_segments = int(n_segments)
        self.time_embed = int(cfg.time_embed)
        self.core = EncodeProcessDecode(
            # position, ω of its segment, goal flag, segment one-hot, effector flag, offset to
            # the effector and proximity
            node_in=3 + 1 + 1 + self.n_segments + 1 + EFFECTOR_FEATURES,
            edge_in=EDGE_IN,
            out_dim=1,
            latent=cfg.latent,
            mp_steps=cfg.mp_steps,
            mlp_layers=cfg.mlp_layers,
            global_in=cfg.time_embed,
        )

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, batch: FlatBatch) -> torch.Tensor:
        """Noise prediction (G, K) for noisy ω x_t (G, K) at steps t (G,)."""
        g, k = batch.n_graphs, self.n_segments
        if x_t.shape != (g, k):
            raise ValueError(f"x_t must be (G, K) = ({g}, {k}), got {tuple(x_t.shape)}")
        # Slot G * K holds 0: the effector vertices have no segment and no ω.
        slots = torch.cat([x_t.reshape(-1), x_t.new_zeros(1)])
        omega_v = slots.index_select(0, batch.node_slot).unsqueeze(-1)
        s = batch.static_nodes
        nodes = torch.cat([s[:, :3], omega_v, s[:, 3:]], dim=-1)
        glob = timestep_embedding(t, self.time_embed)
        out = self.core(nodes, batch.edges, batch.senders, batch.receivers, glob, batch.node_graph)
        sums = torch.zeros(g * k + 1, device=out.device, dtype=out.dtype)
        sums = sums.index_add(0, batch.node_slot, out[:, 0])[:-1]  # drop the effectors' slot
        return (sums / batch.slot_count).reshape(g, k)


class ModelGenerator:
    """M_θ(s_1, s_G): ω samples from the trained diffusion model, plus its checkpoint I/O."""

    def __init__(
        self,
        net: EpsilonTheta,
        layout: QueryLayout,
        norm: Normaliser,
        cfg: C.Config,
        device: torch.device | str = "cpu",
    ) -> None:
        if net.n_segments != layout.n_segments:
            raise ValueError(f"net has K={net.n_segments}, the layout K={layout.n_segments}")
        self.cfg = cfg
        self.layout = layout
        self.norm = norm
        self.device = torch.device(device)
        self.schedule = schedule_from_config(cfg.generator).to(self.device)
        self.net = net.to(self.device)
        self.batches = BatchBuilder(layout, norm, self.device)

    @classmethod
    def create(
        cls,
        layout: QueryLayout,
        norm: Normaliser,
        cfg: C.Config,
        device: torch.device | str = "cpu",
        seed: int = 0,
    ) -> ModelGenerator:
        """A fresh (untrained) generator; its initial weights are seeded by ``seed``."""
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            net = EpsilonTheta(layout.n_segments, cfg.generator)
        return cls(net, layout, norm, cfg, device)

    @property
    def n_segments(self) -> int:
        """K, the length of the sampled ω."""
        return self.layout.n_segments

    @torch.inference_mode()
    def denoise(self, positions: np.ndarray, n: int, gen: torch.Generator) -> torch.Tensor:
        """T reverse steps for n samples of each query (Q, 2V + 2, 3) at once: x_0 (Q, n, K)."""
        if int(n) != n or n < 1:
            raise ValueError(f"the number of samples n must be an integer >= 1, got {n!r}")
        self.net.eval()
        q, k = positions.shape[0], self.n_segments
        batch = self.batches.build(positions, repeats=int(n))  # built once for all T steps
        rows = q * int(n)
        # Noise is drawn on the CPU so a seed gives the same samples on any device.
        x = torch.randn(rows, k, generator=gen).to(self.device)
        for step in range(self.schedule.steps, 0, -1):
            t = torch.full((rows,), step, dtype=torch.int64, device=self.device)
            eps = self.net(x, t, batch)
            noise = torch.randn(rows, k, generator=gen).to(self.device)
            x = posterior_step(self.schedule, x, t, eps, noise)
        return x.reshape(q, int(n), k)

    def sample_queries(
        self,
        s1: Any,
        sg: Any,
        n: int,
        *,
        ee1: Any = None,
        eeg: Any = None,
        seed: int | None = None,
    ) -> tuple[np.ndarray, float]:
        """n ω samples (Q, n, K) int8 for each of Q queries, one flat batch, and the seconds.

        s1, sG: (Q, P, 3) clouds with the effector positions ee1, eeg (Q, 3), or States.
        """
        start = time.perf_counter()
        return self._draw(self.layout.query_positions(s1, sg, ee1, eeg), n, seed, start)

    def sample(
        self,
        s1: Any,
        sg: Any,
        n: int,
        *,
        ee1: Any = None,
        eeg: Any = None,
        seed: int | None = None,
    ) -> tuple[np.ndarray, float]:
        """n ω samples (n, K) int8 for one query and the seconds it took, graph building
        included (it is part of planning time). s1, sG: B=1 States, or (P, 3) clouds with the
        effector positions ee1, eeg (3,)."""
        start = time.perf_counter()
        positions = self.layout.query_positions(s1, sg, ee1, eeg)
        if positions.shape[0] != 1:
            raise ValueError(
                f"sample takes one query, got {positions.shape[0]} (use sample_queries)"
            )
        omegas, seconds = self._draw(positions, n, seed, start)
        return omegas[0], seconds

    def _draw(
        self, positions: np.ndarray, n: int, seed: int | None, start: float
    ) -> tuple[np.ndarray, float]:
        """n thresholded samples (Q, n, K) for query node positions, and seconds since start."""
        gen = torch.Generator()
        if seed is None:
            gen.seed()
        else:
            gen.manual_seed(int(seed))
        omegas = to_binary(self.denoise(positions, n, gen))
        return omegas, time.perf_counter() - start

    def to(self, device: torch.device | str) -> ModelGenerator:
        """Move the network and the batch index tensors to ``device`` (returns self)."""
        self.device = torch.device(device)
        self.net.to(self.device)
        self.schedule = self.schedule.to(self.device)
        self.batches = BatchBuilder(self.layout, self.norm, self.device)
        return self

    # ---- checkpoints -----------------------------------------------------------------------

    def checkpoint(self) -> dict[str, Any]:
        """The checkpoint payload: weights, config JSON, normalisation, layout, schema version."""
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "data_schema_version": DATA_SCHEMA_VERSION,
            "config": C.dumps(self.cfg),
            "state_dict": {k: v.detach().cpu() for k, v in self.net.state_dict().items()},
            "normaliser": self.norm.to_dict(),
            "layout": self.layout.to_dict(),
        }

    def save(self, path: str | Path, extra: dict[str, Any] | None = None) -> None:
        """Write the checkpoint atomically (temp file + rename); ``extra`` adds trainer state."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        payload = self.checkpoint()
        if extra:
            payload.update(extra)
        tmp = path.with_name(path.name + ".tmp")
        torch.save(payload, tmp)
        tmp.replace(path)

    @classmethod
    def from_checkpoint(
        cls, ckpt: dict[str, Any], device: torch.device | str = "cpu"
    ) -> ModelGenerator:
        """Rebuild a generator from a loaded checkpoint dict."""
        if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
            raise ValueError(f"not a {FORMAT} checkpoint")
        for key, want in (
            ("format_version", FORMAT_VERSION),
            ("data_schema_version", DATA_SCHEMA_VERSION),
        ):
            if ckpt.get(key) != want:
                raise ValueError(
                    f"generator checkpoint has {key} {ckpt.get(key)!r}; this code reads {want}"
                )
        cfg = C.from_dict(json.loads(ckpt["config"]))
        layout = QueryLayout.from_dict(ckpt["layout"])
        net = EpsilonTheta(layout.n_segments, cfg.generator)
        net.load_state_dict(ckpt["state_dict"])
        return cls(net, layout, Normaliser.from_dict(ckpt["normaliser"]), cfg, device)

    @classmethod
    def load(cls, path: str | Path, device: torch.device | str = "cpu") -> ModelGenerator:
        """Load a checkpoint written by ``save`` (weights_only: no pickled code runs)."""
        from qgmg.models.checkpoint import load_weights_only

        path = Path(path)
        ckpt = load_weights_only(path, "generator checkpoint")
        try:
            return cls.from_checkpoint(ckpt, device)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from e
