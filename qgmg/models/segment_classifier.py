"""A per-segment classifier of ω* on the generator's features: a baseline, not the paper's model.

The network is ε_θ's (``qgmg.models.generator.EpsilonTheta``: the same query graph, core and
``generator.readout``) with the noisy ω and the diffusion step held at zero, so its K outputs
are logits of P(ω*_k = 1 | s_1, s_G). It trains with binary cross-entropy on the generator's
own training split; the threshold that turns probabilities into ω is the one that agrees best
with the validation split's ω*. Set beside the diffusion model on the same data, it tells
whether the diffusion itself, or the features and readout, limit the fit.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from qgmg import config
from qgmg.models.generator import EpsilonTheta
from qgmg.models.generator_split import train_split
from qgmg.models.query_graph import BatchBuilder, QueryLayout, QueryScales
from qgmg.models.training import adam

# Thresholds on P(ω_k = 1) tried on the validation split (probabilities; chosen).
THRESHOLDS = tuple(float(x) for x in np.round(np.arange(0.1, 0.91, 0.05), 2))


@dataclass
class SegmentClassifier:
    """A trained classifier: its network, batches, the split it used and its threshold."""

    net: EpsilonTheta
    batches: BatchBuilder
    threshold: float
    train_idx: np.ndarray
    val_idx: np.ndarray
    history: list[dict[str, float]] = dataclasses.field(default_factory=list)

    @torch.no_grad()
    def probabilities(self, positions: np.ndarray, chunk: int = 64) -> np.ndarray:
        """P(ω_k = 1) (Q, K) for query node positions (Q, 2V + 2, 3)."""
        self.net.eval()
        out = [
            torch.sigmoid(_logits(self.net, self.batches, positions[a : a + chunk])).numpy()
            for a in range(0, len(positions), chunk)
        ]
        return np.concatenate(out) if out else np.zeros((0, self.net.n_segments))

    def predict(self, positions: np.ndarray) -> np.ndarray:
        """ω (Q, K) int8: the segments whose probability reaches the threshold."""
        return (self.probabilities(positions) >= self.threshold).astype(np.int8)


def _logits(net: EpsilonTheta, batches: BatchBuilder, positions: np.ndarray) -> torch.Tensor:
    """(Q, K) logits: ε_θ at x_t = 0 and step 0 (no noise to read, no step to embed)."""
    batch = batches.build(positions)
    q, k = batch.n_graphs, net.n_segments
    return net(torch.zeros(q, k), torch.zeros(q, dtype=torch.int64), batch)


def best_threshold(prob: np.ndarray, target: np.ndarray) -> float:
    """The threshold of ``THRESHOLDS`` whose ω agrees most with ``target`` (ties: nearest 0.5)."""
    scores = [((prob >= t) == target.astype(bool)).mean() for t in THRESHOLDS]
    top = max(scores)
    return min((abs(t - 0.5), t) for t, s in zip(THRESHOLDS, scores, strict=True) if s == top)[1]


def train_classifier(
    data, layout: QueryLayout, cfg: config.Config, epochs: int = 60, seed: int | None = None
) -> SegmentClassifier:
    """Train the classifier on ``data`` (a ``GeneratorData``) with the generator's split, width,
    readout, batch size and learning rate; keeps the epoch of lowest validation BCE (the last
    when nothing is held out) and picks the threshold on the validation split."""
    seed = cfg.seed if seed is None else int(seed)
    positions = layout.query_positions(data.s1, data.sg, data.ee1, data.eeg)
    target = torch.as_tensor(np.asarray(data.omega_star), dtype=torch.float32)
    train_idx, val_idx = train_split(data, cfg)
    scales = QueryScales.fit(layout, positions[train_idx])
    batches = BatchBuilder(layout, scales)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        net = EpsilonTheta(layout.n_segments, cfg.generator)
    opt = adam(net.parameters(), cfg.generator.lr)
    rng = torch.Generator().manual_seed(seed)
    bce = nn.BCEWithLogitsLoss()
    best, best_state, history = np.inf, None, []
    bs = cfg.generator.batch
    for epoch in range(1, int(epochs) + 1):
        net.train()
        order = train_idx[torch.randperm(len(train_idx), generator=rng).numpy()]
        total = 0.0
        for a in range(0, len(order), bs):
            rows = order[a : a + bs]
            loss = bce(_logits(net, batches, positions[rows]), target[rows])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(net.parameters(), max(cfg.generator.grad_clip, 1e-6))
            opt.step()
            total += float(loss.detach()) * len(rows)
        net.eval()
        with torch.no_grad():
            val = (
                float(bce(_logits(net, batches, positions[val_idx]), target[val_idx]))
                if len(val_idx)
                else total / len(train_idx)
            )
        history.append({"epoch": epoch, "train_bce": total / len(train_idx), "val_bce": val})
        if val < best:
            best, best_state = val, {k: v.clone() for k, v in net.state_dict().items()}
    if best_state is not None:
        net.load_state_dict(best_state)
    clf = SegmentClassifier(net, batches, 0.5, train_idx, val_idx, history)
    if len(val_idx):
        prob = clf.probabilities(positions[val_idx])
        clf.threshold = best_threshold(prob, np.asarray(data.omega_star)[val_idx])
    return clf
