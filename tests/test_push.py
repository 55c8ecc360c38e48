"""The one push sampler: what a push looks like, and each caller's draws kept by seed."""

from __future__ import annotations

import dataclasses
import hashlib
from types import SimpleNamespace

import numpy as np
import pytest

from qgmg import config
from qgmg.sim.capsule import axis_vector, capsule_distance, lowest_z
from qgmg.sim.push import sample_push


@pytest.fixture(scope="module")
def tiny() -> config.Config:
    return config.preset("tiny")


@pytest.fixture(scope="module")
def tree(tiny):
    from qgmg.sim.tree import make_tree

    return make_tree(tiny.tree)


def _digest(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def _push_cfg(**values) -> config.PushConfig:
    """A plain push (no noise, release or turn) with the given values."""
    return dataclasses.replace(config.PushesConfig().queries, end_above_ground=False, **values)


# --------------------------------------------------------------------------------------------
# Each caller's draws, pinned. The values were recorded from the previous implementation (three
# samplers: interactions.plan_push, queries.plan_trajectory, planning.push_query's own loop)
# before they became one; the same seed must give the same bits.
# --------------------------------------------------------------------------------------------

INTERACTIONS = {  # 4 pushes from default_rng(7), then the Generator's next uniform
    "tiny": ("b345c013dde18cbb", (0.04971873760223389, -0.30918386578559875), 0.6508074434222286),
    "local": ("93b2358d0e99be3f", (-0.0870547741651535, 0.00664014695212245), 0.9194633463053871),
}
QUERIES = {  # trajectories 0-3 of seed 3: (start, actions) digest, targets, cut-offs
    "tiny": ("d45a80fb389efda2", [129, 245, 204, 233], [(6, 8), (5, 8), (8, 9), (4, 6)]),
    "local": ("7418b344fa58cda2", [450, 451, 485, 582], [(11, 13), (10, 12), (17, 19), (12, 19)]),
}
DEMO = {  # tiny preset, seed: (target, tries, digest of s1's capsule position and the actions)
    0: (215, 1, "a5285a5b252bb002"),
    1: (110, 4, "e864ecd03533dd60"),
    2: (76, 2, "c9ca9d9c0fb3a213"),
    3: (76, 3, "756bc3a49ffdadf0"),
    4: (151, 3, "cf62636dc44e77ab"),
    5: (228, 7, "76bc2fff2a2dcd6a"),
}


@pytest.mark.parametrize("name", ["tiny", "local"])
def test_interaction_pushes_are_the_previous_draws(name):
    from qgmg.sim.tree import make_tree

    cfg = config.preset(name)
    tree = make_tree(cfg.tree)
    rng = np.random.default_rng(7)
    steps = cfg.interactions.steps_per_trajectory
    pushes = [sample_push(tree, cfg.sim, cfg.push.interactions, steps, rng) for _ in range(4)]
    digest, start_xy, after = INTERACTIONS[name]
    assert _digest(*[a for p in pushes for a in (p.start, p.actions)]) == digest
    assert tuple(float(x) for x in pushes[0].start[:2]) == start_xy
    assert rng.uniform() == after  # the stream is consumed exactly as before


@pytest.mark.parametrize("name", ["tiny", "local"])
def test_query_trajectories_are_the_previous_draws(name, monkeypatch):
    from qgmg import queries
    from qgmg.queries import plan_trajectory
    from qgmg.sim.tree import make_tree

    # The draws pinned here were made from the Generator of (seed, trajectory id), before the
    # three query streams seeded their own: given that Generator, a trajectory is what it was.
    old_rng = lambda seed, tid, stream="train": np.random.default_rng([seed, tid])  # noqa: E731
    monkeypatch.setattr(queries, "trajectory_rng", old_rng)
    cfg = config.preset(name)
    tree = make_tree(cfg.tree)
    plans = [plan_trajectory(tree, cfg, 3, t) for t in range(4)]
    digest, targets, windows = QUERIES[name]
    assert _digest(*[a for p in plans for a in (p.start, p.actions)]) == digest
    assert [p.target for p in plans] == targets
    assert [p.windows for p in plans] == windows


def test_demo_queries_are_the_previous_draws(taichi, tiny, tree):
    from qgmg.planning.push_query import sample_push_query
    from qgmg.sim.world import World

    world = World(tree, tiny.sim, batch=1)
    for seed, (target, tries, digest) in DEMO.items():
        q = sample_push_query(world, tiny, seed=seed)
        assert (q.target, q.tries, _digest(q.s1.ee_pos, q.actions)) == (target, tries, digest)
        assert q.actions.shape == (tiny.plan.demo_push_steps, 3)


def test_demo_query_budget_counts_every_draw(taichi, tiny, tree):
    from qgmg.planning.push_query import sample_push_query
    from qgmg.sim.world import World

    world = World(tree, tiny.sim, batch=1)
    # Seed 5 took 7 draws: with 6 it has none left; with 7 it is the same query.
    with pytest.raises(ValueError, match=r"in 6 tries \(seed 5\)"):
        sample_push_query(world, config.override(tiny, {"push.demo.max_tries": 6}), seed=5)
    q = sample_push_query(world, config.override(tiny, {"push.demo.max_tries": 7}), seed=5)
    assert (q.target, q.tries) == DEMO[5][:2]
    with pytest.raises(ValueError, match="batch 1"):
        sample_push_query(World(tree, tiny.sim, batch=2), tiny, seed=0)


# --------------------------------------------------------------------------------------------
# What a push is
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("use", ["interactions", "queries", "demo"])
def test_every_push_starts_clear_of_the_tree_above_the_ground(tiny, tree, use):
    cfg = getattr(tiny.push, use)
    sim = tiny.sim
    axis, half, radius = axis_vector(sim.capsule_axis), sim.capsule_half_length, sim.capsule_radius
    rest = tree.rest.astype(np.float64)
    rng = np.random.default_rng(0)
    for _ in range(30):
        p = sample_push(tree, sim, cfg, 12, rng)
        assert p.tries >= 1 and not tree.pinned[p.target]
        assert p.start.dtype == np.float32 and p.actions.dtype == np.float32
        assert p.actions.shape == (12, 3) and np.abs(p.actions).max() <= sim.max_action
        clear = capsule_distance(rest, p.start, axis, half).min()
        assert clear >= radius + cfg.clearance - 1e-6
        assert lowest_z(p.start, axis, half, radius) >= -1e-6
        # the target is gap_min..gap_max from the capsule's surface (float32 start: 1e-6)
        gap = capsule_distance(rest[p.target], p.start, axis, half) - radius
        assert cfg.gap_min - 1e-6 <= gap <= cfg.gap_max + 1e-6
        if cfg.end_above_ground:
            end = p.start.astype(np.float64) + p.actions.astype(np.float64).sum(0)
            assert lowest_z(end, axis, half, radius) >= -1e-6


def test_the_approach_closes_the_gap_then_the_push_turns_and_keeps_its_pace(tiny, tree):
    sim = tiny.sim
    axis, half, radius = axis_vector(sim.capsule_axis), sim.capsule_half_length, sim.capsule_radius
    # Across the axis the approach ends with the capsule's surface at the target.
    cfg = _push_cfg(across_axis=True, approach_speed=0.5, turn_deg=40.0, pace="speed")
    cfg = dataclasses.replace(cfg, speed_min=0.2, speed_max=0.9)
    rng = np.random.default_rng(1)
    for _ in range(20):
        p = sample_push(tree, sim, cfg, 20, rng)
        norms = np.linalg.norm(p.actions.astype(np.float64), axis=1)
        n_app = int(np.argmax(~np.isclose(p.actions, p.actions[0]).all(axis=1)))
        assert 1 <= n_app <= 10  # at most half the steps
        d = p.actions[0] / norms[0]
        assert abs(d @ axis) < 1e-6  # across the axis
        touch = p.start.astype(np.float64) + p.actions[:n_app].astype(np.float64).sum(0)
        dist = capsule_distance(tree.rest[p.target].astype(np.float64), touch, axis, half)
        assert dist == pytest.approx(radius, abs=1e-5)
        push = p.actions[n_app:]
        assert np.allclose(push, push[0])  # one direction at one pace
        angle = np.degrees(np.arccos(np.clip(push[0] @ d / norms[n_app], -1.0, 1.0)))
        assert angle <= 40.0 + 1e-3
        assert 0.2 * sim.max_action - 1e-7 <= norms[n_app] <= 0.9 * sim.max_action + 1e-7


def test_a_depth_pace_spreads_the_depth_over_the_push(tiny, tree):
    cfg = _push_cfg(pace="depth", depth_min=0.05, depth_max=0.1, turn_deg=0.0)
    rng = np.random.default_rng(2)
    for _ in range(10):
        p = sample_push(tree, tiny.sim, cfg, 20, rng)
        steps = np.linalg.norm(p.actions.astype(np.float64), axis=1)
        gap_steps = int(np.argmax(~np.isclose(p.actions, p.actions[0]).all(axis=1)))
        depth = steps[gap_steps:].sum()
        assert 0.05 - 1e-6 <= depth <= 0.1 + 1e-6
    # A depth beyond max_action per step is capped there (the step's length).
    deep = dataclasses.replace(cfg, depth_min=5.0, depth_max=5.0)
    p = sample_push(tree, tiny.sim, deep, 20, np.random.default_rng(2))
    assert np.linalg.norm(p.actions[-1]) == pytest.approx(tiny.sim.max_action, rel=1e-6)


def test_no_approach_pushes_from_the_first_step(tiny, tree):
    p = sample_push(tree, tiny.sim, tiny.push.demo, 8, np.random.default_rng(3))
    speed = tiny.push.demo.speed_min * tiny.sim.max_action
    assert np.allclose(p.actions, p.actions[0])
    assert np.linalg.norm(p.actions[0]) == pytest.approx(speed, rel=1e-6)


def test_a_release_backs_off_against_the_push(tiny, tree):
    cfg = _push_cfg(release_prob=1.0, release_after_min=0.5, turn_deg=0.0)
    rng = np.random.default_rng(4)
    for _ in range(10):
        p = sample_push(tree, tiny.sim, cfg, 20, rng)
        forward = p.actions[0] / np.linalg.norm(p.actions[0])
        along = p.actions.astype(np.float64) @ forward
        back = np.flatnonzero(along < 0)
        assert back.size and back[0] >= 10  # no earlier than half the steps
        assert (along[back[0] :] < 0).all() and (along[: back[0]] > 0).all()


def test_jitter_is_gaussian_around_the_plain_push(tiny, tree):
    plain = _push_cfg(turn_deg=0.0)
    noisy = dataclasses.replace(plain, noise=0.001)
    a = sample_push(tree, tiny.sim, plain, 400, np.random.default_rng(5))
    b = sample_push(tree, tiny.sim, noisy, 400, np.random.default_rng(5))
    assert a.target == b.target and np.array_equal(a.start, b.start)
    diff = (b.actions - a.actions).astype(np.float64)
    assert abs(diff.mean()) < 2e-4 and diff.std() == pytest.approx(0.001, rel=0.1)
    again = sample_push(tree, tiny.sim, noisy, 400, np.random.default_rng(5))
    assert np.array_equal(again.actions, b.actions)


def test_a_fixed_value_draws_nothing(tiny, tree):
    # Two fixed paces consume the same stream: every other draw of the push is the same.
    slow = _push_cfg(pace="speed", speed_min=0.3, speed_max=0.3, turn_deg=20.0)
    fast = dataclasses.replace(slow, speed_min=0.6, speed_max=0.6)
    ra, rb = np.random.default_rng(6), np.random.default_rng(6)
    a, b = sample_push(tree, tiny.sim, slow, 10, ra), sample_push(tree, tiny.sim, fast, 10, rb)
    assert a.target == b.target and np.array_equal(a.start, b.start)
    assert np.allclose(a.actions[-1] * 2, b.actions[-1], atol=1e-7)
    assert ra.uniform() == rb.uniform()
    # A drawn pace takes one more draw than a fixed one.
    drawn = dataclasses.replace(slow, speed_max=0.6)
    rc = np.random.default_rng(6)
    sample_push(tree, tiny.sim, drawn, 10, rc)
    assert rc.uniform() == ra.uniform()
    # No turn and a fixed pace: the push draws its target, its direction and its gap, no more.
    straight = dataclasses.replace(slow, turn_deg=0.0)
    rd, mine = np.random.default_rng(8), np.random.default_rng(8)
    assert sample_push(tree, tiny.sim, straight, 10, rd).tries == 1
    mine.choice(np.flatnonzero(~tree.pinned))
    mine.standard_normal(3)
    mine.uniform(straight.gap_min, straight.gap_max)
    assert rd.uniform() == mine.uniform()


def test_the_end_above_the_ground_is_asked_only_where_configured(tiny):
    # Low particles and 1 m pushes in every direction: many paths end under the ground.
    tree = SimpleNamespace(
        rest=np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.3], [0.0, 0.1, 0.3]], np.float32),
        pinned=np.array([True, False, False]),
    )
    sim = dataclasses.replace(tiny.sim, capsule_half_length=0.0)
    axis, radius = axis_vector(sim.capsule_axis), sim.capsule_radius
    deep = _push_cfg(pace="depth", depth_min=1.0, depth_max=1.0)

    def end_heights(cfg):
        rng = np.random.default_rng(7)
        pushes = [sample_push(tree, sim, cfg, 60, rng) for _ in range(20)]
        ends = [p.start + p.actions.astype(np.float64).sum(0) for p in pushes]
        return np.array([lowest_z(e, axis, 0.0, radius) for e in ends])

    assert (end_heights(deep) < 0).sum() >= 5
    assert (end_heights(dataclasses.replace(deep, end_above_ground=True)) >= -1e-6).all()


def test_no_clear_start_is_none_and_bad_input_is_refused(tiny):
    under = SimpleNamespace(
        rest=np.array([[0, 0, 0.0], [0, 0, -1.0], [0.1, 0, -1.0]], np.float32),
        pinned=np.array([True, False, False]),
    )
    assert sample_push(under, tiny.sim, tiny.push.queries, 10, np.random.default_rng(0)) is None
    pinned = SimpleNamespace(rest=under.rest, pinned=np.ones(3, bool))
    with pytest.raises(ValueError, match="no free"):
        sample_push(pinned, tiny.sim, tiny.push.queries, 10, np.random.default_rng(0))
    with pytest.raises(ValueError, match="steps must be >= 1, got 0"):
        sample_push(under, tiny.sim, tiny.push.queries, 0, np.random.default_rng(0))
