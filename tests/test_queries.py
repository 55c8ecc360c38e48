"""Planning queries: cut-offs, replay, determinism, drops and labels."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from qgmg import config
from qgmg.queries import (
    contact_omega,
    plan_trajectory,
    query_class,
    sample_queries,
    sample_trajectory_queries,
)
from qgmg.sim.capsule import capsule_distance

SEED = 3


@pytest.fixture(scope="module")
def cfg() -> config.Config:
    return config.preset("tiny")


@pytest.fixture(scope="module")
def tree(cfg):
    from qgmg.sim.tree import make_tree

    return make_tree(cfg.tree)


@pytest.fixture(scope="module")
def world2(taichi, tree, cfg):
    from qgmg.sim.world import World

    return World(tree, cfg.sim, batch=2)


@pytest.fixture(scope="module")
def world1(taichi, tree, cfg):
    from qgmg.sim.world import World

    return World(tree, cfg.sim, batch=1)


@pytest.fixture(scope="module")
def sample(world2, cfg):
    return sample_queries(world2, cfg, SEED, [0, 1, 2])


def test_queries_are_well_formed(sample, cfg, tree):
    q_cfg = cfg.queries
    assert sample.n_trajectories == 3 and sample.queries
    kept = sample.n_trajectories - sample.n_unstable - sample.n_no_start
    assert len(sample.queries) + sample.n_still == kept * q_cfg.queries_per_trajectory
    axis = np.array([1.0, 0.0, 0.0])
    for q in sample.queries:
        assert q_cfg.t_window_min <= q.t_window <= q_cfg.t_window_max
        assert q.actions.shape == (q.t_window, 3) and q.actions.dtype == np.float32
        assert np.abs(q.actions).max() <= cfg.sim.max_action
        assert q.query_id == f"train-{q.trajectory_id}-{q.t_window}" and q.split == "train"
        assert len(q.s1) == 1 and len(q.sg) == 1
        # s1 is trajectory step 0: the tree at rest, the capsule clear of every particle.
        np.testing.assert_array_equal(q.s1.pos[0], tree.rest)
        assert not q.s1.vel.any() and not q.s1.ee_hist.any()
        clear = capsule_distance(
            q.s1.pos[0].astype(np.float64), q.s1.ee_pos[0], axis, cfg.sim.capsule_half_length
        )
        assert clear.min() > cfg.sim.capsule_radius
        moved = np.linalg.norm(q.sg.pos[0] - q.s1.pos[0], axis=1)
        assert moved.max() > cfg.plan.delta
        assert q.label == "-".join(map(str, q.query_class)) and q.query_class
        assert list(q.query_class) == sorted(q.query_class)
    per_traj = {}
    for q in sample.queries:
        per_traj.setdefault(q.trajectory_id, []).append(q.t_window)
    assert all(len(set(w)) == len(w) for w in per_traj.values())


def test_goal_is_the_replay_of_the_actions(sample, world1, world2):
    for q in sample.queries:
        world1.set_state(q.s1)
        for a in q.actions:
            world1.step(a[None])
        got = world1.get_state()
        np.testing.assert_array_equal(got.pos, q.sg.pos)
        np.testing.assert_array_equal(got.ee_pos, q.sg.ee_pos)
        np.testing.assert_array_equal(got.vel_hist, q.sg.vel_hist)
    # ... and in a batched world, beside another env doing something else.
    q = sample.queries[-1]
    world2.set_state(type(q.s1).concat([q.s1, sample.queries[0].s1]))
    for a in q.actions:
        world2.step(np.stack([a, -a]))
    np.testing.assert_array_equal(world2.get_state().pos[:1], q.sg.pos)


def test_deterministic_and_independent_of_batching(sample, world1, world2, cfg):
    again = sample_queries(world2, cfg, SEED, [0, 1, 2])
    alone = sample_trajectory_queries(world1, cfg, SEED, 2)
    assert [q.query_id for q in again.queries] == [q.query_id for q in sample.queries]
    for a, b in zip(again.queries, sample.queries, strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.sg.pos, b.sg.pos)
    from_batch = [q for q in sample.queries if q.trajectory_id == 2]
    assert [q.query_id for q in alone.queries] == [q.query_id for q in from_batch]
    for a, b in zip(alone.queries, from_batch, strict=True):
        np.testing.assert_array_equal(a.sg.pos, b.sg.pos)
    a, b = (plan_trajectory(world1.tree, cfg, s, 2) for s in (SEED, SEED + 1))
    assert not np.array_equal(a.start, b.start) and not np.array_equal(a.actions, b.actions)


def test_the_three_streams_draw_different_trajectories_whatever_the_counts(world1, cfg):
    from qgmg.queries import STREAMS, stream_size, trajectory_of

    plans = {s: plan_trajectory(world1.tree, cfg, SEED, 1, s) for s in STREAMS}
    for s, t in [("train", "validation"), ("train", "test"), ("validation", "test")]:
        assert not np.array_equal(plans[s].actions, plans[t].actions), (s, t)
    # Trajectory i of a stream is the same whatever any stream's count is.
    more = config.override(
        cfg, {"queries.n_train_trajectories": 40, "queries.n_test_trajectories": 9}
    )
    again = plan_trajectory(world1.tree, more, SEED, 1, "test")
    np.testing.assert_array_equal(again.actions, plans["test"].actions)
    assert stream_size(more, "test") == 9 and stream_size(more, "validation") == 1
    test = sample_trajectory_queries(world1, cfg, SEED, 1, "test")
    assert all(q.query_id.startswith("test-1-") and q.split == "test" for q in test.queries)
    assert {trajectory_of(q.query_id) for q in test.queries} <= {"test-1"}
    assert trajectory_of("12-17") == "12"  # a query id of a run from before the streams
    with pytest.raises(ValueError, match="expected one of train, validation, test"):
        plan_trajectory(world1.tree, cfg, SEED, 1, "holdout")


def test_still_goals_are_dropped_and_counted(world1, cfg):
    # A capsule that starts far off and never travels far enough never touches the tree.
    still_cfg = config.override(
        cfg,
        {
            "push.queries.gap_min": 0.3,
            "push.queries.gap_max": 0.3,
            "push.queries.clearance": 0.15,
            "push.queries.approach_speed": 0.01,
            "push.queries.depth_min": 0.0,
            "push.queries.depth_max": 0.0,
        },
    )
    out = sample_queries(world1, still_cfg, SEED, [0, 1])
    assert out.queries == [] and out.n_still == 2 * cfg.queries.queries_per_trajectory


def test_unstable_trajectories_are_dropped_and_counted(taichi, tree, cfg):
    from qgmg.sim.world import World

    # Any motion faster than 1 mm/s counts as unstable: every pushed trajectory is dropped.
    touchy = config.override(cfg, {"sim.unstable_speed": 0.1, "push.queries.depth_min": 0.2})
    world = World(tree, touchy.sim, batch=2)
    out = sample_queries(world, touchy, SEED, [0, 1])
    assert out.n_unstable == 2 and out.queries == []


def test_no_clear_start_is_counted(cfg):
    # Every free particle is underground: no capsule pose can reach one from above the ground.
    fake = SimpleNamespace(
        rest=np.array([[0, 0, 0.0], [0, 0, -1.0], [0.1, 0, -1.0]], np.float32),
        pinned=np.array([True, False, False]),
    )
    assert plan_trajectory(fake, cfg, SEED, 0) is None
    with pytest.raises(ValueError, match="no free"):
        plan_trajectory(SimpleNamespace(rest=fake.rest, pinned=np.ones(3, bool)), cfg, SEED, 0)


def test_query_class_picks_the_segments_that_move_most():
    seg = np.array([0, 0, 1, 1, 2, 2, 3])
    s1 = np.zeros((7, 3))
    sg = s1.copy()
    sg[2:4, 0] = 0.10  # segment 1 moves 10 cm
    sg[4, 0] = 0.12  # segment 2: mean 6 cm
    sg[6, 0] = 0.04  # segment 3: 4 cm, below half of the largest
    assert query_class(s1, sg, seg, 5, 0.5) == ((1, 2), "1-2")
    assert query_class(s1, sg, seg, 5, 1.0) == ((1,), "1")
    assert query_class(s1, s1, seg, 5, 0.5) == ((), "")
    with pytest.raises(ValueError, match="labels"):
        query_class(s1, sg, seg[:3], 5, 0.5)


def test_contact_baseline_keeps_the_segment_the_capsule_starts_beside(tree, cfg):
    axis = np.array([1.0, 0.0, 0.0])  # the tiny preset's capsule lies along x
    assert cfg.sim.capsule_axis == "x"
    rng = np.random.default_rng(0)
    for k in range(tree.n_segments):
        p = rng.choice(np.flatnonzero(tree.segment == k))
        # The capsule's axis 1 mm from particle p, approached from where no other particle is.
        away = tree.rest[p] - tree.rest.mean(0)
        away[0] = 0.0
        away /= np.linalg.norm(away)
        ee = tree.rest[p] + 0.001 * away
        assert capsule_distance(tree.rest, ee, axis, cfg.sim.capsule_half_length).argmin() == p
        omega = contact_omega(tree, cfg, tree.rest, ee)
        assert omega.dtype == np.int8 and omega.tolist() == [int(j == k) for j in range(8)]
    with pytest.raises(ValueError, match=r"\(P, 3\) with P = "):
        contact_omega(tree, cfg, tree.rest[:-1], tree.rest[0])


def test_a_trajectory_that_yields_no_queries_is_an_empty_shard(world2, cfg, tmp_path):
    from qgmg import records
    from qgmg.store import Run

    run = Run.create(str(tmp_path / "run"), config.to_dict(cfg), seed=SEED)
    rows, arrays = records.query_shard([], "q00007", 0, cfg.plan.delta, world2.get_state())
    assert rows == [] and arrays["s1_pos"].shape == (0, world2.n_particles, 3)
    run.write_arrays("queries", "q00007", arrays)
    run.write_rows("queries", "q00007", rows)
    assert run.committed("queries") == {"q00007"}  # done: a rerun does not retry it
    assert run.read_table("queries").num_rows == 0


def test_a_splits_query_ids_come_by_trajectory_then_cut_off(tmp_path, cfg):
    from store_helpers import sample_arrays, sample_rows

    from qgmg.queries import query_id, query_ids
    from qgmg.store import Run

    run = Run.create(str(tmp_path / "run"), config.to_dict(cfg), seed=SEED)
    # Written out of order; trajectory 10 sorts after 2 (by number, not by the id's text).
    keys = [("train", 2, 9), ("test", 0, 4), ("train", 10, 1), ("train", 0, 12), ("train", 2, 3)]
    rows = sample_rows("queries", len(keys), run.dims)
    for i, (r, (split, t, w)) in enumerate(zip(rows, keys, strict=True)):
        r.update(query_id=query_id(split, t, w), split=split, trajectory_id=t, t_window=w)
        r.update(array_shard="a0", array_index=i)
    arrays = sample_arrays("queries", run.dims, n=len(keys))
    arrays["action_len"][:] = [w for _s, _t, w in keys]
    run.write_arrays("queries", "a0", arrays)
    run.write_rows("queries", "a0", rows)
    assert query_ids(run, "train") == ["train-0-12", "train-2-3", "train-2-9", "train-10-1"]
    assert query_ids(run, "test") == ["test-0-4"]
