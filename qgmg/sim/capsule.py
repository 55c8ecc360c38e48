"""The capsule end-effector's geometry: its axis, distances to it, and where to start a push.

The world keeps the capsule's orientation fixed along one coordinate axis, so a capsule is its
centre, that axis, a half length and a radius. The world, the planners, the graph builder and the
query and interaction samplers all measure it with these functions.
"""

from __future__ import annotations

import numpy as np

AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


def axis_vector(name: str) -> np.ndarray:
    """The unit (3,) float64 vector of a capsule axis named ``x``, ``y`` or ``z``."""
    if name not in AXES:
        raise ValueError(f"capsule axis {name!r}: expected one of {', '.join(AXES)}")
    return np.array(AXES[name], dtype=np.float64)


def capsule_distance(
    points: np.ndarray, centre: np.ndarray, axis: np.ndarray, half_length: float
) -> np.ndarray:
    """Distance of each point (..., 3) to the axis segment ``centre ± half_length * axis``
    (subtract the radius for the distance to the capsule's surface)."""
    d = np.asarray(points, dtype=np.float64) - np.asarray(centre, dtype=np.float64)
    u = np.asarray(axis, dtype=np.float64)
    t = np.clip(d @ u, -half_length, half_length)
    return np.linalg.norm(d - t[..., None] * u, axis=-1)


def nearest_particle(points: np.ndarray, centre: np.ndarray, axis_name: str, half: float) -> int:
    """Index of the point (P, 3) nearest the axis of a capsule centred at ``centre`` along the
    axis named ``axis_name``: the particle the capsule meets first (the ``contact`` segment's)."""
    c = np.asarray(centre, np.float64).reshape(3)
    return int(np.argmin(capsule_distance(points, c, axis_vector(axis_name), float(half))))


def standoff(direction: np.ndarray, axis: np.ndarray, half: float, reach: float) -> float:
    """L >= 0 such that a capsule centred at p - L * direction has its axis ``reach`` from p.

    The distance from p to the axis segment grows monotonically with L; with a = |d . u| and
    w^2 = 1 - a^2 it is L w while L a <= half, else sqrt(L^2 w^2 + (L a - half)^2).
    """
    a = abs(float(direction @ axis))
    w2 = max(1.0 - a * a, 0.0)
    if w2 > 0 and reach * a <= half * np.sqrt(w2):
        return reach / np.sqrt(w2)
    return a * half + float(np.sqrt(max(reach * reach - half * half * w2, 0.0)))


def lowest_z(centre: np.ndarray, axis: np.ndarray, half: float, radius: float) -> float:
    """Height of the capsule's lowest point (below 0 it is under the ground)."""
    return float(centre[2] - half * abs(axis[2]) - radius)


def unit(v: np.ndarray) -> np.ndarray:
    """``v`` scaled to length 1."""
    return v / np.linalg.norm(v)


def turn(direction: np.ndarray, max_deg: float, rng: np.random.Generator) -> np.ndarray:
    """``direction`` turned by an angle ~ U[0, max_deg] toward a uniformly random perpendicular."""
    ref = rng.standard_normal(3)
    perp = ref - (ref @ direction) * direction
    norm = np.linalg.norm(perp)
    if norm < 1e-9:
        return direction
    ang = np.deg2rad(rng.uniform(0.0, max_deg))
    return unit(np.cos(ang) * direction + np.sin(ang) * perp / norm)
