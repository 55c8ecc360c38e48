"""The diffusion model generator: sampler, z_{1-G} and ε_θ, training, checkpoints (the DDPM maths
itself: ``test_diffusion.py``)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from torch import nn

from qgmg import config
from qgmg.evaluate import mode_baseline
from qgmg.graph import GraphBuilder, make_resolution
from qgmg.models.diffusion import to_signed
from qgmg.models.generator import EpsilonTheta, ModelGenerator
from qgmg.models.generator_split import split_indices
from qgmg.models.query_graph import (
    EDGE_BACKWARD,
    EDGE_FORWARD,
    EDGE_WITHIN,
    BatchBuilder,
    QueryLayout,
    QueryScales,
)
from qgmg.models.train_generator import GeneratorData, fit_generator
from qgmg.sim.capsule import axis_vector, capsule_distance
from qgmg.sim.tree import make_tree

# Small, fast generator for the learning tests (1 thread): ~15-20 s per training run.
_LEARN = {
    "generator.latent": 32,
    "generator.mp_steps": 2,
    "generator.batch": 16,
    "generator.lr": 3e-3,
    "generator.max_epochs": 30,
    "generator.patience": 30,
    "generator.plot_every": 100,
}
# Query classes of the multi-class set: which segments move (and so are at full resolution).
_CLASSES = [[k] for k in range(1, 8)] + [[2, 5], [3, 6], [1, 7]]


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def tree():
    return make_tree(config.preset("tiny").tree)


@pytest.fixture(scope="module")
def layout(tree):
    return QueryLayout.from_tree(tree, config.preset("tiny"))


def _queries(tree, n: int, seed: int, moves, beside=None) -> tuple[np.ndarray, ...]:
    """n (s1, sG, ee1, eeG) near rest; in query i the segments ``moves[i]`` shift rigidly 3-8 cm.

    The effector starts 2 cm from a particle of segment ``beside[i]`` (default: a random
    particle) and ends 5 cm further on.
    """
    rng = np.random.default_rng(seed)
    shape = (n, tree.n_particles, 3)
    s1 = (tree.rest[None] + rng.normal(0, 0.002, shape)).astype(np.float32)
    sg = (s1 + rng.normal(0, 0.001, shape)).astype(np.float32)
    ee1 = np.empty((n, 3), np.float32)
    for i in range(n):
        for k in moves[i]:
            d = rng.normal(size=3)
            d *= rng.uniform(0.03, 0.08) / np.linalg.norm(d)
            sg[i, tree.segment == k] += d.astype(np.float32)
        pool = np.arange(tree.n_particles) if beside is None else tree.segment == beside[i]
        at = rng.choice(np.flatnonzero(pool))
        off = rng.normal(size=3)
        ee1[i] = tree.rest[at] + 0.02 * off / np.linalg.norm(off)
    off = rng.normal(size=(n, 3))
    eeg = (ee1 + 0.05 * off / np.linalg.norm(off, axis=1, keepdims=True)).astype(np.float32)
    return s1, sg, ee1, eeg


def _ee(data: GeneratorData, i) -> dict:
    """Query i's effector positions as ``sample`` keywords."""
    return {"ee1": data.ee1[i], "eeg": data.eeg[i]}


def _multiclass(tree, n: int, seed: int) -> GeneratorData:
    """ω* = exactly the segments that move between s1 and sG."""
    labels = np.random.default_rng(seed).integers(0, len(_CLASSES), n)
    moves = [_CLASSES[c] for c in labels]
    s1, sg, ee1, eeg = _queries(tree, n, seed + 1, moves)
    om = np.zeros((n, tree.n_segments), np.int8)
    for i, m in enumerate(moves):
        om[i, m] = 1
    return GeneratorData(s1, sg, ee1, eeg, om, labels)


# ---- the sampler -----------------------------------------------------------------------


class _Oracle(nn.Module):
    """An ε_θ that knows the clean ω: ε = (x_t - √ᾱ_t x_0)/√(1-ᾱ_t)."""

    def __init__(self, x0: torch.Tensor, sched) -> None:
        super().__init__()
        self.n_segments = x0.shape[-1]
        self.x0, self.sched = x0, sched

    def forward(self, x_t, t, batch):
        ab = self.sched.at("alpha_bars", t, x_t)
        x0 = self.x0.expand(x_t.shape[0], -1)
        return (x_t - ab.sqrt() * x0) / (1 - ab).sqrt()


