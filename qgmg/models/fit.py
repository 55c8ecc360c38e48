"""How well a generator's ω fit the labels ω*: per-segment agreement, the contact segment, and
per-segment frequencies, beside the one-line ``contact`` rule (``qgmg.queries.contact_omega``).

The figures are pure functions of (Q, K) arrays, so the trainer (per epoch, on its validation
split) and ``benchmarks.generator_fit`` (on a run's labels) compute the same numbers.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from qgmg import config
from qgmg.models.generator import ModelGenerator, majority

# The keys ``fit_figures`` returns, in the order a log line shows them.
FIT_KEYS = (
    "agreement",
    "contact_rule_agreement",
    "keep_contact",
    "labels_keep_contact",
    "segment_freq",
    "labels_segment_freq",
)


def _binary(x: Any, name: str) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim != 2 or not np.isin(a, (0, 1)).all():
        raise ValueError(f"{name} must be a (Q, K) array of 0/1, got shape {a.shape}")
    return a.astype(np.int8)


def fit_figures(sampled: Any, labels: Any, contact: Any) -> dict[str, Any]:
    """Fit of ω ``sampled`` (Q, K) to the labels ``labels`` (Q, K), with each query's contact ω
    ``contact`` (Q, K) (one segment set): the mean per-segment agreement of the samples and of
    the contact rule with the labels, the share of queries whose ω keeps the contact segment
    (samples, labels), and the per-segment share at full resolution (samples, labels)."""
    s, y, c = _binary(sampled, "sampled"), _binary(labels, "labels"), _binary(contact, "contact")
    if not (s.shape == y.shape == c.shape) or s.shape[0] == 0:
        raise ValueError(
            f"sampled, labels and contact must share one (Q >= 1, K) shape, got {s.shape}, "
            f"{y.shape} and {c.shape}"
        )
    at_contact = c.astype(bool)
    has = at_contact.any(1)

    def keeps(x: np.ndarray) -> float:
        """Share of queries (with a contact segment) whose ω holds it."""
        return float((x.astype(bool) & at_contact).any(1)[has].mean()) if has.any() else np.nan

    return {
        "agreement": float((s == y).mean()),
        "contact_rule_agreement": float((c == y).mean()),
        "keep_contact": keeps(s),
        "labels_keep_contact": keeps(y),
        "segment_freq": [round(float(v), 4) for v in s.mean(0)],
        "labels_segment_freq": [round(float(v), 4) for v in y.mean(0)],
        "n_queries": int(s.shape[0]),
    }


def contact_omegas(tree: Any, cfg: config.Config, s1: np.ndarray, ee1: np.ndarray) -> np.ndarray:
    """The ``contact`` rule's ω (Q, K) int8 for s1 clouds (Q, P, 3) and effectors (Q, 3), as
    ``qgmg.queries.contact_omega`` (a layer above this one) gives it for one query."""
    from qgmg.sim.capsule import nearest_particle

    sim = cfg.sim
    out = np.zeros((len(s1), tree.n_segments), np.int8)
    for i, (pos, ee) in enumerate(zip(s1, ee1, strict=True)):
        p = nearest_particle(pos, ee, sim.capsule_axis, sim.capsule_half_length)
        out[i, int(tree.segment[p])] = 1
    return out


def sample_omegas(
    gen: ModelGenerator,
    positions: np.ndarray,
    votes: int,
    steps: int | None,
    seed: int,
    chunk: int = 64,
) -> np.ndarray:
    """The ω (Q, K) a planner would use for each query (Q, 2V + 2, 3): the per-segment majority
    of ``votes`` samples of ``steps`` reverse steps, seeded (``chunk`` queries per batch, each
    chunk its own seed ``seed + first row``)."""
    out = []
    for a in range(0, len(positions), chunk):
        omegas = gen.sample_positions(positions[a : a + chunk], votes, seed + a, steps)
        out += [majority(o) for o in omegas]
    if not out:
        return np.zeros((0, gen.n_segments), np.int8)
    return np.stack(out)
