"""The query-guided model generator M_θ(s_1, s_G): ε_θ and the sampler, with checkpoint I/O.

ε_θ(ω, s_1, s_G, t) (paper, Algorithm "Procedure for ε_θ") runs the shared Encode-Process-Decode
core on the query graph z_{1-G} (``qgmg.models.query_graph``) with the noisy ω of each tree
vertex's segment added to its features and a sinusoidal embedding of the diffusion step as the
global input. The per-vertex outputs are pooled over each segment's tree vertices (both copies)
to give the K noise predictions (``segment_pool``): the paper's mean, or (``generator.readout``)
a max or an attention pooling, which do not dilute the few vertices beside the effector among a
segment's hundreds. Sampling runs the DDPM reverse chain
(``qgmg.models.diffusion``) for many samples of many queries in one flat batch.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from qgmg import config
from qgmg.models.checkpoint import Format, checkpoint_config, read_checkpoint, save_checkpoint
from qgmg.models.diffusion import (
    Schedule,
    check_target,
    output_x0,
    posterior_from_x0,
    respace,
    schedule_from_config,
    timestep_embedding,
    to_binary,
)
from qgmg.models.gnn import EncodeProcessDecode
from qgmg.models.query_graph import (
    EDGE_IN,
    SEGMENT_FEATURES,
    BatchBuilder,
    FlatBatch,
    QueryLayout,
    QueryScales,
    node_width,
)

DATA_SCHEMA_VERSION = 1  # of the (s_1, s_G, ω*) examples the generator was trained on


def _upgrade_v3(blob: dict[str, Any]) -> dict[str, Any]:
    """Version 3 kept the layout and the input scales (then "normaliser") at the top level."""
    keep = ("format", "data_schema_version", "config", "state_dict")
    best = blob.get("trainer", {})
    return {
        **{k: blob[k] for k in keep},
        "format_version": 4,
        "model": {"layout": blob["layout"], "scales": blob["normaliser"]},
        "meta": {"epoch": best.get("epoch"), "score": best.get("val")} if best else {},
    }


def _upgrade_v5(blob: dict[str, Any]) -> dict[str, Any]:
    """Versions 4 and 5 had no ``generator.target`` (their networks predict the noise) or
    ``generator.segment_token`` (their vertices carry no segment facts), and 4
    had no ``generator.readout`` or ``generator.select`` either: its models average over each
    segment and were kept by loss. The keys are written out because a missing key would take
    the preset's current value, which may differ."""
    cfg = json.loads(blob["config"])
    gen = cfg.setdefault("generator", {})
    gen.setdefault("readout", "mean")
    gen.setdefault("select", "loss")
    gen.setdefault("target", "eps")
    gen.setdefault("segment_token", False)
    return {**blob, "format_version": GENERATOR_FORMAT.version, "config": json.dumps(cfg)}


# Versions: 2 added the end-effector vertices, 3 the per-vertex effector offset and proximity,
# 4 the checkpoint layout shared with the dynamics model (``qgmg.models.checkpoint``), 5 the
# readout (``generator.readout``) and model selection (``generator.select``) keys, 6 the
# network's target (``generator.target``) and the segment token (``generator.segment_token``).
GENERATOR_FORMAT = Format(
    "qgmg.generator",
    6,
    DATA_SCHEMA_VERSION,
    upgrade={3: lambda b: _upgrade_v5(_upgrade_v3(b)), 4: _upgrade_v5, 5: _upgrade_v5},
)
READOUTS = ("mean", "max", "attention")


def majority(omegas: np.ndarray, keep: np.ndarray | None = None) -> np.ndarray:
    """One ω (K,) int8 from n samples (n, K): each segment at full resolution where at least half
    of the samples have it, and wherever ``keep`` (K,) is set."""
    omegas = np.asarray(omegas)
    if omegas.ndim != 2 or omegas.shape[0] < 1:
        raise ValueError(f"majority takes samples (n >= 1, K), got shape {omegas.shape}")
    omega = (2 * omegas.astype(np.int64).sum(0) >= omegas.shape[0]).astype(np.int8)
    if keep is not None:
        omega |= np.asarray(keep, np.int8).reshape(omega.shape)
    return omega


def segment_pool(out: torch.Tensor, batch: FlatBatch, readout: str, k: int) -> torch.Tensor:
    """(G, K) per-segment values from per-vertex outputs ``out`` (N, 1), or (N, 2) for
    "attention" (value, logit): the mean, the max or the softmax-weighted mean of the value
    over each (graph, segment)'s tree vertices. The effector vertices have no segment."""
    g, slot = batch.n_graphs, batch.node_slot
    n_slots = g * k + 1  # slot G * K gathers the effectors and is dropped
    value = out[:, 0]
    if readout == "mean":
        sums = value.new_zeros(n_slots).index_add(0, slot, value)[:-1]
        return (sums / batch.slot_count).reshape(g, k)
    if readout == "max":
        top = value.new_zeros(n_slots).scatter_reduce(0, slot, value, "amax", include_self=False)
        return top[:-1].reshape(g, k)
    if readout == "attention":
        logit = out[:, 1]
        # Subtract each slot's max logit before exp: the softmax is the same, and cannot overflow.
        m = logit.new_zeros(n_slots).scatter_reduce(
            0, slot, logit.detach(), "amax", include_self=False
        )
        w = torch.exp(logit - m.index_select(0, slot))
        den = w.new_zeros(n_slots).index_add(0, slot, w)[:-1]
        num = w.new_zeros(n_slots).index_add(0, slot, w * value)[:-1]
        return (num / den).reshape(g, k)
    raise ValueError(f"generator.readout must be one of {READOUTS}, got {readout!r}")


