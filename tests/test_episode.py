"""Closed-loop MPC episodes: the oracle dynamics, run_episode, the GNN path and show-episode."""

import argparse

import numpy as np
import pytest
import torch

from qgmg import config

# The tiny preset's plan (8 samples, horizon 4, 2/1 iterations) is sized for smoke tests; the
# closed-loop quality test plans a little harder and still runs ~2 s per episode on one thread.
PLAN = [
    "plan.demo_push_steps=8",
    "plan.episode_steps=12",
    "plan.samples=16",
    "plan.horizon=6",
    "plan.iters_first=3",
    "plan.iters_after=2",
    "plan.replan_every=3",
]


@pytest.fixture(scope="module")
def setup(taichi):
    from qgmg.graph import make_resolution
    from qgmg.planning.oracle import OracleDynamics
    from qgmg.sim.tree import make_tree
    from qgmg.sim.world import World

    cfg = config.preset("tiny", PLAN)
    tree = make_tree(cfg.tree)
    res = make_resolution(tree, cfg.graph)
    world = World(tree, cfg.sim, batch=1)
    oracle = OracleDynamics(tree, cfg.sim, res, cfg.plan.samples)
    return cfg, tree, res, world, oracle


def _full(tree) -> np.ndarray:
    return np.ones(tree.n_segments, dtype=np.int8)


