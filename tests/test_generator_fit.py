"""The generator's fit to its labels: the classifier baseline learns a rule, and
``benchmarks.generator_fit`` measures a generator and the classifier split by split."""

from __future__ import annotations

import numpy as np
import pytest

from qgmg import config
from qgmg.models.fit import FIT_KEYS, contact_omegas
from qgmg.models.query_graph import QueryLayout
from qgmg.models.train_generator import GeneratorData, fit_generator
from qgmg.sim.tree import make_tree

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def tree():
    return make_tree(config.preset("tiny").tree)


def _beside(tree, n: int, seed: int) -> GeneratorData:
    """Still queries whose effector starts 1 cm from a random segment: ω* is that segment."""
    rng = np.random.default_rng(seed)
    segs = rng.integers(1, tree.n_segments, n)
    shape = (n, tree.n_particles, 3)
    s1 = (tree.rest[None] + rng.normal(0, 0.002, shape)).astype(np.float32)
    sg = (s1 + rng.normal(0, 0.001, shape)).astype(np.float32)
    ee1 = np.empty((n, 3), np.float32)
    for i, k in enumerate(segs):
        at = rng.choice(np.flatnonzero(tree.segment == k))
        off = rng.normal(size=3)
        ee1[i] = tree.rest[at] + 0.01 * off / np.linalg.norm(off)
    eeg = (ee1 + rng.normal(0, 0.02, (n, 3))).astype(np.float32)
    om = np.zeros((n, tree.n_segments), np.int8)
    om[np.arange(n), segs] = 1
    groups = np.arange(n, dtype=np.int64)
    return GeneratorData(s1, sg, ee1, eeg, om, segs.astype(np.int64), groups)


def test_the_classifier_learns_to_keep_the_segment_beside_the_effector(tree):
    from qgmg.models.segment_classifier import THRESHOLDS, train_classifier

    cfg = config.preset(
        "tiny", {"generator.readout": "max", "generator.lr": 3e-3, "generator.batch": 16}
    )
    data = _beside(tree, 120, seed=3)
    layout = QueryLayout.from_tree(tree, cfg)
    clf = train_classifier(data, layout, cfg, epochs=25)
    test = _beside(tree, 40, seed=99)
    pred = clf.predict(layout.query_positions(test.s1, test.sg, test.ee1, test.eeg))
    agreement = (pred == test.omega_star).mean()
    exact = (pred == test.omega_star).all(1).mean()
    assert clf.threshold in THRESHOLDS and len(clf.val_idx) == 12
    assert agreement >= 0.95 and exact >= 0.7, (agreement, exact)
    assert clf.history[-1]["train_bce"] < clf.history[0]["train_bce"]
    # Seeded: the same data and config train the same classifier.
    again = train_classifier(data, layout, cfg, epochs=2)
    once = train_classifier(data, layout, cfg, epochs=2)
    assert again.history == once.history


def test_the_benchmark_prints_the_fit_of_the_generator_and_the_classifier(tree, tmp_path):
    from benchmarks.generator_fit import measure, measure_classifier, pooled

    cfg = config.preset("tiny", {"generator.max_epochs": 2, "generator.plot_every": 100})
    data = _beside(tree, 40, seed=5)
    gen = fit_generator(data, tree, cfg, tmp_path, progress=False).model
    lines = measure(gen, data, tree, seed=0) + measure_classifier(
        data, gen.layout, tree, cfg, epochs=2
    )
    assert [(ln["model"], ln["split"]) for ln in lines] == [
        ("generator", "train"),
        ("generator", "validation"),
        ("classifier", "train"),
        ("classifier", "validation"),
    ]
    contact = contact_omegas(tree, cfg, data.s1, data.ee1)
    for ln in lines:
        assert ln["bench"] == "generator_fit" and set(FIT_KEYS) <= set(ln)
        assert 0.0 <= ln["agreement"] <= 1.0 and len(ln["segment_freq"]) == tree.n_segments
        assert ln["n_queries"] == (36 if ln["split"] == "train" else 4)
    # The effector starts 1 cm from the labelled segment: the contact rule is nearly the label.
    assert lines[0]["contact_rule_agreement"] >= 0.9
    assert (contact == data.omega_star).mean() >= 0.9
    # Pooled lines are the figures of every line's ω together, per model, split and votes.
    three = measure(gen, data, tree, seed=1, votes=3)
    assert [ln["votes"] for ln in three] == [3, 3]
    pool = pooled(lines + three + lines)
    assert [(p["model"], p["split"], p["votes"], p["n_seeds"]) for p in pool] == [
        ("generator", "train", gen.cfg.generator.votes, 2),
        ("generator", "validation", gen.cfg.generator.votes, 2),
        ("classifier", "train", None, 2),
        ("classifier", "validation", None, 2),
        ("generator", "train", 3, 1),
        ("generator", "validation", 3, 1),
    ]
    assert pool[1]["agreement"] == lines[1]["agreement"] and pool[1]["n_queries"] == 8
    assert pool[4]["agreement"] == three[0]["agreement"]


def test_the_batched_contact_rule_is_the_queries_contact_omega(tree):
    from qgmg.queries import contact_omega

    cfg = config.preset("tiny")
    data = _beside(tree, 6, seed=8)
    want = np.stack(
        [contact_omega(tree, cfg, p, e) for p, e in zip(data.s1, data.ee1, strict=True)]
    )
    assert np.array_equal(contact_omegas(tree, cfg, data.s1, data.ee1), want)
