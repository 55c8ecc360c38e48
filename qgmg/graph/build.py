"""BuildGraph(s, ω): vertices, features, mesh and contact edges, and flat batches of many graphs.

Layout of one graph: its V object vertices (ordered by segment, as ``Resolution.vertices``), then
one end-effector vertex. A flat batch stacks graphs one after another; ``node_offsets`` says where
each starts. Positions and velocities are carried in per-control-step units (velocity =
displacement per step), so the dynamics integrate as ``v' = v + a, x' = x + v'``.

Node features: position, displacement from rest, H velocities (newest first), one-hot segment,
collapsed flag, one-hot type (free object / pinned object / effector), action. The action sits on
the effector vertex only (zeros on object vertices): it acts on the tree only through contact, so
the contact edges (and the globals) carry it, and object vertices cannot pick up spurious
correlations with it while the capsule is elsewhere.

Global features (per graph): effector position, action and velocity history while the capsule is
within the contact radius of some vertex, zeros otherwise (and so are the effector row's position,
velocities and action then).

Edge features: d = x_sender - x_receiver and |d|, their change from rest (d - d_rest and
|d| - |d_rest|), a contact flag, and d_next, |d_next|. The change from rest carries the same
information as the rest values but at its own scale: strains are ~1e-3 of edge lengths and would
vanish in bfloat16 next to |d|. Contact edges join the effector to each object vertex within
``contact_radius`` of the capsule's axis segment (both directions); their displacement is to the
closest axis point, their from-rest part is zero, and d_next is the displacement from the vertex's
constant-velocity next position to the capsule's axis after this step's action (the push the step
will bring); d_next is zero on mesh edges.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from qgmg.config import GraphConfig, SimConfig
from qgmg.graph.edges import contact_pairs, knn_connected, segment_closest
from qgmg.graph.resolution import Resolution, check_omega
from qgmg.sim.capsule import axis_vector

N_TYPES = 3  # free object, pinned object, effector
# d (3), |d|, d - d_rest (3), |d| - |d_rest|, contact flag, d_next (3), |d_next|
EDGE_FEATURES = 13


def node_feature_size(n_segments: int, history: int) -> int:
    """Width of a vertex feature row for K segments and H velocity frames."""
    return 3 + 3 + 3 * history + n_segments + 1 + N_TYPES + 3


def global_feature_size(history: int) -> int:
    """Width of a graph's global feature row: effector position, action, H velocities."""
    return 3 + 3 + 3 * history


def capsule_axis(sim_cfg: SimConfig) -> np.ndarray:
    """Unit vector of the capsule's axis (the world keeps the capsule's orientation fixed)."""
    raw = getattr(sim_cfg, "capsule_axis", "x")
    if isinstance(raw, str):
        raw = axis_vector(raw)
    axis = np.asarray(raw, dtype=np.float64)
    norm = np.linalg.norm(axis) if axis.shape == (3,) else 0.0
    if norm == 0:
        raise ValueError(f"capsule axis must be a non-zero 3-vector, got {raw!r}")
    return (axis / norm).astype(np.float32)


@dataclass(frozen=True, eq=False)
class Topology:
    """The fixed part of one graph for one ω (numpy, cached per ω)."""

    omega: np.ndarray  # (K,) int8
    particles: np.ndarray  # (V,) int64 particle index of each object vertex
    segment: np.ndarray  # (V,) int64
    collapsed: np.ndarray  # (V,) bool: its segment is collapsed
    pinned: np.ndarray  # (V,) bool
    rest: np.ndarray  # (V, 3) float32 rest positions
    senders: np.ndarray  # (E,) int64 mesh edges among object vertices, both directions
    receivers: np.ndarray  # (E,) int64
    knn_k: int  # the k at which the k-NN graph became connected

    @property
    def n_vertices(self) -> int:
        """Object vertices V (the effector vertex not counted)."""
        return len(self.particles)

    @property
    def n_edges(self) -> int:
        """Directed mesh edges."""
        return len(self.senders)

    @functools.cached_property
    def mesh_rest(self) -> np.ndarray:
        """(E, 4) float32 rest displacement sender - receiver and its length, per mesh edge."""
        d = self.rest[self.senders] - self.rest[self.receivers]
        return np.concatenate([d, np.linalg.norm(d, axis=1, keepdims=True)], 1).astype(np.float32)


