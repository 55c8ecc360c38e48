"""Task cost (eq. 1-2), planning cost c_plan (masked chamfer) and the trajectory discount."""

import numpy as np
import pytest
import torch

from qgmg.planning.cost import (
    c_plan,
    discount_weights,
    moved_mask,
    task_cost,
    trajectory_cost,
    vertex_goal_mask,
)


def _points(rng: np.random.Generator, *shape: int) -> np.ndarray:
    return rng.normal(scale=0.3, size=(*shape, 3)).astype(np.float32)


def test_moved_mask_thresholds_per_particle():
    s1 = np.zeros((4, 3), np.float32)
    sg = s1.copy()
    sg[1, 0] = 0.02  # moved
    sg[2, 2] = 0.005  # below delta
    sg[3] = [0.006, 0.006, 0.006]  # norm 0.0104 > 0.01 although no axis is
    assert moved_mask(s1, sg, 0.01).tolist() == [False, True, False, True]


def test_moved_mask_rejects_still_query_and_bad_shapes():
    s1 = np.zeros((5, 3))
    with pytest.raises(ValueError, match="no particle moved"):
        moved_mask(s1, s1 + 0.001, 0.01)
    with pytest.raises(ValueError, match=r"\(P, 3\)"):
        moved_mask(s1, np.zeros((4, 3)), 0.01)


def test_task_cost_matches_brute_force_loop():
    rng = np.random.default_rng(0)
    pos, goal = _points(rng, 6, 50), _points(rng, 50)
    mask = rng.random(50) < 0.4
    got = task_cost(pos, goal, mask)
    assert got.shape == (6,)
    for b in range(6):
        total, n = 0.0, 0
        for i in range(50):
            if mask[i]:
                d = pos[b, i] - goal[i]
                total += float(np.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2))
                n += 1
        assert got[b] == pytest.approx(total / n, rel=1e-6)
    assert isinstance(task_cost(pos[0], goal, mask), float)
    assert task_cost(goal, goal, mask) == 0.0


def test_task_cost_rejects_empty_or_wrong_mask():
    pos = np.zeros((3, 3))
    with pytest.raises(ValueError, match="selects no particle"):
        task_cost(pos, pos, np.zeros(3, bool))
    with pytest.raises(ValueError, match="bool"):
        task_cost(pos, pos, np.ones(3, int))


def _chamfer_loop(x, mx, y, my) -> float:
    xs = [x[i] for i in range(len(x)) if mx[i]]
    ys = [y[j] for j in range(len(y)) if my[j]]
    a = sum(min(float(((p - q) ** 2).sum()) for q in ys) for p in xs)
    b = sum(min(float(((p - q) ** 2).sum()) for p in xs) for q in ys)
    return a + b


def test_c_plan_matches_paper_formula_by_loop_and_is_batched():
    rng = np.random.default_rng(1)
    x, y = _points(rng, 2, 3, 20), _points(rng, 15)
    mx, my = rng.random(20) < 0.6, rng.random(15) < 0.6
    got = c_plan(
        torch.from_numpy(x), torch.from_numpy(mx), torch.from_numpy(y), torch.from_numpy(my)
    )
    assert got.shape == (2, 3)
    for s in range(2):
        for t in range(3):
            assert float(got[s, t]) == pytest.approx(_chamfer_loop(x[s, t], mx, y, my), rel=1e-5)


def test_c_plan_symmetric_and_zero_at_identity():
    rng = np.random.default_rng(2)
    x, y = torch.from_numpy(_points(rng, 30)), torch.from_numpy(_points(rng, 30))
    m = torch.from_numpy(rng.random(30) < 0.5)
    assert float(c_plan(x, m, y, m)) == pytest.approx(float(c_plan(y, m, x, m)), rel=1e-6)
    assert float(c_plan(x, m, x, m)) == 0.0
    assert float(c_plan(x, m, y, m)) > 0.0


