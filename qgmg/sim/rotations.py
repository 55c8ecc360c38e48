"""Unit quaternions (w, x, y, z) in numpy, over any leading shape: the numpy reference's and the
layout's rotations, written as the Taichi kernels write them (so both round alike)."""

from __future__ import annotations

import numpy as np


def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a b."""
    a0, a1, a2, a3 = np.moveaxis(a, -1, 0)
    b0, b1, b2, b3 = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
            a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
            a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
            a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0,
        ],
        -1,
    )


def qconj(q: np.ndarray) -> np.ndarray:
    """The inverse of a unit quaternion."""
    return q * np.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def rot_minus_eye(q: np.ndarray) -> np.ndarray:
    """R(q) - I, exactly zero at the identity (so the rest pose is reproduced bit for bit)."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([-2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), -2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), -2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def rotation(q: np.ndarray) -> np.ndarray:
    """R(q), (..., 3, 3)."""
    return rot_minus_eye(q) + np.eye(3, dtype=q.dtype)


def qlog(q: np.ndarray) -> np.ndarray:
    """The rotation vector (axis * angle) of q, taking the shorter way round."""
    w = q[..., 0:1]
    v = np.where(w < 0, -q[..., 1:], q[..., 1:])
    w = np.abs(w)
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    ang = 2.0 * np.arctan2(s, w)
    # angle / sin(angle / 2), with its limit 2 / w at small angles
    scale = np.where(s > 1e-7, ang / np.where(s > 1e-7, s, 1.0), 2.0 / np.maximum(w, 1e-30))
    return (scale * v).astype(q.dtype)


def qnormalize(q: np.ndarray) -> np.ndarray:
    """q / |q|."""
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def qturn_world(q: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """q turned by the small world-frame rotation vector theta: q + (0, theta / 2) q, normalised."""
    half = np.concatenate([np.zeros_like(theta[..., :1]), 0.5 * theta], -1)
    return qnormalize(q + qmul(half, q))


def from_matrix(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> unit quaternions with w >= 0 (Shepperd's branches)."""
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    tr = m00 + m11 + m22
    d21, d02, d10 = (
        m[..., 2, 1] - m[..., 1, 2],
        m[..., 0, 2] - m[..., 2, 0],
        m[..., 1, 0] - m[..., 0, 1],
    )
    s01, s02, s12 = (
        m[..., 0, 1] + m[..., 1, 0],
        m[..., 0, 2] + m[..., 2, 0],
        m[..., 1, 2] + m[..., 2, 1],
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        s0 = 2 * np.sqrt(np.maximum(tr + 1, 0))
        q0 = np.stack([0.25 * s0, d21 / s0, d02 / s0, d10 / s0], -1)
        s1 = 2 * np.sqrt(np.maximum(1 + m00 - m11 - m22, 0))
        q1 = np.stack([d21 / s1, 0.25 * s1, s01 / s1, s02 / s1], -1)
        s2 = 2 * np.sqrt(np.maximum(1 + m11 - m00 - m22, 0))
        q2 = np.stack([d02 / s2, s01 / s2, 0.25 * s2, s12 / s2], -1)
        s3 = 2 * np.sqrt(np.maximum(1 + m22 - m00 - m11, 0))
        q3 = np.stack([d10 / s3, s02 / s3, s12 / s3, 0.25 * s3], -1)
    c0 = (tr > 0)[..., None]
    c1 = ((m00 > m11) & (m00 > m22))[..., None]
    c2 = (m11 > m22)[..., None]
    q = np.where(c0, q0, np.where(c1, q1, np.where(c2, q2, q3)))
    q = np.where(q[..., :1] < 0, -q, q)
    return qnormalize(q)