@dataclass(eq=False)
class GraphBatch:
    """The static tensors of a flat batch of G graphs (index tensors prepared once)."""

    n_graphs: int
    n_segments: int
    node_offsets: np.ndarray  # (G+1,) first row of each graph; its effector is row offsets[g+1]-1
    particles: torch.Tensor  # (N,) int64 particle index, -1 on effector rows
    node_graph: torch.Tensor  # (N,) int64 graph of each row
    effector: torch.Tensor  # (G,) int64 effector row of each graph
    objects: torch.Tensor  # (No,) int64 object rows
    obj_graph: torch.Tensor  # (No,) int64 their graphs
    free: torch.Tensor  # (N,) bool object vertices that move (not pinned)
    is_object: torch.Tensor  # (N,) bool
    static: torch.Tensor  # (N, K + 1 + N_TYPES) float32 one-hot segment, collapsed, type
    rest: torch.Tensor  # (N, 3) float32 rest positions (zeros on effector rows)
    mesh_senders: torch.Tensor  # (Em,) int64
    mesh_receivers: torch.Tensor  # (Em,) int64
    mesh_rest: torch.Tensor  # (Em, 4) float32 rest displacement and length

    @property
    def n_nodes(self) -> int:
        """Rows of the flat batch (object and effector vertices)."""
        return int(self.node_offsets[-1])

    def to(self, device: torch.device | str) -> GraphBatch:
        """The same batch with every tensor on ``device``."""
        moved = {
            k: (v.to(device) if isinstance(v, torch.Tensor) else v)
            for k, v in self.__dict__.items()
        }
        return GraphBatch(**moved)

    def split(self, values: torch.Tensor | np.ndarray, objects_only: bool = True) -> list:
        """Un-batch per-row values (N, ...) into per-graph pieces (object rows only by default)."""
        out = []
        for g in range(self.n_graphs):
            a, b = int(self.node_offsets[g]), int(self.node_offsets[g + 1])
            out.append(values[a : b - 1] if objects_only else values[a:b])
        return out