def test_sampler_with_an_oracle_denoiser_returns_its_omega(tree, layout):
    cfg = config.preset("tiny", {"generator.diffusion_steps": 100})
    omega = np.array([1, 0, 0, 1, 1, 0, 1, 0], np.int8)
    s1, sg, ee1, eeg = _queries(tree, 1, 3, [[3]])
    scales = QueryScales.fit(layout, layout.query_positions(s1, sg, ee1, eeg))
    gen = ModelGenerator.create(layout, scales, cfg)
    gen.net = _Oracle(to_signed(omega), gen.schedule)
    for steps in (0, 10, 1):  # the whole chain, respaced, and x̂_0 in one step
        samples, seconds = gen.sample(s1[0], sg[0], 16, ee1=ee1[0], eeg=eeg[0], seed=0, steps=steps)
        assert samples.dtype == np.int8 and samples.shape == (16, 8)
        assert (samples == omega).all() and seconds > 0


class _LogitOracle(nn.Module):
    """An x_0-target network that knows the clean ω: confident logits of its sign."""

    def __init__(self, x0: torch.Tensor) -> None:
        super().__init__()
        self.n_segments, self.x0 = x0.shape[-1], x0

    def forward(self, x_t, t, batch):
        return 12.0 * self.x0.expand(x_t.shape[0], -1)


def test_sampler_with_an_x0_oracle_returns_its_omega(tree, layout):
    cfg = config.preset("tiny", {"generator.target": "x0"})
    omega = np.array([0, 1, 1, 0, 0, 0, 1, 1], np.int8)
    s1, sg, ee1, eeg = _queries(tree, 1, 3, [[2]])
    scales = QueryScales.fit(layout, layout.query_positions(s1, sg, ee1, eeg))
    gen = ModelGenerator.create(layout, scales, cfg)
    assert gen.net.target == "x0"
    gen.net = _LogitOracle(to_signed(omega))
    for steps in (0, 5, 1):
        samples, _ = gen.sample(s1[0], sg[0], 16, ee1=ee1[0], eeg=eeg[0], seed=0, steps=steps)
        assert (samples == omega).all()


def test_majority_of_samples_keeps_what_half_of_them_keep_and_what_it_must():
    from qgmg.models.generator import majority

    samples = np.array([[1, 0, 1, 0, 0], [1, 1, 0, 0, 0], [1, 0, 0, 0, 0], [0, 1, 1, 0, 0]])
    assert majority(samples).tolist() == [1, 1, 1, 0, 0]  # 3/4, 2/4 and 2/4 (ties: full)
    assert majority(samples[:1]).tolist() == samples[0].tolist()  # one sample is itself
    keep = np.array([0, 0, 0, 0, 1], np.int8)
    assert majority(samples, keep).tolist() == [1, 1, 1, 0, 1]
    assert majority(samples).dtype == np.int8
    with pytest.raises(ValueError, match=r"\(n >= 1, K\)"):
        majority(np.zeros((0, 5)))


# ---- z_{1-G} and ε_θ -----------------------------------------------------------------------


def test_query_layout_is_buildgraph_full_resolution_plus_twin_and_effector_edges(tree, layout):
    cfg = config.preset("tiny")
    res = make_resolution(tree, cfg.graph)
    topo = GraphBuilder(tree, res, cfg.graph, cfg.sim).topology(np.ones(8, np.int8))
    v = layout.n_vertices
    assert np.array_equal(layout.particles, res.vertices(np.ones(8, np.int8)))
    assert np.array_equal(layout.segment, tree.segment[layout.particles])
    s, r, types = layout.edges()
    within = types == EDGE_WITHIN
    assert within.sum() == 2 * topo.n_edges
    assert np.array_equal(s[: topo.n_edges], topo.senders)
    assert np.array_equal(s[topo.n_edges : 2 * topo.n_edges], topo.senders + v)
    fwd, bwd = types == EDGE_FORWARD, types == EDGE_BACKWARD
    # z_1 vertex -> its z_G twin for the V tree vertices, then z_1 effector -> z_G effector.
    assert np.array_equal(r[fwd] - s[fwd], np.r_[np.full(v, v), 1])
    assert np.array_equal(s[bwd] - r[bwd], np.r_[np.full(v, v), 1])
    assert s[fwd][-1] == 2 * v and r[fwd][-1] == 2 * v + 1
    s1, sg, ee1, eeg = _queries(tree, 2, 0, [[2], [4]])
    pos = layout.query_positions(s1, sg, ee1, eeg)
    assert pos.shape == (2, 2 * v + 2, 3) and layout.n_nodes == 2 * v + 2
    assert np.array_equal(pos[1, v : 2 * v], sg[1, layout.particles])
    assert np.array_equal(pos[:, 2 * v], ee1) and np.array_equal(pos[:, 2 * v + 1], eeg)
    # Each effector is joined both ways to its k nearest tree vertices of its own state.
    k = layout.effector_k
    es, er = layout.effector_edges(layout.effector_offsets(torch.from_numpy(pos)))
    assert es.shape == (2, 4 * k)
    for q in range(2):
        for state, ee_row in ((0, 2 * v), (1, 2 * v + 1)):
            d = np.linalg.norm(pos[q, state * v : (state + 1) * v] - pos[q, ee_row], axis=1)
            want = set((np.argsort(d)[:k] + state * v).tolist())
            out = er[q][es[q] == ee_row].tolist()
            back = es[q][er[q] == ee_row].tolist()
            assert set(out) == want and set(back) == want


