"""The GNN dynamics model f̂(z_t, a_t): normalised per-vertex accelerations, integrated.

Units are per control step: velocity = displacement per step, acceleration = change of that per
step. One step is semi-implicit Euler, ``v' = v + a, x' = x + v'``; the effector vertex moves by the
(clipped) action exactly and pinned vertices stay. ``GNNDynamics`` is the planner's Dynamics: one
graph per (state, ω), replicated to S graphs in flat batches, one forward per horizon step; and for
stage 1 the graphs of N omegas, of different sizes, stacked into one flat batch.
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from qgmg import config as C
from qgmg.config import GraphConfig, ModelConfig, SimConfig
from qgmg.graph import (
    EDGE_FEATURES,
    Graph,
    GraphBatch,
    GraphBuilder,
    Resolution,
    batch_topologies,
    check_omega,
    global_feature_size,
    make_graph,
    node_feature_size,
    rest_graph,
)
from qgmg.models.checkpoint import Format, checkpoint_config, read_checkpoint, save_checkpoint
from qgmg.models.dynamics_interface import Rollout, check_actions, check_omega_rollout
from qgmg.models.gnn import EncodeProcessDecode, cpu_flags
from qgmg.models.interaction_data import LAYOUT_VERSION


def _upgrade_v1(blob: dict[str, Any]) -> dict[str, Any]:
    """Version 1 kept K at the top level and meta as JSON; the weights are the same."""
    keep = ("format", "data_schema_version", "config", "state_dict")
    return {
        **{k: blob[k] for k in keep},
        "format_version": DYNAMICS_FORMAT.version,
        "model": {"n_segments": int(blob["n_segments"])},
        "meta": json.loads(blob.get("meta") or "{}"),
    }


DYNAMICS_FORMAT = Format("qgmg.dynamics", 2, LAYOUT_VERSION, upgrade={1: _upgrade_v1})


class Standardiser(nn.Module):
    """Feature-wise standardisation ``(x - mean) / std``, the stats kept as buffers (so they are
    saved in the state dict); the dynamics model has one per input kind and one for its target."""

    def __init__(self, size: int, eps: float) -> None:
        super().__init__()
        self.eps = float(eps)
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("std", torch.ones(size))

    def set(self, mean: np.ndarray | torch.Tensor, std: np.ndarray | torch.Tensor) -> None:
        """Install stats; std is floored at ``eps`` so constant features stay finite."""
        mean = torch.as_tensor(mean, dtype=torch.float32).reshape(self.mean.shape)
        std = torch.as_tensor(std, dtype=torch.float32).reshape(self.std.shape)
        if not (torch.isfinite(mean).all() and torch.isfinite(std).all()):
            raise ValueError("normalisation stats must be finite")
        self.mean.copy_(mean)
        self.std.copy_(std.clamp_min(self.eps))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def inverse(self, y: torch.Tensor) -> torch.Tensor:
        """Back from normalised units."""
        return y * self.std + self.mean


class RunningStats:
    """Float64 running mean/std over rows, for normalisation stats from training data."""

    def __init__(self, size: int) -> None:
        self.n = 0
        self.s = np.zeros(size)
        self.ss = np.zeros(size)

    def add(self, x: torch.Tensor | np.ndarray) -> None:
        """Accumulate rows (n, size)."""
        x = np.asarray(torch.as_tensor(x).detach().cpu(), dtype=np.float64)
        self.n += len(x)
        self.s += x.sum(0)
        self.ss += (x * x).sum(0)

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """(mean, std); ValueError if nothing was added."""
        if self.n == 0:
            raise ValueError("no rows were added to compute normalisation stats from")
        mean = self.s / self.n
        return mean, np.sqrt(np.maximum(self.ss / self.n - mean * mean, 0.0))


class DynamicsModel(nn.Module):
    """The Encode-Process-Decode core with input/target normalisation for graph dynamics."""

    def __init__(
        self, model_cfg: ModelConfig, graph_cfg: GraphConfig, n_segments: int, history: int
    ) -> None:
        """``history``: velocity frames per vertex, the state's (``sim.velocity_history``)."""
        super().__init__()
        self.model_cfg = model_cfg
        self.graph_cfg = graph_cfg
        self.n_segments = int(n_segments)
        self.history = int(history)
        node_in = node_feature_size(self.n_segments, self.history)
        eps = model_cfg.norm_eps
        self.node_norm = Standardiser(node_in, eps)
        self.edge_norm = Standardiser(EDGE_FEATURES, eps)
        self.target_norm = Standardiser(3, eps)
        glob_in = global_feature_size(self.history)
        self.global_norm = Standardiser(glob_in, eps)
        self.net = EncodeProcessDecode.from_config(model_cfg, node_in, EDGE_FEATURES, 3, glob_in)

    def _net(self, nodes, edges, senders, receivers, globals_, node_graph) -> torch.Tensor:
        dtype = self.net.node_enc.first[0].weight.dtype
        out = self.net(
            self.node_norm(nodes).to(dtype),
            self.edge_norm(edges).to(dtype),
            senders,
            receivers,
            self.global_norm(globals_).to(dtype),
            node_graph,
        )
        return out.float()

    def net_output(self, graph: Graph) -> torch.Tensor:
        """The network's raw output (N, 3) in float32; it runs in the dtype of its weights."""
        g = graph
        return self._net(g.nodes, g.edges, g.senders, g.receivers, g.globals, g.batch.node_graph)

    def rest_output(self, batch: GraphBatch) -> torch.Tensor:
        """The network's output (N, 3) on ``batch`` at rest (cache it per batch at inference)."""
        return self.net_output(rest_graph(batch, self.history))

    def forward(self, graph: Graph, rest: torch.Tensor | None = None) -> torch.Tensor:
        """Accelerations (N, 3) in units of the target scale, anchored at equilibrium.

        The prediction is f(z) - f(z_rest): exactly zero at the rest pose (which is an equilibrium
        of the tree), so near-static vertices -- most of them at any time -- are not given a
        spurious acceleration of the size of the network's fitting error. ``rest`` is
        ``rest_output(graph.batch)`` if precomputed (inference); otherwise (training) the graph
        and its rest twin go through the network as one flat batch of twice the graphs.
        """
        if rest is not None:
            return self.net_output(graph) - rest
        return self.forward_twinned(graph, rest_graph(graph.batch, self.history))

    def forward_twinned(
        self, graph: Graph, twins: Graph, twin_rows: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``forward(graph)`` with its rest twins given: one pass over both flat batches.

        ``twins`` is a flat batch of rest graphs and ``twin_rows`` (N,) the row of ``twins``
        that is each row's rest twin (None: ``twins`` is ``graph``'s own, row for row). Graphs
        of the same ω share one rest twin, so training passes the twins of a batch's distinct
        ω only: a batch with few distinct ω then costs little more than its own rows.
        """
        n, ng = graph.nodes.shape[0], graph.batch.n_graphs
        both = self._net(
            torch.cat([graph.nodes, twins.nodes]),
            torch.cat([graph.edges, twins.edges]),
            torch.cat([graph.senders, twins.senders + n]),
            torch.cat([graph.receivers, twins.receivers + n]),
            torch.cat([graph.globals, twins.globals]),
            torch.cat([graph.batch.node_graph, twins.batch.node_graph + ng]),
        )
        rest = both[n:] if twin_rows is None else both[n:].index_select(0, twin_rows)
        return both[:n] - rest

    def inference_copy(self, bf16: bool) -> DynamicsModel:
        """A copy for inference (eval mode), its network in bfloat16 if asked (the standardisers
        stay float32).

        Casting the weights once beats autocast, which re-casts every weight on every call and
        cannot use the fused linear+ReLU kernels (they need matching input and weight dtypes).
        """
        twin = copy.deepcopy(self)
        if bf16:
            twin.net.to(torch.bfloat16)
        return twin.eval()

    def set_stats(
        self, node: RunningStats, edge: RunningStats, glob: RunningStats, target: RunningStats
    ) -> None:
        """Install normalisation stats accumulated from training data."""
        self.node_norm.set(*node.result())
        self.edge_norm.set(*edge.result())
        self.global_norm.set(*glob.result())
        # Targets are scaled, not centred: zero acceleration must stay zero (see forward).
        mean, std = target.result()
        self.target_norm.set(np.zeros(3), np.sqrt(mean * mean + std * std))


def save_dynamics(
    path: str | Path,
    model: DynamicsModel,
    cfg: C.Config,
    meta: dict[str, Any] | None = None,
    resume: dict[str, Any] | None = None,
) -> Path:
    """Write a dynamics checkpoint (``qgmg.models.checkpoint``); ``cfg`` is the full config."""
    if cfg.model != model.model_cfg or cfg.graph != model.graph_cfg:
        raise ValueError("cfg.model / cfg.graph differ from the model's own config sections")
    if cfg.sim.velocity_history != model.history:
        raise ValueError(
            f"cfg.sim.velocity_history={cfg.sim.velocity_history}, the model's history "
            f"{model.history}: they must agree"
        )
    payload = {"n_segments": model.n_segments}
    return save_checkpoint(path, DYNAMICS_FORMAT, cfg, model.state_dict(), payload, meta, resume)


def dynamics_from_checkpoint(blob: dict[str, Any]) -> DynamicsModel:
    """The model (eval mode, CPU) held by a checkpoint dict from ``read_checkpoint``."""
    cfg = checkpoint_config(blob)
    n_segments = int(blob["model"]["n_segments"])
    model = DynamicsModel(cfg.model, cfg.graph, n_segments, cfg.sim.velocity_history)
    model.load_state_dict(blob["state_dict"])
    return model.eval()


def load_dynamics(path: str | Path) -> tuple[DynamicsModel, C.Config, dict[str, Any]]:
    """(model in eval mode, its full config, meta) from a checkpoint written by save_dynamics."""
    blob = read_checkpoint(path, DYNAMICS_FORMAT)
    return dynamics_from_checkpoint(blob), checkpoint_config(blob), blob["meta"]


def integrate(
    batch: GraphBatch, pos: torch.Tensor, vel: torch.Tensor, accel: torch.Tensor, action
) -> tuple[torch.Tensor, torch.Tensor]:
    """Semi-implicit Euler per step; effector rows follow ``action`` (G, 3), pinned rows stay."""
    v = (vel[:, 0] + accel) * batch.free.unsqueeze(1).to(pos.dtype)
    v = v.index_copy(0, batch.effector, action.to(v.dtype))
    return pos + v, torch.cat([v.unsqueeze(1), vel[:, :-1]], 1)


def step(
    model: DynamicsModel,
    batch: GraphBatch,
    pos: torch.Tensor,
    vel: torch.Tensor,
    action: torch.Tensor,
    geometry: tuple[np.ndarray, float, float],
    rest: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One model step of a flat batch: features (contacts rebuilt), forward, integrate.

    ``rest`` is ``model.rest_output(batch)``, computed once per batch and reused every step.
    """
    axis, half_length, radius = geometry
    graph = make_graph(batch, pos, vel, action, axis, half_length, radius)
    accel = model.target_norm.inverse(model(graph, rest))
    return integrate(batch, pos, vel, accel, action)


