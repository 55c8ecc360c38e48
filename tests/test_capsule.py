"""The capsule's geometry: axis names, distance to its axis segment, standoff and turns."""

from __future__ import annotations

import numpy as np
import pytest

from qgmg.sim.capsule import axis_vector, capsule_distance, lowest_z, standoff, turn


def test_axis_names_give_unit_vectors_and_unknown_names_are_refused():
    for name, k in (("x", 0), ("y", 1), ("z", 2)):
        assert np.array_equal(axis_vector(name), np.eye(3)[k])
    with pytest.raises(ValueError, match=r"capsule axis 'w': expected one of x, y, z"):
        axis_vector("w")


def test_distance_is_the_nearest_point_of_the_axis_segment():
    # Brute force: the minimum over a fine sampling of the segment, for points all around it.
    rng = np.random.default_rng(0)
    centre, half = np.array([0.1, -0.2, 0.3]), 0.15
    for name in ("x", "y", "z"):
        u = axis_vector(name)
        points = centre + rng.uniform(-0.4, 0.4, (300, 3))
        line = centre + np.linspace(-half, half, 20001)[:, None] * u
        brute = np.linalg.norm(points[:, None] - line[None], axis=-1).min(1)
        assert capsule_distance(points, centre, u, half) == pytest.approx(brute, abs=1e-5)
    # Any leading shape: (..., 3) points give (...) distances.
    assert capsule_distance(np.zeros((2, 4, 3)), centre, axis_vector("x"), half).shape == (2, 4)


def test_standoff_puts_the_target_at_the_requested_distance():
    rng = np.random.default_rng(0)
    axis = axis_vector("x")
    for _ in range(200):
        d = rng.standard_normal(3)
        d /= np.linalg.norm(d)
        reach = rng.uniform(0.05, 0.2)
        p = rng.standard_normal(3)
        length = standoff(d, axis, 0.15, reach)
        assert length >= 0
        dist = capsule_distance(p[None], p - length * d, axis, 0.15)[0]
        assert dist == pytest.approx(reach, rel=1e-9, abs=1e-12)


def test_lowest_point_counts_the_tilt_of_the_axis_and_the_radius():
    c = np.array([0.0, 0.0, 0.5])
    assert lowest_z(c, axis_vector("x"), 0.2, 0.05) == pytest.approx(0.45)
    assert lowest_z(c, axis_vector("z"), 0.2, 0.05) == pytest.approx(0.25)


def test_turns_stay_unit_and_within_the_angle():
    rng = np.random.default_rng(1)
    d = np.array([0.0, 0.6, 0.8])
    angles = []
    for _ in range(500):
        t = turn(d, 30.0, rng)
        assert np.linalg.norm(t) == pytest.approx(1.0)
        angles.append(np.degrees(np.arccos(np.clip(t @ d, -1, 1))))
    assert max(angles) <= 30.0 + 1e-6 and min(angles) < 3.0 and max(angles) > 27.0
    assert np.array_equal(turn(d, 0.0, rng), d / np.linalg.norm(d))