def readout_width(readout: str) -> int:
    """Per-vertex outputs ``segment_pool`` reads for ``readout``: a value, and a logit too."""
    if readout not in READOUTS:
        raise ValueError(f"generator.readout must be one of {READOUTS}, got {readout!r}")
    return 2 if readout == "attention" else 1


class EpsilonTheta(nn.Module):
    """ε_θ(x_t, s_1, s_G, t) on a FlatBatch: shared core, outputs per vertex, pooled per segment
    (the noise, or with ``generator.target = "x0"`` a logit of ω)."""

    def __init__(self, n_segments: int, cfg: config.GeneratorConfig) -> None:
        super().__init__()
        if cfg.time_embed % 2:
            raise ValueError(f"generator.time_embed must be even, got {cfg.time_embed}")
        self.n_segments = int(n_segments)
        self.time_embed = int(cfg.time_embed)
        self.readout = str(cfg.readout)
        self.target = check_target(str(cfg.target))
        self.core = EncodeProcessDecode(
            node_in=node_width(self.n_segments, cfg.segment_token),
            edge_in=EDGE_IN,
            out_dim=readout_width(self.readout),
            latent=cfg.latent,
            mp_steps=cfg.mp_steps,
            mlp_layers=cfg.mlp_layers,
            global_in=cfg.time_embed,
        )
        # With the segment token, each segment's token at s_1 and s_G also enters its output
        # linearly, beside the pooled vertices: "keep the segment the capsule meets" is then
        # one weight to learn, and the core learns what else matters.
        self.token_head = nn.Linear(2 * SEGMENT_FEATURES, 1) if cfg.segment_token else None

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, batch: FlatBatch) -> torch.Tensor:
        """Noise prediction, or x_0 logit, (G, K) for noisy ω x_t (G, K) at steps t (G,)."""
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
        pooled = segment_pool(out, batch, self.readout, k)
        if self.token_head is None:
            return pooled
        if batch.segment_token is None:
            raise ValueError("this ε_θ reads the segment token: build its batches with one")
        return pooled + self.token_head(batch.segment_token).squeeze(-1)


