"""Interaction data from the world, the trainer, and a trained model beating constant velocity."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from qgmg import config
from qgmg.graph import make_resolution
from qgmg.interactions import collect_interactions, random_omegas
from qgmg.models.interaction_data import InteractionSet, check_shard
from qgmg.models.train_dynamics import (
    DynamicsTask,
    dynamics_stats,
    fit_dynamics,
    omega_batches,
    random_walk_noise,
)
from qgmg.sim.push import sample_push

# The learning test's data and model: the tiny tree, 16-step pushes, a 32-wide 2-step network.
LEARN = [
    "interactions.steps_per_trajectory=16",
    # The learning check's own data, fixed apart from the defaults (which now push faster and
    # noisier to cover MPPI's moves): slower, smoother pushes on the tiny tree.
    "push.interactions.speed_max=0.5",
    "push.interactions.noise=0.002",
    "model.latent=32",
    "model.mp_steps=2",
    "model.noise_std=3e-5",
    "train.batch_graphs=64",
    "train.omega_group=4",
    "train.lr=5e-3",
    "train.max_epochs=6",
    "train.patience=10",
    "train.rollout_steps=10",
]


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def world(taichi):
    from qgmg.sim.tree import make_tree
    from qgmg.sim.world import World

    cfg = config.preset("tiny", LEARN)
    tree = make_tree(cfg.tree)
    return cfg, tree, make_resolution(tree, cfg.graph), World(tree, cfg.sim, batch=32)


@pytest.fixture(scope="module")
def small_shard(world):
    cfg, tree, res, w = world
    return collect_interactions(w, res, cfg, np.random.default_rng(1), 40)


def test_shard_layout_and_counts(world, small_shard):
    cfg, tree, res, w = world
    s = small_shard
    n, t = check_shard(s)
    assert t == 16 and n + int(s["n_unstable"]) + int(s["n_no_start"]) == 40 and n > 20
    np.testing.assert_array_equal(s["particles"], res.candidates())
    assert np.abs(s["actions"]).max() <= cfg.sim.max_action + 1e-9
    assert set(np.unique(s["omega"])) <= {0, 1} and s["omega"].shape == (n, t, 8)
    # the capsule moved by exactly the logged (clipped) actions
    np.testing.assert_allclose(np.diff(s["ee_pos"], axis=1), s["actions"], atol=1e-5)
    # trajectories start from rest, and the tree really is pushed
    np.testing.assert_array_equal(
        s["pos"][:, 0], np.broadcast_to(tree.rest[s["particles"]], s["pos"][:, 0].shape)
    )
    assert np.linalg.norm(s["pos"][:, -1] - s["pos"][:, 0], axis=-1).max() > 0.01
    bad = dict(s)
    del bad["omega"]
    with pytest.raises(ValueError, match="missing"):
        check_shard(bad)


def test_pushes_start_clear_of_the_tree(world):
    from qgmg.sim.capsule import capsule_distance

    cfg, tree, res, w = world
    rng = np.random.default_rng(0)
    axis = np.array([1.0, 0.0, 0.0])
    for _ in range(20):
        push = sample_push(tree, cfg.sim, cfg.push.interactions, 16, rng)
        start, acts = push.start, push.actions
        clear = capsule_distance(
            tree.rest.astype(np.float64), start, axis, cfg.sim.capsule_half_length
        )
        assert clear.min() >= cfg.sim.capsule_radius + cfg.push.interactions.clearance - 1e-6
        assert acts.shape == (16, 3) and np.abs(acts).max() <= cfg.sim.max_action
    om = random_omegas(rng, 2000, 8)
    counts = om.sum(1)
    assert counts.min() == 0 and counts.max() == 8  # every resolution, minimal to full


def test_training_rows_equal_buildgraph_of_the_true_state(world):
    # The trainer reads graphs from stored trajectories; the planner builds them from States.
    # Both must give the same features and the stored next step the same target.
    cfg, tree, res, w = world
    rng = np.random.default_rng(7)
    shard = collect_interactions(w, res, cfg, np.random.default_rng(7), 4)
    steps = cfg.interactions.steps_per_trajectory
    plans = [sample_push(tree, cfg.sim, cfg.push.interactions, steps, rng) for _ in range(4)]
    w.reset(np.stack([p.start for p in plans] + [plans[0].start] * 28))
    acts = np.zeros((32, 16, 3), np.float32)
    acts[:4] = np.stack([p.actions for p in plans])
    states = [w.get_state()]
    for t in range(16):
        w.step(acts[:, t])
        states.append(w.get_state())
    data = InteractionSet.from_shards([shard], tree.n_particles, 5, cfg.sim.dt)
    tr = DynamicsTask(data, tree, cfg)
    env = [i for i in range(4) if np.allclose(np.clip(acts[i], -0.02, 0.02), data.actions[0])][0]
    for t in (0, 5, 15):
        om = data.omega[0, t]
        g = tr.builder.build(states[t].select(env), om, action=data.actions[0, t][None])
        g2, acc, free = tr.graph(np.array([[0, t]]))
        torch.testing.assert_close(g2.nodes, g.nodes, atol=1e-6, rtol=1e-5)
        torch.testing.assert_close(g2.edges, g.edges, atol=1e-6, rtol=1e-5)
        parts = g.particles[:-1].numpy()
        s0, s1 = states[t], states[t + 1]
        a = s1.pos[env, parts] - s0.pos[env, parts] - s0.vel_hist[env, parts, 0] * cfg.sim.dt
        np.testing.assert_allclose(acc[:-1].numpy(), a, atol=1e-6)


def test_random_walk_noise_statistics():
    rng = np.random.default_rng(0)
    vel = torch.zeros(20000, 5, 3)
    free = torch.ones(20000, dtype=torch.bool)
    free[:100] = False
    nv, nx = random_walk_noise(rng, vel, free, 1e-3)
    assert (nv[:100] == 0).all() and (nx[:100] == 0).all()
    # the newest frame accumulates every increment: std = noise_std; the oldest only its own
    np.testing.assert_allclose(nv[100:, 0].std().item(), 1e-3, rtol=0.03)
    np.testing.assert_allclose(nv[100:, 4].std().item(), 1e-3 / np.sqrt(5), rtol=0.03)
    torch.testing.assert_close(nx, nv.sum(1))


def test_train_resumes_stops_early_and_draws(world, small_shard, tmp_path):
    cfg, tree, res, w = world
    quick = config.override(
        cfg, ["train.max_epochs=2", "train.batch_graphs=32", "train.rollout_steps=4"]
    )
    first = fit_dynamics([small_shard], tree, quick, tmp_path, progress=False)
    assert first.epochs == 2 and len(first.history) == 2
    assert len(first.epoch_seconds) == 2 and all(t > 0 for t in first.epoch_seconds)
    assert first.best_path.exists() and first.last_path.exists()
    assert first.best_epoch in (1, 2) and first.history[0]["epoch"] == 1
    for png in (first.loss_png, first.pictures["rollout"]):
        assert png.exists() and png.stat().st_size > 10_000
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert len(metrics["error_model"]) == 4 and metrics["one_step_error_constant_velocity"] > 0
    # resume: two more epochs continue the same history
    more = config.override(quick, ["train.max_epochs=4"])
    second = fit_dynamics(lambda: [small_shard], tree, more, tmp_path, progress=False)
    assert second.epochs == 4 and second.history[:2] == first.history
    assert len(second.epoch_seconds) == 2  # this call's epochs only
    # early stopping: no epoch can improve by half, so it stops after `patience` epochs
    stop = config.override(
        quick, ["train.max_epochs=10", "train.patience=2", "train.min_improvement=0.5"]
    )
    third = fit_dynamics([small_shard], tree, stop, tmp_path / "stop", progress=False)
    assert third.stopped_early and third.epochs == 3 and third.best_epoch == 1
    bad = dict(small_shard, particles=small_shard["particles"][::-1].copy())
    with pytest.raises(ValueError, match="different particles"):
        fit_dynamics([small_shard, bad], tree, quick, tmp_path / "bad", progress=False)


def test_a_retrain_writes_the_same_files_byte_for_byte(world, small_shard, tmp_path):
    # The stage's identity digests these files: a retrain that reproduces the model must leave
    # what follows it valid (no wall time or other measurement may reach them). The retrain is
    # given the normaliser stats computed beforehand and read back from JSON (as a run's
    # stats.json holds them): it must train the very same model as computing them does.
    cfg, tree, res, w = world
    quick = config.override(
        cfg, ["train.max_epochs=2", "train.batch_graphs=32", "train.rollout_steps=2"]
    )

    def digests(out: Path, **kw) -> dict[str, str]:
        fit_dynamics([small_shard], tree, quick, out, progress=False, **kw)
        files = sorted(p for p in out.rglob("*") if p.is_file())
        return {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}

    first = digests(tmp_path / "a")
    assert {"best.pt", "last.pt", "loss.png"} <= set(first)
    (tmp_path / "stats.json").write_text(json.dumps(dynamics_stats([small_shard], tree, quick)))
    stored = json.loads((tmp_path / "stats.json").read_text())
    assert digests(tmp_path / "b", stats=stored) == first


def test_precomputed_stats_are_the_trainers_and_bad_ones_are_refused(world, small_shard, tmp_path):
    cfg, tree, res, w = world
    torch.manual_seed(123)
    before = torch.random.get_rng_state()
    stats = dynamics_stats(lambda: [small_shard], tree, cfg)
    assert torch.equal(torch.random.get_rng_state(), before)  # the global draws are untouched
    data = InteractionSet.from_shards([small_shard], tree.n_particles, 5, cfg.sim.dt)
    task = DynamicsTask(data, tree, cfg)
    task.start()  # a fresh run computes them: the same numbers installed
    given = DynamicsTask(data, tree, cfg, stats=json.loads(json.dumps(stats)))
    given.start()
    for k, v in task.module.state_dict().items():
        assert torch.equal(given.module.state_dict()[k], v), k
    assert torch.equal(task.module.node_norm.mean, torch.tensor(stats["node"]["mean"]).float())
    short = dict(stats, edge={"mean": stats["edge"]["mean"][:-1], "std": stats["edge"]["std"]})
    with pytest.raises(ValueError, match="edge.mean must be a list of"):
        fit_dynamics([small_shard], tree, cfg, tmp_path / "bad", progress=False, stats=short)
    assert not (tmp_path / "bad").exists() or not any((tmp_path / "bad").iterdir())


def test_resume_refuses_another_config_or_other_data(world, small_shard, tmp_path):
    cfg, tree, res, w = world
    quick = config.override(
        cfg, ["train.max_epochs=1", "train.batch_graphs=32", "train.rollout_steps=2"]
    )
    fit_dynamics([small_shard], tree, quick, tmp_path, progress=False)
    before = (tmp_path / "last.pt").read_bytes()
    # Another network, loss or seed would continue someone else's run: refused, naming the key.
    for item, match in (
        ("model.latent=16", "model.latent=32, not 16"),
        ("train.loss=l2", "train.loss='norm', not 'l2'"),
        ("graph.knn_k=5", "graph.knn_k=4, not 5"),
        ("seed=3", "seed 0, not 3"),
    ):
        with pytest.raises(ValueError, match=match):
            fit_dynamics(
                [small_shard], tree, config.override(quick, [item]), tmp_path, progress=False
            )
    other = dict(small_shard, actions=small_shard["actions"] * 0.5)
    with pytest.raises(ValueError, match="other examples"):
        fit_dynamics([other], tree, quick, tmp_path, progress=False)
    assert (tmp_path / "last.pt").read_bytes() == before  # nothing was touched
    # How long to train (and how inference runs) may change on a resume.
    longer = config.override(quick, ["train.max_epochs=2", "train.patience=9", "model.bf16=false"])
    again = fit_dynamics([small_shard], tree, longer, tmp_path, progress=False)
    assert again.resumed and again.epochs == 2


def test_loss_picture_plots_the_history_it_was_given(tmp_path):
    from qgmg.models.training import loss_figure, plot_losses

    history = [
        {"epoch": 1, "train_loss": 0.9, "val_loss": 0.8},
        {"epoch": 2, "train_loss": 0.5, "val_loss": 0.3},
        {"epoch": 3, "train_loss": 0.4, "val_loss": 0.35},
    ]
    fig = loss_figure(history, "my loss", "dynamics")
    ax = fig.axes[0]
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    np.testing.assert_array_equal(lines["train"].get_xdata(), [1, 2, 3])
    np.testing.assert_array_equal(lines["train"].get_ydata(), [0.9, 0.5, 0.4])
    np.testing.assert_array_equal(lines["validation (held out)"].get_ydata(), [0.8, 0.3, 0.35])
    assert lines["best (epoch 2)"].get_xdata()[0] == 2  # the best validation epoch is marked
    assert ax.get_ylabel() == "my loss" and ax.get_yscale() == "log"
    # Nothing held out: only the training curve, no best-epoch marker.
    no_val = [dict(h, val_loss=float("nan")) for h in history]
    labels = [ln.get_label() for ln in loss_figure(no_val, "l", "t").axes[0].get_lines()]
    assert labels == ["train"]
    out = plot_losses(history, tmp_path / "loss.png", "my loss", "dynamics")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_training_on_cuda_matches_cpu(world, small_shard, tmp_path):
    cfg, tree, res, w = world
    quick = config.override(
        cfg, ["train.max_epochs=2", "train.batch_graphs=32", "train.rollout_steps=2"]
    )
    cpu = fit_dynamics([small_shard], tree, quick, tmp_path / "cpu", progress=False)
    gpu = fit_dynamics([small_shard], tree, quick, tmp_path / "gpu", device="cuda", progress=False)
    assert next(gpu.model.parameters()).device.type == "cuda"
    for a, b in zip(cpu.history, gpu.history, strict=True):
        assert b["train_loss"] == pytest.approx(a["train_loss"], rel=1e-3)
        assert b["val_loss"] == pytest.approx(a["val_loss"], rel=1e-3)


@pytest.mark.slow
def test_trained_model_beats_constant_velocity(world, tmp_path):
    # ~65 s on one thread: 800 random pushes on the tiny tree (14 s), 6 epochs (51 s). Measured
    # with the wooden tree: one step 0.62x and 10 steps 0.61x the constant-velocity error.
    cfg, tree, res, w = world
    shard = collect_interactions(w, res, cfg, np.random.default_rng(0), 800)
    result = fit_dynamics([shard], tree, cfg, tmp_path, progress=False)
    m = result.metrics
    assert m["held_out_trajectories"] >= 50
    # one step over every held-out sample, and 10-step rollouts from random held-out steps
    assert m["one_step_error_model"] <= 0.7 * m["one_step_error_constant_velocity"], m
    assert m["error_model"][-1] <= 0.7 * m["error_constant_velocity"][-1], m


@pytest.mark.parametrize("group", [1, 3])
def test_omega_batches_cover_every_sample_once_in_groups_of_one_omega(group):
    ids = np.random.default_rng(0).integers(0, 7, 200)
    batches = omega_batches(ids, group, 4, np.random.default_rng(1))
    flat = np.concatenate(batches)
    assert sorted(flat.tolist()) == list(range(200))  # every sample exactly once
    assert all(len(b) <= 4 * group for b in batches)
    if group > 1:  # a batch holds at most 4 distinct ω: its groups each share one
        assert all(len(set(ids[b].tolist())) <= 4 for b in batches)
        assert sum(len(set(ids[b].tolist())) for b in batches) < len(batches) * 4 * group
    again = omega_batches(ids, group, 4, np.random.default_rng(1))
    assert all((x == y).all() for x, y in zip(batches, again, strict=True))  # seeded