def test_each_tree_vertex_sees_its_own_states_effector(tree, layout):
    pos = layout.query_positions(*_queries(tree, 2, 3, [[2], [5]]))
    scales = QueryScales.fit(layout, pos)
    nodes = BatchBuilder(layout, scales).build(pos).static_nodes.reshape(2, layout.n_nodes, -1)
    off, near = nodes[..., -4:-1].numpy(), nodes[..., -1].numpy()
    v = layout.n_vertices
    for state, ee_row in ((0, 2 * v), (1, 2 * v + 1)):
        rows = slice(state * v, (state + 1) * v)
        want = (pos[:, ee_row, None] - pos[:, rows]) / scales.pos_scale
        np.testing.assert_allclose(off[:, rows], want, rtol=1e-5, atol=1e-6)
        # Proximity falls with distance: the nearest vertex has the largest.
        d = np.linalg.norm(pos[:, rows] - pos[:, ee_row, None], axis=-1)
        assert (np.argmax(near[:, rows], 1) == np.argmin(d, 1)).all()
    assert ((near[:, : 2 * v] > 0) & (near[:, : 2 * v] <= 1)).all()
    assert (nodes[:, 2 * v :, -4:] == 0).all()  # the effector vertices carry none


def test_the_segment_token_names_the_segment_nearest_the_effector(tree):
    cfg = config.preset("tiny", {"generator.segment_token": True})
    layout = QueryLayout.from_tree(tree, cfg)
    assert layout.segment_token and QueryLayout.from_dict(layout.to_dict()).segment_token
    segs = [2, 5, 7]
    pos = layout.query_positions(*_queries(tree, 3, 8, [[1], [3], [4]], beside=segs))
    scales = QueryScales.fit(layout, pos)
    batch = BatchBuilder(layout, scales).build(pos)
    nodes = batch.static_nodes.reshape(3, layout.n_nodes, -1)
    plain = BatchBuilder(QueryLayout.from_tree(tree, config.preset("tiny")), scales).build(pos)
    assert nodes.shape[-1] == plain.static_nodes.shape[-1] + 2 and plain.segment_token is None
    # The readout's token: each segment's two values at s_1, then at s_G, as its vertices hold.
    token = batch.segment_token.numpy()
    assert token.shape == (3, layout.n_segments, 4)
    near, nearest = nodes[..., -2].numpy(), nodes[..., -1].numpy()
    v = layout.n_vertices
    assert layout.capsule_half_length == cfg.sim.capsule_half_length > 0
    for state, ee_row in ((0, 2 * v), (1, 2 * v + 1)):
        rows = slice(state * v, (state + 1) * v)
        axis = axis_vector(cfg.sim.capsule_axis)
        half = cfg.sim.capsule_half_length
        d = np.stack([capsule_distance(pos[q, rows], pos[q, ee_row], axis, half) for q in range(3)])
        for q in range(3):
            seg_of_min = layout.segment[np.argmin(d[q])]
            first = layout.segment == seg_of_min
            # One value per segment, 1 exactly on the nearest one, below 1 elsewhere.
            np.testing.assert_allclose(nearest[q, rows][first], 1.0)
            assert (nearest[q, rows][~first] < 1).all()
            for k in range(layout.n_segments):
                at = layout.segment == k
                assert np.ptp(near[q, rows][at]) == 0 and np.ptp(nearest[q, rows][at]) == 0
                want = scales.effector_scale / (scales.effector_scale + d[q][at].min())
                assert near[q, rows][at][0] == pytest.approx(want, rel=1e-5)
                cols = slice(2 * state, 2 * state + 2)
                np.testing.assert_allclose(token[q, k, cols], nodes[q, rows][at][0, -2:].numpy())
    # Where the effector starts 2 cm from a segment, that segment is nearest at s_1.
    assert [layout.segment[np.argmax(nearest[q, :v])] for q in range(3)] == segs
    assert (nodes[:, 2 * v :, -2:] == 0).all()
    with pytest.raises(ValueError, match="segment_token"):
        ModelGenerator.create(layout, scales, config.preset("tiny"))