# Flat batches a GNNDynamics keeps: a few per omega mix of the episodes it is planning now.
_MIXED_CACHE = 64


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` runs bfloat16 matmuls natively: CUDA with bf16 support, or a CPU with
    AMX or AVX512-BF16. Elsewhere bf16 is emulated: on an AVX2 CPU a 4096x128 @ 128x128
    linear+ReLU measured 18x slower than in float32."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    return device.type == "cpu" and bool({"amx_bf16", "avx512_bf16"} & cpu_flags())


def resolve_bf16(bf16: bool | None, model_cfg: ModelConfig, device: str | torch.device) -> bool:
    """The rollout precision: an explicit ``bf16`` as given (the bf16 benchmarks compare both);
    None: ``model.bf16`` where the hardware runs bfloat16 natively, float32 elsewhere."""
    if bf16 is None:
        return bool(model_cfg.bf16 and native_bf16(torch.device(device)))
    return bool(bf16)


class GNNDynamics:
    """The learned dynamics behind the Dynamics interface (``rollout``, ``rollout_omegas``)."""

    def __init__(
        self,
        model: DynamicsModel,
        resolution: Resolution,
        sim_cfg: SimConfig,
        tree: Any,
        device: str | torch.device | None = None,
        bf16: bool | None = None,
        chunk_graphs: int | None = None,
    ) -> None:
        if device is None:
            device = "cuda" if torch.cuda.is_available() else "cpu"
        self.device = torch.device(device)
        self.bf16 = resolve_bf16(bf16, model.model_cfg, self.device)
        # An inference copy, its kernels chosen once: fused oneDNN linear layers on the CPU
        # where they pay (``fastest_linear``).
        self.model = model.inference_copy(self.bf16).to(self.device)
        self.fused = self.model.net.use_fused_kernels(
            self.device.type == "cpu", only_where_faster=True
        )
        if sim_cfg.velocity_history != model.history:
            raise ValueError(
                f"sim.velocity_history={sim_cfg.velocity_history}: the model reads {model.history} "
                "velocity frames per vertex"
            )
        self.builder = GraphBuilder(tree, resolution, model.graph_cfg, sim_cfg)
        self.resolution = resolution
        self.chunk = int(model.model_cfg.chunk_graphs if chunk_graphs is None else chunk_graphs)
        if self.chunk < 1:
            raise ValueError(f"chunk_graphs must be >= 1, got {self.chunk}")
        self.max_action = float(sim_cfg.max_action)
        b = self.builder
        self.geometry = (b.axis, b.half_length, b.contact_radius)
        self._batches: dict[tuple, tuple[GraphBatch, torch.Tensor]] = {}
        self._max_cached = _MIXED_CACHE

    def chunk_for(self, n_vertices: int) -> int:
        """Graphs per forward: ``chunk_graphs`` full-resolution graphs' worth of vertices.

        Chunks keep the large edge tensors in cache; smaller graphs get proportionally more per
        chunk, so small graphs do not pay the per-call overhead a few graphs at a time.
        """
        n_full = self.resolution.n_vertices(np.ones(self.builder.n_segments, np.int8))
        return max(1, int(round(self.chunk * n_full / max(n_vertices, 1))))

    def _mixed(self, key: tuple[tuple[bytes, int], ...]) -> tuple[GraphBatch, torch.Tensor]:
        """The flat batch of ``count`` copies of each (ω bytes, count) run in ``key``, on the
        device, with the model's output at rest (cached: an episode reuses its batches at every
        MPPI iteration and replan)."""
        hit = self._batches.get(key)
        if hit is None:
            k = self.builder.n_segments
            topos = [
                self.builder.topology(np.frombuffer(om, np.int8, k))
                for om, n in key
                for _ in range(n)
            ]
            batch = batch_topologies(topos, k).to(self.device)
            with torch.inference_mode():
                hit = (batch, self.model.rest_output(batch))
            if len(self._batches) >= self._max_cached:
                self._batches.pop(next(iter(self._batches)))  # the oldest
            self._batches[key] = hit
        return hit

    def forget_batches(self) -> None:
        """Drop the cached flat batches (benchmarks time an episode's own batch building)."""
        self._batches.clear()

    def _chunks(self, runs: list[tuple[int, int, int]]) -> list[list[tuple[int, int, int]]]:
        """Split (episode, graphs, vertices per graph) runs into forwards of equal size, each
        about ``chunk_for(V)`` graphs of size V, packing runs of different episodes together.

        A piece of n graphs of size V fills n / chunk_for(V) of a forward; the forwards are as
        few as that allows and evenly filled (32 graphs that fit 31 to a forward go as 16 + 16,
        not 31 + 1: the overhead of a forward is paid once either way, its work is not).
        """
        per = {v: self.chunk_for(v) for _e, _n, v in runs}
        total = sum(n / per[v] for _e, n, v in runs)
        target = total / max(1, math.ceil(total - 1e-9))
        chunks: list[list[tuple[int, int, int]]] = [[]]
        room = target
        for e, n, v in runs:
            j = 0
            while j < n:
                take = min(n - j, max(1, int(math.floor(room * per[v] + 1e-9))))
                chunks[-1].append((e, j, take))
                room -= take / per[v]
                j += take
                if room <= 1e-9:
                    chunks.append([])
                    room = target
        return [c for c in chunks if c]

    def rollout(self, state: Any, omega: Any, actions: torch.Tensor) -> Rollout:
        """Predicted vertex positions (S, H, V, 3) of S action sequences from a B=1 state.

        Actions are clipped per axis to ``sim.max_action`` as the world clips them. The graph of
        (state, ω) is built once and replicated; per horizon step there is one forward per chunk.
        """
        return self.rollouts([state], [omega], [actions])[0]

    def rollouts(
        self, states: Sequence[Any], omegas: Sequence[Any], actions: Sequence[torch.Tensor]
    ) -> list[Rollout]:
        """``rollout`` for many (B=1 state, ω, (S_e, H, 3) actions) at once: the graphs of every
        episode, of mixed sizes, go through shared forwards (one per chunk and horizon step).

        Message passing, the global latent and the readout stay within each graph, so what one
        episode's rollout predicts does not depend on the others in the call.
        """
        n_eps = len(states)
        if not n_eps or len(omegas) != n_eps or len(actions) != n_eps:
            raise ValueError(
                f"GNNDynamics.rollouts: need as many omegas and action tensors as states (>= 1), "
                f"got {n_eps} states, {len(omegas)} omegas, {len(actions)} action tensors"
            )
        k = self.builder.n_segments
        oms = [check_omega(o, k) for o in omegas]
        for st, a in zip(states, actions, strict=True):
            check_actions(a)
            if len(st) != 1:
                raise ValueError(f"GNNDynamics.rollouts: expected B=1 states, got B={len(st)}")
        h = actions[0].shape[1]
        if any(a.shape[1] != h for a in actions):
            raise ValueError("GNNDynamics.rollouts: every action tensor needs the same horizon")
        topos = [self.builder.topology(o) for o in oms]
        acts = [
            a.to(self.device, torch.float32).clamp(-self.max_action, self.max_action)
            for a in actions
        ]
        rows = []
        for st, om in zip(states, oms, strict=True):
            pos1, vel1 = self.builder.state_rows(self.builder.repeated(om, 1), st)
            rows.append((pos1.to(self.device), vel1.to(self.device)))
        outs = [
            torch.empty(a.shape[0], h, t.n_vertices, 3, dtype=torch.float32, device=self.device)
            for a, t in zip(acts, topos, strict=True)
        ]
        runs = [(e, len(a), t.n_vertices) for e, (a, t) in enumerate(zip(acts, topos, strict=True))]
        with torch.inference_mode():
            for chunk in self._chunks(runs):
                batch, rest = self._mixed(tuple((oms[e].tobytes(), n) for e, _j, n in chunk))
                pos = torch.cat([rows[e][0].repeat(n, 1) for e, _j, n in chunk])
                vel = torch.cat([rows[e][1].repeat(n, 1, 1) for e, _j, n in chunk])
                sizes = [n * topos[e].n_vertices for e, _j, n in chunk]
                for t in range(h):
                    act = torch.cat([acts[e][j : j + n, t] for e, j, n in chunk])
                    pos, vel = step(self.model, batch, pos, vel, act, self.geometry, rest)
                    obj = pos.index_select(0, batch.objects)
                    for (e, j, n), piece in zip(chunk, obj.split(sizes), strict=True):
                        outs[e][j : j + n, t] = piece.view(n, topos[e].n_vertices, 3)
        return [
            Rollout(positions=o.cpu(), particles=t.particles.copy())
            for o, t in zip(outs, topos, strict=True)
        ]

    def rollout_omegas(
        self, state: Any, omegas: np.ndarray, actions: torch.Tensor, batch_graphs: int = 0
    ) -> list[torch.Tensor]:
        """Final predicted vertices (V_n, 3) of one action sequence (H, 3) at N resolutions.

        ``rollout`` replicates one omega over S action sequences; stage 1 needs the opposite (one
        sequence, many omegas), so the graphs of all omegas, of different sizes, are stacked into
        flat batches of ``batch_graphs`` graphs (0: all in one): one forward per horizon step.
        """
        om = check_omega_rollout(
            state, omegas, actions, self.builder.n_segments, batch_graphs, "GNNDynamics"
        )
        acts = actions.to(self.device, torch.float32).clamp(-self.max_action, self.max_action)
        size = batch_graphs or max(len(om), 1)
        finals: list[torch.Tensor] = []
        with torch.inference_mode():
            for c0 in range(0, len(om), size):
                chunk = om[c0 : c0 + size]
                batch = self.builder.batch(list(chunk)).to(self.device)
                pos, vel = self.builder.state_rows(batch, state)
                pos, vel = pos.to(self.device), vel.to(self.device)
                for t in range(acts.shape[0]):
                    a = acts[t].expand(len(chunk), 3)
                    pos, vel = step(self.model, batch, pos, vel, a, self.geometry)
                finals.extend(p.float().cpu() for p in batch.split(pos))
        return finals
