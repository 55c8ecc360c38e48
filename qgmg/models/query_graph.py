"""The query graph z_{1-G} the model generator reads: its layout, input scales and flat batches.

z_{1-G} = (BuildGraph(s_1, 1), BuildGraph(s_G, 1)): the full-resolution vertices of s_1 and of s_G
with the k-NN edges within each, one end-effector vertex per state (s_t holds the end-effector, and
where it starts decides which segments it pushes) joined to its nearest tree vertices, and
correspondence edges between every z_1 vertex and its z_G twin (both directions, displacement and
direction as attributes). Each tree vertex gets its position, its segment, and where its state's
end-effector is from it (offset and a proximity in (0, 1]), so the segment under the effector is a
per-vertex fact rather than something message passing must carry from the few vertices joined to
it. With ``generator.segment_token`` each tree vertex also carries two facts of its whole segment:
how near the segment comes to the effector, and how much farther that is than the nearest
segment (1 on the segment the effector meets first), so which segment is under the effector needs
no comparison across segments. The noisy ω of each vertex's segment is added by ε_θ
(``qgmg.models.generator``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from qgmg import config
from qgmg.graph.resolution import Resolution

# Edge types of z_{1-G}: within s_1 or s_G (k-NN), correspondence z_1 -> z_G and z_G -> z_1
# (tree twins and the two effector vertices), and effector <-> its nearest tree vertices.
EDGE_WITHIN, EDGE_FORWARD, EDGE_BACKWARD, EDGE_EFFECTOR = 0, 1, 2, 3
N_EDGE_TYPES = 4
# Edge features, as BuildGraph's: d = x_sender - x_receiver (3) scaled per edge type, |d| (1),
# the unit direction d/|d| (3), one-hot type (N_EDGE_TYPES).
EDGE_IN = 3 + 1 + 3 + N_EDGE_TYPES
# Node features from the effector of the vertex's own state: offset (3) and proximity (1).
EFFECTOR_FEATURES = 4
# With ``QueryLayout.segment_token``: the segment's proximity to that effector and its nearness
# relative to the nearest segment (``BatchBuilder._segment_features``).
SEGMENT_FEATURES = 2


def node_width(n_segments: int, segment_token: bool) -> int:
    """Per-node inputs of ε_θ: position (3), ω of its segment (1), goal flag (1), segment one-hot
    (K), effector flag (1), offset to the effector and proximity, and the segment token."""
    return 3 + 1 + 1 + n_segments + 1 + EFFECTOR_FEATURES + SEGMENT_FEATURES * bool(segment_token)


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
    segment_token: bool = False  # per-vertex facts of its segment (generator.segment_token)
    # The capsule the token measures from: its fixed axis (unit, world frame) and half length;
    # the effector vertex is its centre.
    capsule_axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    capsule_half_length: float = 0.0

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
        cls, tree: Any, cfg: config.Config, resolution: Resolution | None = None
    ) -> QueryLayout:
        """BuildGraph's full-resolution topology of ``tree`` (ω = 1^K) as a query layout."""
        from qgmg.graph.build import GraphBuilder
        from qgmg.graph.resolution import make_resolution
        from qgmg.sim.capsule import axis_vector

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
            segment_token=bool(cfg.generator.segment_token),
            capsule_axis=tuple(float(a) for a in axis_vector(cfg.sim.capsule_axis)),
            capsule_half_length=float(cfg.sim.capsule_half_length),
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
            "segment_token": self.segment_token,
            "capsule_axis": list(self.capsule_axis),
            "capsule_half_length": self.capsule_half_length,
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
            # absent before format 6 (no token, so no capsule to measure from)
            segment_token=bool(d.get("segment_token", False)),
            capsule_axis=tuple(float(a) for a in d.get("capsule_axis", (1.0, 0.0, 0.0))),
            capsule_half_length=float(d.get("capsule_half_length", 0.0)),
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
class QueryScales:
    """The length scales of z_{1-G}'s inputs, fitted on the training queries: where positions are
    centred and how they are scaled, and one scale per edge type."""

    pos_centre: tuple[float, float, float]
    pos_scale: float  # RMS distance of tree vertices from the centre
    within_scale: float  # RMS length of the k-NN edges
    corr_scale: float  # RMS displacement between twins (what moved between s_1 and s_G)
    effector_scale: float  # RMS length of the effector <-> nearest tree vertex edges

    @classmethod
    def fit(cls, layout: QueryLayout, positions: np.ndarray) -> QueryScales:
        """Statistics of query node positions (N, 2V + 2, 3) (the training split)."""
        if positions.ndim != 3 or positions.shape[0] == 0 or positions.shape[1] != layout.n_nodes:
            raise ValueError(
                f"cannot fit query scales on positions of shape {positions.shape}; expected "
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
    def from_dict(cls, d: dict[str, Any]) -> QueryScales:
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

    # (N, 3 + 1 + K + 1 + 4 [+ 2]): position, goal flag, segment, effector flag, effector offset
    # and proximity [and the segment token] (zero on the effector vertices themselves)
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
    # (G, K, 4) each segment's token at s_1 and at s_G (``BatchBuilder.segment_values``), or
    # None without ``QueryLayout.segment_token``
    segment_token: torch.Tensor | None = None


class BatchBuilder:
    """Flat batches of z_{1-G} for one layout and its input scales (index tensors prepared once)."""

    def __init__(
        self, layout: QueryLayout, scales: QueryScales, device: torch.device | str = "cpu"
    ) -> None:
        self.layout = layout
        self.scales = scales
        self.device = torch.device(device)
        dev = self.device
        s, r, types = layout.edges()
        n_dyn = 4 * layout.effector_k  # effector edges per query, both states, both ways
        types = np.concatenate([types, np.full(n_dyn, EDGE_EFFECTOR)])
        self.static_senders = torch.from_numpy(s).to(dev)
        self.static_receivers = torch.from_numpy(r).to(dev)
        self.edge_type = torch.from_numpy(types).to(dev)
        sc = scales
        per_type = [sc.within_scale, sc.corr_scale, sc.corr_scale, sc.effector_scale]
        self.edge_scale = torch.tensor(per_type, device=dev)[self.edge_type].unsqueeze(-1)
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
        self.centre = torch.tensor(scales.pos_centre, dtype=torch.float32, device=dev)
        self.seg_count = torch.bincount(seg, minlength=k).to(torch.float32)
        self.tree_segment = torch.from_numpy(layout.segment).to(dev)  # (V,)
        self.capsule_axis = torch.tensor(layout.capsule_axis, dtype=torch.float32, device=dev)

    def _effector_features(self, offsets: torch.Tensor) -> torch.Tensor:
        """(Q, 2V + 2, 4): each tree vertex's offset to its state's effector (in pos_scale units)
        and proximity s / (s + |offset|) with s the effector edge scale; 0 on the effectors."""
        scale = self.scales.effector_scale
        near = scale / (scale + offsets.norm(dim=-1, keepdim=True))
        tree = torch.cat([offsets / self.scales.pos_scale, near], dim=-1)
        return torch.cat([tree, tree.new_zeros(tree.shape[0], 2, EFFECTOR_FEATURES)], dim=1)

    def capsule_distance(self, offsets: torch.Tensor) -> torch.Tensor:
        """(Q, 2, V): each tree vertex's distance to the axis segment of its state's capsule
        (centred on the effector vertex), as ``qgmg.sim.capsule.capsule_distance``."""
        q, v = offsets.shape[0], self.layout.n_vertices
        d = -offsets  # from the capsule's centre to the vertex
        u = self.capsule_axis
        h = self.layout.capsule_half_length
        along = (d @ u).clamp(-h, h).unsqueeze(-1)
        return (d - along * u).norm(dim=-1).view(q, 2, v)

    def segment_values(self, offsets: torch.Tensor) -> torch.Tensor:
        """(Q, 2, K, 2): per state (s_1, s_G) and segment, the segment's proximity
        s / (s + d_k) to that state's capsule, d_k the least capsule distance of its vertices,
        and s / (s + d_k - min_j d_j), 1 on the segment the capsule meets first."""
        q, v, k = offsets.shape[0], self.layout.n_vertices, self.layout.n_segments
        dist = self.capsule_distance(offsets)
        index = self.tree_segment.expand(q, 2, v)
        d_seg = dist.new_full((q, 2, k), float("inf")).scatter_reduce(
            2, index, dist, "amin", include_self=True
        )
        scale = self.scales.effector_scale
        gap = d_seg - d_seg.min(dim=2, keepdim=True).values
        return torch.stack([scale / (scale + d_seg), scale / (scale + gap)], dim=-1)

    def _segment_features(self, per_seg: torch.Tensor) -> torch.Tensor:
        """(Q, 2V + 2, 2): ``segment_values`` at each tree vertex's segment; 0 on the
        effectors."""
        q, v = per_seg.shape[0], self.layout.n_vertices
        index = self.tree_segment.expand(q, 2, v).unsqueeze(-1)
        tree = per_seg.gather(2, index.expand(q, 2, v, SEGMENT_FEATURES))
        tree = tree.reshape(q, 2 * v, SEGMENT_FEATURES)
        return torch.cat([tree, tree.new_zeros(q, 2, SEGMENT_FEATURES)], dim=1)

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
        parts = [
            (pos - self.centre) / self.scales.pos_scale,
            self.node_static.expand(q, -1, -1),
            self._effector_features(offsets),
        ]
        token = None
        if self.layout.segment_token:
            per_seg = self.segment_values(offsets)
            parts.append(self._segment_features(per_seg))
            # (Q, K, 4): each segment's values at s_1 then at s_G, for ε_θ's readout
            token = per_seg.permute(0, 2, 1, 3).reshape(q, k, 2 * SEGMENT_FEATURES)
        nodes = torch.cat(parts, dim=-1)
        if repeats > 1:
            edges = edges.repeat_interleave(repeats, 0)
            nodes = nodes.repeat_interleave(repeats, 0)
            senders = senders.repeat_interleave(repeats, 0)
            receivers = receivers.repeat_interleave(repeats, 0)
            token = None if token is None else token.repeat_interleave(repeats, 0)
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
            segment_token=token,
        )