class ModelGenerator:
    """M_θ(s_1, s_G): ω samples from the trained diffusion model, plus its checkpoint I/O."""

    def __init__(
        self,
        net: EpsilonTheta,
        layout: QueryLayout,
        scales: QueryScales,
        cfg: config.Config,
        device: torch.device | str = "cpu",
        inference: bool = False,
    ) -> None:
        if net.n_segments != layout.n_segments:
            raise ValueError(f"net has K={net.n_segments}, the layout K={layout.n_segments}")
        if bool(cfg.generator.segment_token) != layout.segment_token:
            raise ValueError(
                f"generator.segment_token={cfg.generator.segment_token} but the layout was built "
                f"with segment_token={layout.segment_token}"
            )
        self.cfg = cfg
        self.layout = layout
        self.scales = scales
        self.inference = bool(inference)  # sampling only: no training of these weights
        self.net = net
        self.to(device)

    @classmethod
    def create(
        cls,
        layout: QueryLayout,
        scales: QueryScales,
        cfg: config.Config,
        device: torch.device | str = "cpu",
        seed: int = 0,
        inference: bool = False,
    ) -> ModelGenerator:
        """A fresh (untrained) generator; its initial weights are seeded by ``seed``."""
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            net = EpsilonTheta(layout.n_segments, cfg.generator)
        return cls(net, layout, scales, cfg, device, inference)

    @property
    def n_segments(self) -> int:
        """K, the length of the sampled ω."""
        return self.layout.n_segments

    def chain(self, steps: int | None = None) -> tuple[Schedule, list[int]]:
        """The reverse chain of ``steps`` respaced steps (None: ``generator.sample_steps`` of
        this model's config; 0: all T): its schedule and the trained step of each (cached)."""
        steps = self.cfg.generator.sample_steps if steps is None else int(steps)
        if steps not in self._chains:
            sched, trained = respace(self.schedule, steps)
            self._chains[steps] = (sched.to(self.device), trained.tolist())
        return self._chains[steps]

    @torch.inference_mode()
    def denoise(
        self, positions: np.ndarray, n: int, gen: torch.Generator, steps: int | None = None
    ) -> torch.Tensor:
        """The reverse chain (``chain(steps)``) for n samples of each query (Q, 2V + 2, 3) at
        once: x_0 (Q, n, K)."""
        if int(n) != n or n < 1:
            raise ValueError(f"the number of samples n must be an integer >= 1, got {n!r}")
        self.net.eval()
        sched, trained = self.chain(steps)
        q, k = positions.shape[0], self.n_segments
        batch = self.batches.build(positions, repeats=int(n))  # built once for all steps
        rows = q * int(n)
        # Noise is drawn on the CPU so a seed gives the same samples on any device.
        x = torch.randn(rows, k, generator=gen).to(self.device)
        target = self.cfg.generator.target
        for i in range(len(trained), 0, -1):
            t = torch.full((rows,), trained[i - 1], dtype=torch.int64, device=self.device)
            out = self.net(x, t, batch)
            noise = torch.randn(rows, k, generator=gen).to(self.device)
            step = torch.full((rows,), i, dtype=torch.int64, device=self.device)
            x0 = output_x0(sched, x, step, out, target).clamp(-1.0, 1.0)
            x = posterior_from_x0(sched, x, step, x0, noise)
        return x.reshape(q, int(n), k)

    def sample_positions(
        self, positions: np.ndarray, n: int, seed: int | None = None, steps: int | None = None
    ) -> np.ndarray:
        """n thresholded ω samples (Q, n, K) int8 for each of Q queries, one flat batch.

        ``positions`` are query node positions (Q, 2V + 2, 3) from ``layout.query_positions``;
        ``steps`` as ``chain``.
        """
        gen = torch.Generator()
        if seed is None:
            gen.seed()
        else:
            gen.manual_seed(int(seed))
        return to_binary(self.denoise(positions, n, gen, steps))

    def sample(
        self,
        s1: Any,
        sg: Any,
        n: int,
        *,
        ee1: Any = None,
        eeg: Any = None,
        seed: int | None = None,
        steps: int | None = None,
    ) -> tuple[np.ndarray, float]:
        """n ω samples (n, K) int8 for one query and the seconds it took, graph building
        included (it is part of planning time). s1, sG: B=1 States, or (P, 3) clouds with the
        effector positions ee1, eeg (3,)."""
        start = time.perf_counter()
        positions = self.layout.query_positions(s1, sg, ee1, eeg)
        if positions.shape[0] != 1:
            raise ValueError(
                f"sample takes one query, got {positions.shape[0]} (use sample_positions)"
            )
        omegas = self.sample_positions(positions, n, seed, steps)
        return omegas[0], time.perf_counter() - start

    def plan_omega(
        self,
        s1: Any,
        sg: Any,
        votes: int = 1,
        keep: Any = None,
        *,
        ee1: Any = None,
        eeg: Any = None,
        seed: int | None = None,
        steps: int | None = None,
    ) -> np.ndarray:
        """The ω (K,) int8 a planner uses for one query (arguments as ``sample``): the
        per-segment majority of ``votes`` samples, with the segments set in ``keep`` (K,) at full
        resolution."""
        omegas, _s = self.sample(s1, sg, votes, ee1=ee1, eeg=eeg, seed=seed, steps=steps)
        return majority(omegas, keep)

    def to(self, device: torch.device | str) -> ModelGenerator:
        """Move the network and the batch index tensors to ``device`` (returns self); an
        inference generator on the CPU runs the fused linear kernels where they pay."""
        self.device = torch.device(device)
        self.net.to(self.device)
        self.net.core.use_fused_kernels(
            self.inference and self.device.type == "cpu", only_where_faster=True
        )
        self.schedule = schedule_from_config(self.cfg.generator).to(self.device)
        self._chains: dict[int, tuple[Schedule, list[int]]] = {}
        self.batches = BatchBuilder(self.layout, self.scales, self.device)
        return self

    # ---- checkpoints -----------------------------------------------------------------------

    def save(
        self,
        path: str | Path,
        meta: dict[str, Any] | None = None,
        resume: dict[str, Any] | None = None,
    ) -> Path:
        """Write the checkpoint (``qgmg.models.checkpoint``): weights, config, layout, scales."""
        payload = {"layout": self.layout.to_dict(), "scales": self.scales.to_dict()}
        return save_checkpoint(
            path, GENERATOR_FORMAT, self.cfg, self.net.state_dict(), payload, meta, resume
        )

    @classmethod
    def from_checkpoint(
        cls, blob: dict[str, Any], device: torch.device | str = "cpu", inference: bool = False
    ) -> ModelGenerator:
        """Rebuild a generator from a checkpoint dict read by ``read_checkpoint``."""
        cfg = checkpoint_config(blob)
        layout = QueryLayout.from_dict(blob["model"]["layout"])
        net = EpsilonTheta(layout.n_segments, cfg.generator)
        net.load_state_dict(blob["state_dict"])
        scales = QueryScales.from_dict(blob["model"]["scales"])
        return cls(net, layout, scales, cfg, device, inference)

    @classmethod
    def load(cls, path: str | Path, device: torch.device | str = "cpu") -> ModelGenerator:
        """Load a checkpoint written by ``save`` for sampling (weights_only: no pickled code
        runs)."""
        return cls.from_checkpoint(read_checkpoint(path, GENERATOR_FORMAT), device, inference=True)