def test_c_plan_ignores_masked_out_points():
    rng = np.random.default_rng(3)
    x, y = torch.from_numpy(_points(rng, 12)), torch.from_numpy(_points(rng, 12))
    m = torch.ones(12, dtype=torch.bool)
    m[[2, 7]] = False
    base = float(c_plan(x, m, y, m))
    x2, y2 = x.clone(), y.clone()
    x2[2] += 5.0  # far off, but masked out on the vertex side
    y2[7] -= 5.0  # ... and on the goal side
    assert float(c_plan(x2, m, y2, m)) == pytest.approx(base, rel=1e-6)
    x2[3] += 5.0  # a masked-in vertex does count
    assert float(c_plan(x2, m, y2, m)) > base + 1.0


def test_c_plan_empty_masks():
    x = torch.zeros(4, 3)
    none, some = torch.zeros(4, dtype=torch.bool), torch.ones(4, dtype=torch.bool)
    assert float(c_plan(x, none, x, none)) == 0.0
    with pytest.raises(ValueError, match="both masks"):
        c_plan(x, some, x, none)
    with pytest.raises(ValueError, match="bool"):
        c_plan(x, torch.ones(4), x, some)


def test_collapsed_segment_is_its_single_vertex():
    """A segment collapsed to its representative: only that particle enters c_plan."""
    rng = np.random.default_rng(4)
    goal = _points(rng, 10)
    # segment a = particles 0..5 at full resolution; segment b = 6..9, collapsed to particle 8
    particles = np.array([0, 1, 2, 3, 4, 5, 8])
    moved = np.ones(10, bool)
    vmask = torch.from_numpy(vertex_goal_mask(moved, particles))
    assert vmask.shape == (7,)
    goal_v = torch.from_numpy(goal[particles])
    state = goal.copy()
    state[[6, 7, 9]] += 1.0  # non-representative particles of the collapsed segment move
    zv = torch.from_numpy(state[particles])
    assert float(c_plan(zv, vmask, goal_v, vmask)) == 0.0
    state[8] += 0.1  # the representative moves: cost 2 * 3 * 0.1^2 (both directions)
    zv = torch.from_numpy(state[particles])
    assert float(c_plan(zv, vmask, goal_v, vmask)) == pytest.approx(0.06, rel=1e-4)


def test_vertex_goal_mask_restricts_and_falls_back():
    moved = np.array([False, True, False, True, False])
    assert vertex_goal_mask(moved, np.array([1, 2, 4])).tolist() == [True, False, False]
    # no vertex particle moved: all vertices are goal points (documented fallback)
    assert vertex_goal_mask(moved, np.array([0, 2])).tolist() == [True, True]
    with pytest.raises(ValueError, match="indices"):
        vertex_goal_mask(moved, np.array([0, 5]))


def test_discount_weights_hand_computed():
    w = discount_weights(3, 0.5)
    assert w.tolist() == pytest.approx([4.0, 2.0, 1.0])  # 0.5^(1-3), 0.5^(2-3), 0.5^0
    assert float(discount_weights(32, 0.95)[0]) == pytest.approx(0.95**-31, rel=1e-6)
    with pytest.raises(ValueError, match="gamma"):
        discount_weights(3, 0.0)


def test_trajectory_cost_applies_discount():
    goal = torch.zeros(1, 3)
    m = torch.ones(1, dtype=torch.bool)
    pos = torch.zeros(2, 3, 1, 3)
    pos[0, :, 0, 0] = torch.tensor([1.0, 2.0, 3.0])  # c_plan per step: 2 * d^2 = 2, 8, 18
    pos[1, 2, 0, 0] = 1.0  # only the last step off: 2
    got = trajectory_cost(pos, m, goal, m, gamma=0.5)
    assert got.tolist() == pytest.approx([4 * 2 + 2 * 8 + 1 * 18, 2.0])