def batch_topologies(topos: list[Topology], n_segments: int) -> GraphBatch:
    """One flat batch of graphs of any ω and size (object rows then one effector row each)."""
    if not topos:
        raise ValueError("batch_topologies needs at least one topology")
    # One concatenation per field instead of a per-graph loop of fancy-index writes: a training
    # minibatch is batched afresh every step (32 graphs: 1.19 -> 0.3 ms).
    sizes = np.array([t.n_vertices + 1 for t in topos], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    n = int(offsets[-1])
    node_graph = np.repeat(np.arange(len(topos)), sizes)
    effector = offsets[1:] - 1
    is_object = np.ones(n, dtype=bool)
    is_object[effector] = False
    objects = np.flatnonzero(is_object)  # object rows, graph by graph
    particles = np.full(n, -1, dtype=np.int64)
    particles[objects] = np.concatenate([t.particles for t in topos])
    segment = np.concatenate([t.segment for t in topos])
    pinned = np.concatenate([t.pinned for t in topos])
    static = np.zeros((n, n_segments + 1 + N_TYPES), dtype=np.float32)
    static[objects, segment] = 1.0
    static[objects, n_segments] = np.concatenate([t.collapsed for t in topos])
    static[objects, n_segments + 1 + pinned.astype(np.int64)] = 1.0
    static[effector, n_segments + 3] = 1.0
    rest = np.zeros((n, 3), dtype=np.float32)
    rest[objects] = np.concatenate([t.rest for t in topos])
    free = np.zeros(n, dtype=bool)
    free[objects] = ~pinned
    shift = np.repeat(offsets[:-1], [t.n_edges for t in topos])
    s = np.concatenate([t.senders for t in topos]) + shift
    r = np.concatenate([t.receivers for t in topos]) + shift
    mesh_rest = np.concatenate([t.mesh_rest for t in topos])
    t_ = torch.from_numpy
    return GraphBatch(
        n_graphs=len(topos),
        n_segments=n_segments,
        node_offsets=offsets,
        particles=t_(particles),
        node_graph=t_(node_graph),
        effector=t_(effector),
        objects=t_(objects),
        obj_graph=t_(node_graph[objects]),
        free=t_(free),
        is_object=t_(is_object),
        static=t_(static),
        rest=t_(rest),
        mesh_senders=t_(s),
        mesh_receivers=t_(r),
        mesh_rest=t_(mesh_rest),
    )


@dataclass(eq=False)
class Graph:
    """One step's inputs of a flat batch of graphs: BuildGraph's output."""

    batch: GraphBatch
    pos: torch.Tensor  # (N, 3) current positions (effector rows: capsule centre)
    vel: torch.Tensor  # (N, H, 3) per-step velocity history, newest first
    action: torch.Tensor  # (G, 3) end-effector displacement of this step
    nodes: torch.Tensor  # (N, F) vertex features
    edges: torch.Tensor  # (E, EDGE_FEATURES) edge features (mesh edges first, then contact edges)
    senders: torch.Tensor  # (E,) int64
    receivers: torch.Tensor  # (E,) int64
    globals: torch.Tensor  # (G, global_feature_size(H)) effector features, zero without contact

    @property
    def particles(self) -> torch.Tensor:
        """(N,) particle index of each row (-1 on effector rows)."""
        return self.batch.particles


class GraphBuilder:
    """BuildGraph for one tree: per-ω topologies (cached) and per-step features."""

    def __init__(
        self, tree: Any, resolution: Resolution, graph_cfg: GraphConfig, sim_cfg: SimConfig
    ) -> None:
        self.rest = np.asarray(tree.rest, dtype=np.float32)
        self.segment = np.asarray(tree.segment, dtype=np.int64)
        self.pinned = np.asarray(tree.pinned, dtype=bool)
        self.n_segments = int(tree.n_segments)
        if resolution.n_segments != self.n_segments:
            raise ValueError(
                f"resolution has {resolution.n_segments} segments, the tree K={self.n_segments}"
            )
        self.resolution = resolution
        self.graph_cfg = graph_cfg
        self.sim_cfg = sim_cfg
        self.history = int(sim_cfg.velocity_history)  # the state's frames are the features'
        self.dt = float(sim_cfg.dt)
        self.axis = capsule_axis(sim_cfg)
        self.half_length = float(sim_cfg.capsule_half_length)
        self.contact_radius = float(graph_cfg.contact_radius)
        self.max_action = float(sim_cfg.max_action)
        self._topologies: dict[bytes, Topology] = {}
        self._batches: dict[tuple[bytes, int], GraphBatch] = {}

    @property
    def node_in(self) -> int:
        """Vertex feature width."""
        return node_feature_size(self.n_segments, self.history)

    def topology(self, omega: Any) -> Topology:
        """The cached topology for ω (k-NN grown until connected, on the rest pose)."""
        om = check_omega(omega, self.n_segments)
        key = om.tobytes()
        topo = self._topologies.get(key)
        if topo is None:
            parts = self.resolution.vertices(om)
            s, r, k = knn_connected(self.rest[parts], self.graph_cfg.knn_k)
            # Sorted by receiver: the aggregation's scatter then writes rows in order.
            order = np.lexsort((s, r))
            s, r = s[order], r[order]
            seg = self.segment[parts]
            topo = Topology(
                omega=om,
                particles=parts,
                segment=seg,
                collapsed=om[seg] == 0,
                pinned=self.pinned[parts],
                rest=self.rest[parts],
                senders=s,
                receivers=r,
                knn_k=k,
            )
            self._topologies[key] = topo
        return topo

    def batch(self, omegas: list[Any]) -> GraphBatch:
        """A flat batch of graphs, one per ω in the list."""
        return batch_topologies([self.topology(o) for o in omegas], self.n_segments)

    def repeated(self, omega: Any, n: int) -> GraphBatch:
        """``n`` copies of the graph for ω as one flat batch (cached per (ω, n))."""
        key = (check_omega(omega, self.n_segments).tobytes(), int(n))
        b = self._batches.get(key)
        if b is None:
            b = batch_topologies([self.topology(omega)] * n, self.n_segments)
            self._batches[key] = b
        return b

    def state_rows(self, batch: GraphBatch, state: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """Row positions (N, 3) and per-step velocity histories (N, H, 3) of ``state``'s envs.

        ``state`` holds one env per graph of ``batch`` (or one env shared by all graphs).
        """
        pos = np.asarray(state.pos, dtype=np.float32)
        b = pos.shape[0]
        if b not in (1, batch.n_graphs):
            raise ValueError(f"state has B={b} envs; expected 1 or the batch's {batch.n_graphs}")
        vh = np.asarray(state.vel_hist, dtype=np.float32)
        if vh.shape[2] < self.history:
            raise ValueError(f"state.vel_hist has {vh.shape[2]} frames; need {self.history}")
        env = batch.node_graph.numpy() if b > 1 else np.zeros(batch.n_nodes, dtype=np.int64)
        part = batch.particles.numpy()
        obj = part >= 0
        rows_pos = np.empty((batch.n_nodes, 3), dtype=np.float32)
        rows_vel = np.empty((batch.n_nodes, self.history, 3), dtype=np.float32)
        rows_pos[obj] = pos[env[obj], part[obj]]
        rows_vel[obj] = vh[env[obj], part[obj], : self.history] * self.dt
        eff = ~obj
        ee = np.asarray(state.ee_pos, dtype=np.float32)
        eh = np.asarray(state.ee_hist, dtype=np.float32)
        rows_pos[eff] = ee[env[eff]]
        rows_vel[eff] = eh[env[eff], : self.history] * self.dt
        return torch.from_numpy(rows_pos), torch.from_numpy(rows_vel)

    def features(
        self, batch: GraphBatch, pos: torch.Tensor, vel: torch.Tensor, action: torch.Tensor
    ) -> Graph:
        """Vertex and edge features at (pos, vel) with this step's action; contacts recomputed."""
        return make_graph(batch, pos, vel, action, self.axis, self.half_length, self.contact_radius)

    def build(self, state: Any, omega: Any, action: Any = None) -> Graph:
        """BuildGraph(state, ω): one graph per env of ``state`` (B >= 1), one flat batch."""
        b = len(np.asarray(state.pos))
        batch = self.repeated(omega, b)
        pos, vel = self.state_rows(batch, state)
        act = torch.zeros(b, 3) if action is None else torch.as_tensor(action, dtype=torch.float32)
        if act.shape != (b, 3):
            raise ValueError(f"action must be (B, 3) = ({b}, 3), got {tuple(act.shape)}")
        return self.features(batch, pos, vel, act)


def make_graph(
    batch: GraphBatch,
    pos: torch.Tensor,
    vel: torch.Tensor,
    action: torch.Tensor,
    axis: np.ndarray,
    half_length: float,
    contact_radius: float,
) -> Graph:
    """Features of a flat batch at the given row positions, velocities and per-graph actions."""
    dev, dtype = pos.device, pos.dtype
    ax = torch.as_tensor(axis, device=dev, dtype=dtype)
    ee = pos.index_select(0, batch.effector)
    obj_pos = pos.index_select(0, batch.objects)
    idx, g, close = contact_pairs(obj_pos, batch.obj_graph, ee, ax, half_length, contact_radius)
    obj_rows = batch.objects.index_select(0, idx)
    ee_rows = batch.effector.index_select(0, g)
    ms, mr = batch.mesh_senders, batch.mesh_receivers
    d = pos.index_select(0, ms) - pos.index_select(0, mr)
    length = d.norm(dim=1, keepdim=True)
    strain = torch.cat([d - batch.mesh_rest[:, :3], length - batch.mesh_rest[:, 3:]], 1)
    mesh = torch.cat([d, length, strain, torch.zeros(len(d), 5, device=dev, dtype=dtype)], 1)
    # Contact: displacement to the capsule axis now, and from the vertex's constant-velocity
    # next position to the axis after this step's action -- where the push will be felt.
    x = pos.index_select(0, obj_rows)
    x_next = x + vel.index_select(0, obj_rows)[:, 0]
    ee_next = (ee + action.to(dtype)).index_select(0, g)
    dc = close - x  # effector -> object: x_sender - x_receiver
    dn = segment_closest(x_next, ee_next, ax, half_length) - x_next
    nc = len(idx)
    zeros, ones = (
        torch.zeros(nc, 4, device=dev, dtype=dtype),
        torch.ones(nc, 1, device=dev, dtype=dtype),
    )
    lc, ln = dc.norm(dim=1, keepdim=True), dn.norm(dim=1, keepdim=True)
    contact_in = torch.cat([dc, lc, zeros, ones, dn, ln], 1)
    contact_out = torch.cat([-dc, lc, zeros, ones, -dn, ln], 1)
    edges = torch.cat([mesh, contact_in, contact_out], 0)
    senders = torch.cat([ms, ee_rows, obj_rows])
    receivers = torch.cat([mr, obj_rows, ee_rows])
    n = pos.shape[0]
    # What the capsule does matters only to graphs it touches (within the contact radius): the
    # effector row's state and the globals are zeroed otherwise, so a graph the capsule does not
    # reach is exactly its rest graph once the tree is at rest (see rest_graph). The globals
    # carry the push to vertices many hops away: the physics spreads it across the whole tree
    # within one control step.
    touching = torch.zeros(batch.n_graphs, 1, device=dev, dtype=dtype).index_fill_(0, g, 1.0)
    keep = torch.where(
        batch.is_object.unsqueeze(1), 1.0, touching.index_select(0, batch.node_graph)
    )
    keep = keep.to(dtype)
    obj_mask = batch.is_object.to(dtype).unsqueeze(1)
    node_action = torch.zeros(n, 3, device=dev, dtype=dtype)
    node_action[batch.effector] = action.to(dtype)
    nodes = torch.cat(
        [
            pos * keep,
            (pos - batch.rest) * obj_mask,
            (vel * keep.unsqueeze(2)).reshape(n, -1),
            batch.static,
            node_action * keep,
        ],
        1,
    )
    eff_vel = vel.index_select(0, batch.effector).reshape(batch.n_graphs, -1)
    glob = torch.cat([ee, action.to(dtype), eff_vel], 1) * touching
    return Graph(batch, pos, vel, action, nodes, edges, senders, receivers, glob)


def rest_graph(batch: GraphBatch, history: int) -> Graph:
    """The batch's graphs at the rest pose: zero velocities and action, no contact edges.

    The rest pose is an equilibrium, so the dynamics model subtracts its output here (see
    ``DynamicsModel``); the effector row has no edges then, so its features do not matter.
    """
    pos = batch.rest.clone()
    vel = torch.zeros(batch.n_nodes, history, 3, dtype=pos.dtype, device=pos.device)
    action = torch.zeros(batch.n_graphs, 3, dtype=pos.dtype, device=pos.device)
    # A zero contact radius leaves no contact edges (the axis is then irrelevant).
    return make_graph(batch, pos, vel, action, np.array([1.0, 0.0, 0.0]), 0.0, 0.0)
