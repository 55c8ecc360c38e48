"""The GNN dynamics model f̂(z_t, a_t): normalised per-vertex accelerations, integrated.

Units are per control step: velocity = displacement per step, acceleration = change of that per
step. One step is semi-implicit Euler, ``v' = v + a, x' = x + v'``; the effector vertex moves by the
(clipped) action exactly and pinned vertices stay. Here: the network with its normalisers
(``qgmg.models.normalise``), one step and its integration, and the checkpoint I/O; the planner's
Dynamics built on it is ``qgmg.models.gnn_dynamics.GNNDynamics``.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from qgmg import config
from qgmg.config import GraphConfig, ModelConfig
from qgmg.graph import (
    EDGE_FEATURES,
    Graph,
    GraphBatch,
    global_feature_size,
    make_graph,
    node_feature_size,
    rest_graph,
)
from qgmg.models.checkpoint import Format, checkpoint_config, read_checkpoint, save_checkpoint
from qgmg.models.gnn import EncodeProcessDecode
from qgmg.models.interaction_data import LAYOUT_VERSION
from qgmg.models.normalise import STATS_KINDS, Standardiser, check_stats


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

    def stats_sizes(self) -> dict[str, int]:
        """Features per normaliser kind (``qgmg.models.normalise.STATS_KINDS``)."""
        norms = (self.node_norm, self.edge_norm, self.global_norm, self.target_norm)
        return {kind: n.mean.numel() for kind, n in zip(STATS_KINDS, norms, strict=True)}

    def set_stats(self, stats: Mapping[str, Any]) -> None:
        """Install normalisation stats (``normaliser_stats``'s dict, or the same read back from
        JSON); ValueError naming what is missing or mis-sized."""
        got = check_stats(stats, self.stats_sizes())
        self.node_norm.set(*got["node"])
        self.edge_norm.set(*got["edge"])
        self.global_norm.set(*got["global"])
        self.target_norm.set(*got["target"])


def save_dynamics(
    path: str | Path,
    model: DynamicsModel,
    cfg: config.Config,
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


def load_dynamics(path: str | Path) -> tuple[DynamicsModel, config.Config, dict[str, Any]]:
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