def test_oracle_rollout_is_the_true_physics(setup):
    from qgmg.planning.push_query import sample_push_query

    cfg, tree, res, world, oracle = setup
    q = sample_push_query(world, cfg, seed=11)
    omega = np.array([1, 0] * (tree.n_segments // 2), dtype=np.int8)
    rng = np.random.default_rng(0)
    acts = rng.uniform(-0.02, 0.02, size=(cfg.plan.samples, 3, 3)).astype(np.float32)
    ro = oracle.rollout(q.s1, omega, torch.from_numpy(acts))
    assert ro.positions.shape == (cfg.plan.samples, 3, res.n_vertices(omega), 3)
    assert np.array_equal(ro.particles, res.vertices(omega))
    for s in (0, cfg.plan.samples - 1):  # env s of the batch = a single world stepping alone
        world.set_state(q.s1)
        for t in range(3):
            world.step(acts[s, t][None])
            truth = world.get_state().pos[0, ro.particles]
            assert np.array_equal(ro.positions[s, t].numpy(), truth)


def test_oracle_rejects_bad_input(setup):
    from qgmg.planning.push_query import sample_push_query

    cfg, tree, _, world, oracle = setup
    q = sample_push_query(world, cfg, seed=0)
    good = torch.zeros(cfg.plan.samples, 2, 3)
    with pytest.raises(ValueError, match="K"):
        oracle.rollout(q.s1, np.ones(tree.n_segments + 1, dtype=np.int8), good)
    with pytest.raises(ValueError, match="sequences"):
        oracle.rollout(q.s1, _full(tree), torch.zeros(cfg.plan.samples + 1, 2, 3))
    with pytest.raises(ValueError, match=r"\(S, H, 3\)"):
        oracle.rollout(q.s1, _full(tree), torch.zeros(cfg.plan.samples, 2))
    with pytest.raises(ValueError, match="NaN"):
        oracle.rollout(q.s1, _full(tree), torch.full((cfg.plan.samples, 2, 3), float("nan")))


def test_oracle_closed_loop_halves_the_cost_of_doing_nothing(setup):
    from qgmg.planning.episode import run_episode
    from qgmg.planning.push_query import sample_push_query

    cfg, tree, _, world, oracle = setup
    steps, every = cfg.plan.episode_steps, cfg.plan.replan_every
    ratios = []
    for seed in range(5):
        q = sample_push_query(world, cfg, seed=seed)
        r = run_episode(world, oracle, q.s1, q.goal, _full(tree), cfg.plan, seed=seed)
        assert not r.unstable
        assert r.actions.shape == (steps, 3)
        assert r.positions.shape == (steps + 1, tree.n_particles, 3)
        assert r.ee_path.shape == (steps + 1, 3) and r.cost_per_step.shape == (steps + 1,)
        assert np.array_equal(r.positions[0], q.s1.pos[0])
        assert np.abs(r.actions).max() <= cfg.sim.max_action + 1e-7
        # the capsule went where the executed actions say (they are within the bound)
        assert np.allclose(r.ee_path[-1] - r.ee_path[0], r.actions.sum(0), atol=1e-5)
        assert r.n_replans == steps // every
        assert r.mppi_iterations == cfg.plan.iters_first + (r.n_replans - 1) * cfg.plan.iters_after
        assert 0 < r.planning_s <= r.wall_s
        assert r.final_cost == pytest.approx(r.cost_per_step[-1])
        ratios.append(r.relative_cost)
    assert all(x <= 0.5 for x in ratios), ratios


def test_episode_deterministic_and_generator_counted(setup):
    from qgmg.planning.episode import run_episode
    from qgmg.planning.push_query import sample_push_query

    cfg, tree, _, world, oracle = setup
    short = config.override(cfg, ["plan.episode_steps=6"]).plan
    q = sample_push_query(world, cfg, seed=5)
    a = run_episode(world, oracle, q.s1, q.goal, _full(tree), short, seed=1)
    b = run_episode(world, oracle, q.s1, q.goal, _full(tree), short, seed=1)
    assert np.array_equal(a.actions, b.actions)
    assert np.array_equal(a.positions, b.positions)

    calls = []
    omega = np.array([1, 1, 0, 0, 1, 0, 1, 0], dtype=np.int8)[: tree.n_segments]

    def generator(state, goal):
        calls.append(len(state))
        return omega

    for resample, n_calls in ((False, 1), (True, 2)):
        plan = config.override(
            cfg, [f"plan.resample_omega={resample}", "plan.episode_steps=6"]
        ).plan
        calls.clear()
        r = run_episode(world, oracle, q.s1, q.goal, None, plan, seed=1, generator=generator)
        assert calls == [1] * n_calls  # sampled from the B=1 current true state
        assert (r.omegas == omega).all() and r.n_replans == 2
        assert 0 < r.generator_s <= r.planning_s


def test_run_episode_rejects_bad_arguments(setup):
    from qgmg.planning.episode import run_episode
    from qgmg.planning.push_query import sample_push_query

    cfg, tree, _, world, oracle = setup
    q = sample_push_query(world, cfg, seed=0)
    with pytest.raises(ValueError, match=rf"K={tree.n_segments}"):
        run_episode(world, oracle, q.s1, q.goal, np.ones(3, np.int8), cfg.plan, seed=0)
    with pytest.raises(ValueError, match="not both"):
        run_episode(world, oracle, q.s1, q.goal, None, cfg.plan, seed=0)
    with pytest.raises(ValueError, match="batch 1"):
        run_episode(oracle.world, oracle, q.s1, q.goal, _full(tree), cfg.plan, seed=0)
    with pytest.raises(ValueError, match="B=1"):
        run_episode(world, oracle, q.s1.repeat(2), q.goal, _full(tree), cfg.plan, seed=0)
    with pytest.raises(ValueError, match="no particle moved"):
        run_episode(world, oracle, q.s1, q.s1, _full(tree), cfg.plan, seed=0)


def test_gnn_closed_loop_runs_end_to_end(setup):
    """An untrained tiny GNN plans through the same interface (quality is not the point)."""
    from qgmg.models.dynamics import DynamicsModel
    from qgmg.models.gnn_dynamics import GNNDynamics
    from qgmg.planning.episode import run_episode
    from qgmg.planning.push_query import sample_push_query

    cfg, tree, res, world, _ = setup
    torch.manual_seed(0)
    model = DynamicsModel(cfg.model, cfg.graph, tree.n_segments, cfg.sim.velocity_history)
    gnn = GNNDynamics(model, res, cfg.sim, tree, device="cpu")
    plan = config.preset("tiny").plan
    q = sample_push_query(world, config.preset("tiny"), seed=2)
    for omega in (_full(tree), np.zeros(tree.n_segments, dtype=np.int8)):
        r = run_episode(world, gnn, q.s1, q.goal, omega, plan, seed=0)
        assert r.actions.shape == (plan.episode_steps, 3)
        assert np.isfinite(r.cost_per_step).all() and np.isfinite(r.actions).all()
        assert r.n_replans == 2 and r.planning_s > 0


def test_episode_picture_draws_the_episode_it_was_given(setup, tmp_path):
    from qgmg.graph import capsule_axis
    from qgmg.planning.cost import moved_mask
    from qgmg.planning.episode import run_episode
    from qgmg.planning.push_query import sample_push_query
    from qgmg.planning.viz import draw_episode, episode_figure

    cfg, tree, _, world, oracle = setup
    plan = config.override(cfg, ["plan.episode_steps=6"]).plan
    q = sample_push_query(world, cfg, seed=3)
    r = run_episode(world, oracle, q.s1, q.goal, _full(tree), plan, seed=0)
    goal = q.goal.pos[0]
    moved = moved_mask(q.s1.pos[0], goal, plan.delta)
    capsule = (capsule_axis(cfg.sim), cfg.sim.capsule_half_length, cfg.sim.capsule_radius)
    fig = episode_figure(r, goal, moved, replan_every=plan.replan_every, capsule=capsule)
    front, side, cost = fig.axes[:3]
    for ax, h in ((front, 0), (side, 1)):
        lines = {ln.get_label(): ln for ln in ax.get_lines()}
        path = lines["end-effector path"]
        np.testing.assert_array_equal(path.get_xdata(), r.ee_path[:, h])
        np.testing.assert_array_equal(path.get_ydata(), r.ee_path[:, 2])
        points = {c.get_label(): c.get_offsets() for c in ax.collections}
        np.testing.assert_allclose(points["goal $s_G$"], goal[moved][:, [h, 2]])
        np.testing.assert_allclose(points["reached $s_T$"], r.positions[-1][moved][:, [h, 2]])
        np.testing.assert_allclose(
            points["start $s_1$ (moved points)"], q.s1.pos[0][moved][:, [h, 2]]
        )
    lines = {ln.get_label(): ln for ln in cost.get_lines()}
    np.testing.assert_allclose(lines["MPC, eq. 2"].get_ydata(), r.cost_per_step * 100)
    np.testing.assert_array_equal(lines["MPC, eq. 2"].get_xdata(), np.arange(7))
    np.testing.assert_allclose(lines["doing nothing"].get_ydata(), [r.nothing_cost * 100] * 2)
    replans = [ln for ln in cost.get_lines() if ln.get_label().startswith("_")]
    assert [ln.get_xdata()[0] for ln in replans] == list(range(0, 6, plan.replan_every))
    out = draw_episode(r, goal, moved, tmp_path / "e.png", replan_every=plan.replan_every)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="goal_pos must be"):
        episode_figure(r, goal[:-1], moved[:-1], replan_every=plan.replan_every)


def test_show_episode_command_writes_a_picture(taichi, tmp_path, capsys):
    from qgmg.models.dynamics import DynamicsModel, save_dynamics
    from qgmg.planning import commands

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    commands.register(sub)
    out = tmp_path / "episode.png"
    argv = ["show-episode", "--preset", "tiny", "--seed", "1", "--out", str(out)]
    args = parser.parse_args([*argv, "--omega", "11110000"])
    assert args.func(args) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "final task cost" in capsys.readouterr().out

    cfg = config.preset("tiny")  # an untrained checkpoint is enough to drive the --model path
    k = cfg.tree.n_segments
    ckpt = save_dynamics(
        tmp_path / "m.pt", DynamicsModel(cfg.model, cfg.graph, k, cfg.sim.velocity_history), cfg
    )
    out.unlink()
    args = parser.parse_args([*argv, "--model", str(ckpt), "--omega", "0" * k])
    assert args.func(args) == 0
    assert out.exists() and "final task cost" in capsys.readouterr().out

    with pytest.raises(ValueError, match="8 digits"):
        commands.parse_omega("1111", 8)
    with pytest.raises(ValueError, match="--model"):
        commands.show_episode(parser.parse_args(["show-episode", "--dynamics", "gnn"]))


@pytest.mark.parametrize(
    "sampler", [[], ["plan.noise_beta=2", "plan.elites=2", "plan.noise_decay=0.8"]]
)
def test_lockstep_episodes_are_the_episodes_planned_alone(setup, sampler):
    """Four episodes of different queries, resolutions and noise run side by side (one world of
    batch 4, one GNN call per MPPI iteration over every episode's samples) give each episode
    exactly what it gives alone: the world steps its envs independently, every planner has its
    own generator, and the GNN keeps every graph apart (its kernels compute each row from that
    row, so here even the bits agree; the tolerance is for other kernels, where the order of a
    sum may depend on what else is in the batch)."""
    from qgmg.models.dynamics import DynamicsModel
    from qgmg.models.gnn_dynamics import GNNDynamics
    from qgmg.planning.episode import EpisodeSpec, run_episode, run_episodes
    from qgmg.planning.push_query import sample_push_query
    from qgmg.sim.world import World

    cfg, tree, res, world, _ = setup
    plan = config.preset("tiny", sampler).plan  # white MPPI, and the iCEM-style sampler
    torch.manual_seed(0)
    gnn = GNNDynamics(
        DynamicsModel(cfg.model, cfg.graph, tree.n_segments, cfg.sim.velocity_history),
        res,
        cfg.sim,
        tree,
    )
    k = tree.n_segments
    rng = np.random.default_rng(5)
    queries = [sample_push_query(world, config.preset("tiny"), seed=s) for s in (1, 2, 3, 4)]
    omegas = [np.ones(k, np.int8), np.zeros(k, np.int8), rng.integers(0, 2, k).astype(np.int8)]

    def pick(state, goal):  # a generator: omega from the start (its own per-episode state)
        return (np.arange(k) < 1 + int(state.ee_pos[0, 2] * 10) % k).astype(np.int8)

    specs = [
        EpisodeSpec(q.s1, q.goal, om, seed=10 + i)
        for i, (q, om) in enumerate(zip(queries[:3], omegas, strict=True))
    ]
    specs.append(EpisodeSpec(queries[3].s1, queries[3].goal, None, seed=13, generator=pick))
    together = run_episodes(World(tree, cfg.sim, batch=len(specs)), gnn, specs, plan)
    for sp, lock in zip(specs, together, strict=True):
        alone = run_episode(
            world, gnn, sp.s1, sp.goal, sp.omega, plan, seed=sp.seed, generator=sp.generator
        )
        assert lock.batch == len(specs) and alone.batch == 1
        assert np.array_equal(lock.omegas, alone.omegas)
        np.testing.assert_allclose(lock.actions, alone.actions, atol=1e-6)
        assert lock.final_cost == pytest.approx(alone.final_cost, abs=1e-6)
        assert lock.nothing_cost == pytest.approx(alone.nothing_cost, abs=1e-9)
    with pytest.raises(ValueError, match="batch"):
        run_episodes(world, gnn, specs, plan)
