"""``GNNDynamics``: the learned dynamics model behind the one Dynamics interface.

The planner's rollouts: one graph per (state, ω), replicated to S graphs in flat batches, one
forward per horizon step (the graphs of many episodes share forwards); and for stage 1 the graphs
of N omegas, of different sizes, stacked into one flat batch. The network, its step and its
checkpoints are ``qgmg.models.dynamics``; the precision and kernels it runs in are chosen once,
here, by ``qgmg.models.precision``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from qgmg.config import SimConfig
from qgmg.graph import GraphBatch, GraphBuilder, Resolution, batch_topologies, check_omega
from qgmg.models.dynamics import DynamicsModel, step
from qgmg.models.dynamics_interface import Rollout, check_actions, check_omega_rollout
from qgmg.models.precision import resolve_bf16

# Flat batches a GNNDynamics keeps: a few per omega mix of the episodes it is planning now.
_MIXED_CACHE = 64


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