@pytest.mark.parametrize("readout", ["mean", "max", "attention"])
def test_eps_theta_batched_forward_equals_per_query_forwards(tree, layout, readout):
    # Every readout gives one output per segment and keeps the queries of a batch apart.
    cfg = config.preset("tiny", {"generator.readout": readout})
    pos = layout.query_positions(*_queries(tree, 3, 5, [[1], [2, 6], [7]]))
    gen = ModelGenerator.create(layout, QueryScales.fit(layout, pos), cfg, seed=0)
    x = torch.randn(3, 8, generator=torch.Generator().manual_seed(0))
    t = torch.tensor([1, 7, 20])
    with torch.no_grad():
        together = gen.net(x, t, gen.batches.build(pos))
        alone = [
            gen.net(x[i : i + 1], t[i : i + 1], gen.batches.build(pos[i : i + 1]))
            for i in (0, 1, 2)
        ]
        repeated = gen.net(x[[1, 1]], t[[1, 1]], gen.batches.build(pos[1:2], repeats=2))
    assert together.shape == (3, 8) and torch.isfinite(together).all()
    torch.testing.assert_close(together, torch.cat(alone), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(repeated, together[[1, 1]], atol=1e-5, rtol=1e-5)
    # Changing one query's ω leaves the other queries' predictions alone (no leakage across
    # the graphs of a flat batch).
    x2 = x.clone()
    x2[0] += 1.0
    with torch.no_grad():
        moved = gen.net(x2, t, gen.batches.build(pos))
    torch.testing.assert_close(moved[1:], together[1:], atol=1e-5, rtol=1e-5)
    assert not torch.allclose(moved[0], together[0])


def test_eps_theta_rejects_odd_time_embedding():
    with pytest.raises(ValueError, match="time_embed"):
        EpsilonTheta(8, config.preset("tiny", {"generator.time_embed": 7}).generator)


# ---- learning ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def trained(tree, tmp_path_factory):
    cfg = config.preset("tiny", _LEARN)
    data = _multiclass(tree, 200, seed=11)
    out = tmp_path_factory.mktemp("generator")
    return cfg, data, out, fit_generator(data, tree, cfg, out, progress=False)


def test_generator_learns_which_segments_move(tree, trained):
    cfg, data, out, result = trained
    test = _multiclass(tree, 40, seed=1234)
    gen = result.model
    positions = gen.layout.query_positions(test.s1, test.sg, test.ee1, test.eeg)
    samples = gen.sample_positions(positions, 1, seed=0, steps=0)  # all 20 trained steps
    exact = (samples[:, 0] == test.omega_star).all(1).mean()
    quick = gen.sample_positions(positions, 1, seed=0, steps=5)  # 5 of them, respaced
    quick_exact = (quick[:, 0] == test.omega_star).all(1).mean()
    assert quick_exact >= 0.9, f"exact-match {quick_exact:.3f} with a 5-step respaced chain"
    mode = mode_baseline(data.omega_star)
    mode_exact = (test.omega_star == mode).all(1).mean()
    assert exact >= 0.9, f"generator exact-match {exact:.3f} on held-out queries"
    assert mode_exact <= exact - 0.5, f"mode baseline {mode_exact:.3f} vs generator {exact:.3f}"
    h = result.history
    assert h[result.best_epoch - 1]["val_loss"] < 0.5 * h[0]["val_loss"]
    assert {k: result.metrics[k] for k in ("n_val", "n_train")} == {"n_val": 20, "n_train": 180}
    assert result.metrics["val_fit"]["n_queries"] == 20
    assert 0.0 <= h[-1]["val_agreement"] <= 1.0  # the fit is logged every epoch
    assert (out / "best.pt").exists() and (out / "last.pt").exists()
    assert result.loss_png == out / "loss.png" and result.loss_png.stat().st_size > 1000


@pytest.mark.parametrize(
    "variant",
    [{}, {"generator.target": "x0", "generator.segment_token": True}],
    ids=["eps", "x0+token"],
)
def test_generator_reads_where_the_effector_starts(tree, tmp_path, variant):
    # No segment moves in any query: only the effector's start says which segment ω* keeps at
    # full resolution (the segment it starts beside), so this fails if the effector vertices or
    # their edges do not reach the segment outputs.
    cfg = config.preset(
        "tiny", {**_LEARN, "generator.max_epochs": 60, "generator.patience": 60, **variant}
    )
    n, m = 160, 40
    segs = np.random.default_rng(31).integers(1, 8, n + m)
    s1, sg, ee1, eeg = _queries(tree, n + m, seed=32, moves=[[]] * (n + m), beside=segs)
    om = np.zeros((n + m, 8), np.int8)
    om[np.arange(n + m), segs] = 1
    data = GeneratorData(s1[:n], sg[:n], ee1[:n], eeg[:n], om[:n], segs[:n])
    result = fit_generator(data, tree, cfg, tmp_path, progress=False)
    gen = result.model
    samples = gen.sample_positions(
        gen.layout.query_positions(s1[n:], sg[n:], ee1[n:], eeg[n:]), 1, 0
    )
    exact = (samples[:, 0] == om[n:]).all(1).mean()
    assert exact >= 0.8, f"exact-match {exact:.3f} from the effector's position alone"


def test_the_planners_omega_is_the_majority_of_its_samples_plus_what_it_keeps(trained):
    from qgmg.models.generator import majority

    cfg, data, out, result = trained
    gen, ee = result.model, _ee(data, 0)
    one, _ = gen.sample(data.s1[0], data.sg[0], 1, seed=7, **ee)
    assert np.array_equal(gen.plan_omega(data.s1[0], data.sg[0], 1, seed=7, **ee), one[0])
    five, _ = gen.sample(data.s1[0], data.sg[0], 5, seed=7, **ee)
    voted = gen.plan_omega(data.s1[0], data.sg[0], 5, seed=7, **ee)
    assert np.array_equal(voted, majority(five))
    keep = np.zeros(gen.n_segments, np.int8)
    keep[np.argmin(voted)] = 1  # a segment the vote left out
    kept = gen.plan_omega(data.s1[0], data.sg[0], 5, keep, seed=7, **ee)
    assert np.array_equal(kept, voted | keep) and kept.sum() == voted.sum() + (voted.min() == 0)


def test_checkpoint_round_trip(tree, trained):
    cfg, data, out, result = trained
    loaded = ModelGenerator.load(out / "best.pt")
    assert loaded.cfg == cfg and loaded.scales == result.model.scales
    assert np.array_equal(loaded.layout.mesh_senders, result.model.layout.mesh_senders)
    for k, v in result.model.net.state_dict().items():
        torch.testing.assert_close(loaded.net.state_dict()[k], v, atol=0, rtol=0)
    a, _ = loaded.sample(data.s1[0], data.sg[0], 8, seed=3, **_ee(data, 0))
    b, _ = result.model.sample(data.s1[0], data.sg[0], 8, seed=3, **_ee(data, 0))
    assert np.array_equal(a, b)
    blob = torch.load(out / "best.pt", weights_only=True)
    assert blob["format_version"] == 6 and blob["data_schema_version"] == 1
    assert blob["meta"]["epoch"] == result.best_epoch and "resume" not in blob
    assert config.from_dict(json.loads(blob["config"])) == cfg
    blob["format_version"] = 99
    torch.save(blob, out / "future.pt")
    with pytest.raises(ValueError, match="format_version"):
        ModelGenerator.load(out / "future.pt")
    with pytest.raises(FileNotFoundError):
        ModelGenerator.load(out / "missing.pt")


def test_a_version_3_generator_checkpoint_still_loads(trained, tmp_path):
    # Version 3 kept the layout and the input scales ("normaliser") at the top level; the
    # weights are the same, so a generator trained before samples the same after.
    cfg, data, out, result = trained
    blob = torch.load(out / "best.pt", weights_only=True)
    v3 = {k: blob[k] for k in ("format", "data_schema_version", "config", "state_dict")}
    v3.update(
        format_version=3,
        layout=blob["model"]["layout"],
        normaliser=blob["model"]["scales"],
        trainer={"epoch": 7, "val": 0.25},
    )
    torch.save(v3, tmp_path / "v3.pt")
    old = ModelGenerator.load(tmp_path / "v3.pt")
    assert old.scales == result.model.scales and old.cfg == cfg
    a, _ = old.sample(data.s1[0], data.sg[0], 8, seed=3, **_ee(data, 0))
    b, _ = result.model.sample(data.s1[0], data.sg[0], 8, seed=3, **_ee(data, 0))
    assert np.array_equal(a, b)


def test_resume_refuses_another_config_other_data_or_an_old_format(tree, trained, tmp_path_factory):
    cfg, data, out, _ = trained
    with pytest.raises(ValueError, match="generator.latent"):
        fit_generator(
            data, tree, config.override(cfg, {"generator.latent": 16}), out, progress=False
        )
    other = GeneratorData(data.s1, data.sg, data.ee1, data.eeg, 1 - data.omega_star, data.labels)
    with pytest.raises(ValueError, match="other examples"):
        fit_generator(other, tree, cfg, out, progress=False)
    with pytest.raises(ValueError, match="seed 0, not 5"):
        fit_generator(data, tree, config.override(cfg, {"seed": 5}), out, progress=False)
    # A checkpoint of an older layout cannot be resumed by this code.
    old = tmp_path_factory.mktemp("old-generator")
    blob = torch.load(out / "last.pt", weights_only=True)
    blob["format_version"] = 3
    torch.save(blob, old / "last.pt")
    with pytest.raises(ValueError, match="format_version 3; this code writes 6"):
        fit_generator(data, tree, cfg, old, progress=False)


@pytest.mark.parametrize("ema", [0.0, 0.9])
def test_resume_continues_exactly_where_it_stopped(tree, layout, tmp_path, ema):
    # With a weight average the checkpoint holds the average and the task state the weights
    # being trained: a resume must take up both.
    over = {"generator.max_epochs": 3, "generator.plot_every": 100, "generator.ema_decay": ema}
    cfg3 = config.preset("tiny", over)
    cfg2 = config.override(cfg3, {"generator.max_epochs": 2})
    data = _multiclass(tree, 24, seed=5)
    straight = fit_generator(data, layout, cfg3, tmp_path / "a", progress=False)
    first = fit_generator(data, layout, cfg2, tmp_path / "b", progress=False)
    assert len(first.history) == 2 and not first.resumed
    resumed = fit_generator(data, layout, cfg3, tmp_path / "b", progress=False)
    assert resumed.resumed and len(resumed.history) == 3
    for h_a, h_b in zip(straight.history, resumed.history, strict=True):
        assert h_a["train_loss"] == pytest.approx(h_b["train_loss"], rel=1e-6)
        assert h_a["val_loss"] == pytest.approx(h_b["val_loss"], rel=1e-6)
    again = fit_generator(data, layout, cfg3, tmp_path / "b", progress=False)
    assert len(again.history) == 3  # nothing left to do: no new epoch


def test_the_kept_generator_is_the_weight_average(tree, layout, tmp_path):
    from qgmg.models.checkpoint import read_checkpoint
    from qgmg.models.generator import GENERATOR_FORMAT

    cfg = config.preset("tiny", {"generator.max_epochs": 2, "generator.ema_decay": 0.9})
    data = _multiclass(tree, 24, seed=5)
    result = fit_generator(data, layout, cfg, tmp_path, progress=False)
    last = read_checkpoint(tmp_path / "last.pt", GENERATOR_FORMAT, resume=True)
    trained = last["resume"]["task"]["weights"]
    kept = list(ModelGenerator.load(tmp_path / "last.pt").net.parameters())
    # one update per optimiser step
    per_epoch = math.ceil(result.metrics["n_train"] / cfg.generator.batch)
    assert last["resume"]["task"]["average_steps"] == 2 * per_epoch
    # The average trails the weights being trained, and is what the checkpoint holds.
    assert any(not torch.equal(k, w) for k, w in zip(kept, trained, strict=True))
    # Off, the checkpoint is the last step's weights and nothing extra is stored.
    no_average = config.override(cfg, {"generator.ema_decay": 0.0})
    off = fit_generator(data, layout, no_average, tmp_path / "off", progress=False)
    blob = read_checkpoint(tmp_path / "off" / "last.pt", GENERATOR_FORMAT, resume=True)
    assert "weights" not in blob["resume"]["task"] and off.epochs == 2


def test_samples_cover_both_modes_of_a_bimodal_query_class(tree, tmp_path):
    cfg = config.preset("tiny", _LEARN)
    n = 160
    s1, sg, ee1, eeg = _queries(tree, n + 1, seed=21, moves=[[5]] * (n + 1))
    a = np.zeros(8, np.int8)
    a[5] = 1
    b = a.copy()
    b[1] = 1
    om = np.stack([a if i % 2 == 0 else b for i in range(n)])
    data = GeneratorData(s1[:n], sg[:n], ee1[:n], eeg[:n], om)
    result = fit_generator(data, tree, cfg, tmp_path, progress=False)
    samples, _ = result.model.sample(s1[n], sg[n], 100, ee1=ee1[n], eeg=eeg[n], seed=0)
    frac_a = (samples == a).all(1).mean()
    frac_b = (samples == b).all(1).mean()
    assert 0.3 <= frac_a <= 0.7 and 0.3 <= frac_b <= 0.7, (frac_a, frac_b)
    assert frac_a + frac_b >= 0.9


# ---- bad inputs ----------------------------------------------------------------------------


def test_bad_inputs_raise_clear_errors(tree, layout, trained, tmp_path):
    _, data, _, result = trained
    gen = result.model
    p = tree.n_particles
    ee = _ee(data, 0)
    with pytest.raises(ValueError, match=f"P = {p}"):
        gen.sample(data.s1[0][:-1], data.sg[0][:-1], 2, **ee)
    with pytest.raises(ValueError, match="s1 point cloud"):
        gen.sample(data.s1[0][:, :2], data.sg[0], 2, **ee)
    with pytest.raises(ValueError, match="one query"):
        gen.sample(data.s1[:2], data.sg[:2], 2, **_ee(data, slice(0, 2)))
    with pytest.raises(ValueError, match="same number of queries"):
        gen.layout.query_positions(data.s1[:2], data.sg[:3], data.ee1[:2], data.eeg[:2])
    with pytest.raises(ValueError, match="n must be"):
        gen.sample(data.s1[0], data.sg[0], 0, **ee)
    bad = data.s1[0].copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        gen.sample(bad, data.sg[0], 1, **ee)
    # The effector is part of the query: plain clouds without it, or a misshapen one, are refused.
    with pytest.raises(ValueError, match="ee1: the end-effector position is part of the query"):
        gen.sample(data.s1[0], data.sg[0], 1)
    with pytest.raises(ValueError, match=r"eeg \(end-effector position\) must be \(3,\)"):
        gen.sample(data.s1[0], data.sg[0], 1, ee1=data.ee1[0], eeg=data.eeg[:2])
    with pytest.raises(ValueError, match=r"ee1 \(end-effector position\) holds non-finite"):
        gen.sample(data.s1[0], data.sg[0], 1, ee1=[np.nan, 0, 0], eeg=data.eeg[0])
    cfg = config.preset("tiny")
    four = (data.s1[:4], data.sg[:4], data.ee1[:4], data.eeg[:4])
    with pytest.raises(ValueError, match=r"\(N, K\) = \(4, 8\)"):
        fit_generator(
            GeneratorData(*four, data.omega_star[:4, :7]), tree, cfg, tmp_path, progress=False
        )
    with pytest.raises(ValueError, match="0/1"):
        GeneratorData(*four, data.omega_star[:4] * 2).check(p, 8)
    with pytest.raises(ValueError, match="sG must have the shape"):
        GeneratorData(four[0], data.sg[:3], *four[2:], data.omega_star[:4]).check(p, 8)
    with pytest.raises(ValueError, match=r"eeg must be \(N, 3\) = \(4, 3\)"):
        GeneratorData(*four[:3], data.eeg[:3], data.omega_star[:4]).check(p, 8)
    with pytest.raises(ValueError, match="Tree or a QueryLayout"):
        fit_generator(data, make_resolution(tree, cfg.graph), cfg, tmp_path, progress=False)


def test_split_holds_out_a_fraction_of_every_class():
    labels = np.repeat(np.arange(4), [10, 20, 30, 3])
    tr, va = split_indices(len(labels), 0.1, seed=0, labels=labels)
    assert len(np.intersect1d(tr, va)) == 0 and len(tr) + len(va) == len(labels)
    assert np.bincount(labels[va], minlength=4).tolist() == [1, 2, 3, 0]
    assert np.array_equal(va, split_indices(len(labels), 0.1, seed=0, labels=labels)[1])
    # Many small classes: the total is still 10%, shared by largest remainder.
    small = np.repeat(np.arange(10), 3)
    tr, va = split_indices(30, 0.1, seed=0, labels=small)
    assert len(va) == 3 and len(np.unique(small[va])) == 3
    assert len(np.unique(small[tr])) == 10  # every class keeps training examples
    with pytest.raises(ValueError, match="val_frac"):
        split_indices(10, 1.0, 0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_sampling_matches_cpu(trained):
    _, data, out, _ = trained
    cpu = ModelGenerator.load(out / "best.pt")
    gpu = ModelGenerator.load(out / "best.pt", device="cuda")
    a, _ = cpu.sample(data.s1[0], data.sg[0], 32, seed=1, **_ee(data, 0))
    b, _ = gpu.sample(data.s1[0], data.sg[0], 32, seed=1, **_ee(data, 0))
    assert (a == b).mean() > 0.95  # float differences may flip a sample sitting on 0


# ---- readouts, fit figures, model selection by fit ---------------------------------------


def test_max_and_attention_readouts_follow_one_vertex_that_the_mean_dilutes(tree, layout):
    from qgmg.models.generator import segment_pool

    pos = layout.query_positions(*_queries(tree, 1, 5, [[1]]))
    batch = BatchBuilder(layout, QueryScales.fit(layout, pos)).build(pos)
    n, k = batch.node_slot.shape[0], layout.n_segments
    out = torch.zeros(n, 2)
    one = int(np.flatnonzero(layout.segment == 3)[0])  # a vertex of segment 3 in z_1
    bumped = out.clone()
    bumped[one, 0] = 1.0  # that vertex's value rises by 1
    bumped[one, 1] = 10.0  # and, for attention, it is the vertex to look at
    count = float(batch.slot_count[3])
    for readout, want in (("mean", 1.0 / count), ("max", 1.0), ("attention", 1.0)):
        before = segment_pool(out, batch, readout, k)
        after = segment_pool(bumped, batch, readout, k)
        assert after.shape == (1, k)
        assert float(after[0, 3] - before[0, 3]) == pytest.approx(want, rel=1e-3), readout
        others = [s for s in range(k) if s != 3]
        torch.testing.assert_close(after[0, others], before[0, others])
    assert count > 1  # the mean moved by only 1/count


def test_fit_figures_on_hand_made_omegas():
    from qgmg.models.fit import fit_figures

    labels = np.array([[1, 0, 0], [1, 1, 0], [0, 0, 1], [0, 1, 0]], np.int8)
    contact = np.array([[1, 0, 0], [0, 1, 0], [1, 0, 0], [0, 0, 1]], np.int8)
    sampled = np.array([[1, 0, 0], [0, 0, 0], [0, 0, 1], [0, 0, 1]], np.int8)
    f = fit_figures(sampled, labels, contact)
    assert f["agreement"] == pytest.approx(8 / 12)
    assert f["contact_rule_agreement"] == pytest.approx(7 / 12)
    assert f["keep_contact"] == pytest.approx(2 / 4)  # queries 0 and 3 keep their contact
    assert f["labels_keep_contact"] == pytest.approx(2 / 4)  # queries 0 and 1
    assert f["segment_freq"] == [0.25, 0.0, 0.5]
    assert f["labels_segment_freq"] == [0.5, 0.5, 0.25]
    assert f["n_queries"] == 4
    assert fit_figures(labels, labels, contact)["agreement"] == 1.0
    with pytest.raises(ValueError, match="share one"):
        fit_figures(sampled[:2], labels, contact)
    with pytest.raises(ValueError, match="0/1"):
        fit_figures(sampled * 2, labels, contact)


def test_a_version_4_checkpoint_loads_with_the_mean_readout(trained, tmp_path):
    # Version 4 had no readout key; a local checkpoint's config names the local preset, whose
    # readout is no longer the mean, so the upgrade must write the mean out.
    cfg, data, out, result = trained
    blob = torch.load(out / "best.pt", weights_only=True)
    old_cfg = json.loads(blob["config"])
    old_cfg["preset"] = "local"
    for key in ("readout", "select", "fit_steps"):
        old_cfg["generator"].pop(key, None)
    torch.save({**blob, "format_version": 4, "config": json.dumps(old_cfg)}, tmp_path / "v4.pt")
    old = ModelGenerator.load(tmp_path / "v4.pt")
    assert old.cfg.generator.readout == "mean" and old.net.readout == "mean"
    assert old.cfg.generator.select == "loss"


def test_a_version_5_checkpoint_loads_as_a_noise_predictor_without_the_token(trained, tmp_path):
    # Version 5 had no target or segment-token keys: its networks predict the noise and its
    # layout has no token, whatever the preset named in its config now says.
    cfg, data, out, result = trained
    blob = torch.load(out / "best.pt", weights_only=True)
    old_cfg = json.loads(blob["config"])
    old_cfg["preset"] = "local"
    for key in ("target", "segment_token"):
        old_cfg["generator"].pop(key)
    layout = {k: v for k, v in blob["model"]["layout"].items() if k != "segment_token"}
    v5 = {**blob, "format_version": 5, "config": json.dumps(old_cfg)}
    torch.save({**v5, "model": {**blob["model"], "layout": layout}}, tmp_path / "v5.pt")
    old = ModelGenerator.load(tmp_path / "v5.pt")
    assert old.cfg.generator.target == "eps" and old.net.target == "eps"
    assert not old.cfg.generator.segment_token and not old.layout.segment_token
    a, _ = old.sample(data.s1[0], data.sg[0], 8, seed=3, **_ee(data, 0))
    b, _ = result.model.sample(data.s1[0], data.sg[0], 8, seed=3, **_ee(data, 0))
    assert np.array_equal(a, b)


def test_selection_by_fit_keeps_the_epoch_of_best_validation_agreement(tree, tmp_path):
    cfg = config.preset(
        "tiny",
        {**_LEARN, "generator.max_epochs": 6, "generator.select": "fit", "generator.fit_steps": 3},
    )
    data = _multiclass(tree, 60, seed=5)
    result = fit_generator(data, tree, cfg, tmp_path, progress=False)
    h = result.history
    assert all(0.0 <= e["val_agreement"] <= 1.0 for e in h)
    assert {"val_contact_rule_agreement", "val_keep_contact", "val_labels_keep_contact"} <= set(
        h[0]
    )
    best = max(e["val_agreement"] for e in h)
    first_best = next(e["epoch"] for e in h if e["val_agreement"] == best)
    chosen = h[result.best_epoch - 1]
    # The kept epoch is one of best agreement (ties go to the lower loss), and its score is
    # 1 - agreement plus the small loss tie-break.
    assert chosen["val_agreement"] == best and result.best_epoch >= 1
    assert result.best_val == pytest.approx(1 - best + 1e-3 * chosen["val_loss"])
    assert first_best <= result.best_epoch
