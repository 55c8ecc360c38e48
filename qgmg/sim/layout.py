"""The solver's static data for one tree: which bodies move, the order the tree solve runs in,
each body's piece of branch for contact, and what the particle fit needs. Both the Taichi world
and the numpy reference read this layout, so they run the same algorithm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qgmg.config import SimConfig
from qgmg.sim.rods import Rods, build_rods
from qgmg.sim.tree import Tree


@dataclass(frozen=True, eq=False)
class Layout:
    """Flat arrays for the kernels. N bodies (``qgmg.sim.rods``), F free (unpinned) ones, P
    particles.

    Free bodies are numbered in slice order, so a parent's free index is below its children's:
    a loop from the last free body to the first eliminates leaves before their parents.
    """

    rods: Rods
    h: float  # substep (s)
    free_of: np.ndarray  # (N,) int32 free index of each body, -1 if pinned
    body_of_free: np.ndarray  # (F,) int32 the body of each free index
    parent: np.ndarray  # (F,) int32 parent body of each free body, -1 at a free root
    parent_free: np.ndarray  # (F,) int32 free index of the parent, -1 if pinned or none
    levels: tuple[np.ndarray, ...]  # free indices by height above the leaves (numpy's order)
    depth: int  # most free bodies on a path from a leaf to the root
    # contact: a body's piece of branch, body frame (its cylinder has the particles' radius)
    seg_mid: np.ndarray  # (F, 3) float32 centre of the piece
    seg_dir: np.ndarray  # (F, 3) float32 unit direction
    seg_half: np.ndarray  # (F,) float32 half its length
    reach: np.ndarray  # (F,) float32 farthest point of a body from its centre (speed check)
    # particles (each rides its body: x = c + R q)
    body_of: np.ndarray  # (P,) int32 body of each particle
    p_ptr: np.ndarray  # (N+1,) int32 particles of body n are p_ptr[n]:p_ptr[n+1]
    offset: np.ndarray  # (P, 3) float32 rest offset q from the body centre
    rest: np.ndarray  # (P, 3) float32
    pinned: np.ndarray  # (P,) bool
    # the fit of a body's pose to its particles
    fit_w: np.ndarray  # (P, 2) float32 weights: M = sum (x - xbar) w^T is R [e1 e2] when rigid
    fit_frame: np.ndarray  # (N, 3, 3) float32 rest columns e1, e2, e3 = e1 x e2
    fit_mean: np.ndarray  # (N, 3) float32 mean rest offset of the body's particles
    fit_inertia_inv: np.ndarray  # (N, 3, 3) float32 inverse point inertia about that mean

    @property
    def n_free(self) -> int:
        """F."""
        return int(len(self.body_of_free))


def contact_segments(rods: Rods, bodies: np.ndarray):
    """Each body's piece of branch for contact, in its frame: (centre (n, 3), unit direction
    (n, 3), half-length (n,)) of the segment from its joint with the parent to the joint with the
    next body of its branch (or its last slice at a tip): the pieces of a branch join end to end
    and end at the tip slice, as the particles do."""
    p0, p1 = rods.piece[bodies, 0], rods.piece[bodies, 1]
    length = np.linalg.norm(p1 - p0, axis=1)
    safe = np.where(length > 0, length, 1.0)[:, None]
    direction = np.where(length[:, None] > 0, (p1 - p0) / safe, rods.axis[bodies])
    return 0.5 * (p0 + p1), direction, 0.5 * length


def contact_margin(cfg: SimConfig) -> float:
    """Bodies this close to the capsule (m) enter a substep's contact solve: two substeps of
    the capsule's fastest travel, so a contact the substep's own motion makes is not missed."""
    return float(2.0 * np.sqrt(3.0) * cfg.max_action / cfg.substeps)


def _levels(parent_free: np.ndarray) -> tuple[tuple[np.ndarray, ...], int]:
    height = np.zeros(len(parent_free), dtype=np.int64)
    depth = np.ones(len(parent_free), dtype=np.int64)
    for f in range(len(parent_free) - 1, -1, -1):
        p = parent_free[f]
        if p >= 0:
            height[p] = max(height[p], height[f] + 1)
    for f in range(len(parent_free)):
        p = parent_free[f]
        if p >= 0:
            depth[f] = depth[p] + 1
    levels = tuple(np.flatnonzero(height == k) for k in range(int(height.max()) + 1))
    return levels, int(depth.max())


def _fit(tree: Tree, rods: Rods):
    """Per body: particles' rest offsets, and the weights that recover a rigid rotation.

    A one-slice body's particles lie in its cross-section plane, so their moment matrix
    S = sum (q - qbar)(q - qbar)^T can have rank 2 and a polar fit of it is singular. Instead,
    with e1, e2 S's two principal directions of largest moment and w_i = S2^-1 [e1 e2]^T
    (q_i - qbar) (S2 the 2x2 moment in their plane), M = sum (x_i - xbar) w_i^T equals R [e1 e2]
    exactly for a rigid motion R; its closest orthonormal pair and their cross product give R
    for any motion (2x2 closed form).
    """
    rest = np.asarray(tree.rest, np.float64)
    body = rods.body_of_slice[np.asarray(tree.slice_of, np.int64)]
    n = rods.n_bodies
    if (np.diff(body) < 0).any():
        raise ValueError("sim: particles must be grouped by slice, in slice order")
    counts = np.bincount(body, minlength=n)
    if (counts < 3).any():
        raise ValueError("sim: every body needs at least 3 particles to fix its rotation")
    p_ptr = np.concatenate([[0], np.cumsum(counts)])
    offset = rest - rods.center[body]
    mean = np.zeros((n, 3))
    np.add.at(mean, body, offset)
    mean /= counts[:, None]
    rel = offset - mean[body]
    mom = np.zeros((n, 3, 3))
    np.add.at(mom, body, rel[:, :, None] * rel[:, None, :])
    _, vec = np.linalg.eigh(mom)
    e1, e2 = vec[:, :, 2], vec[:, :, 1]
    frame = np.stack([e1, e2, np.cross(e1, e2)], axis=-1)  # columns
    plane = frame[:, :, :2]
    s2 = np.einsum("sia,sij,sjb->sab", plane, mom, plane)
    if (np.linalg.det(s2) <= 1e-18).any():
        raise ValueError("sim: a body's particles are collinear; its rotation is undefined")
    w = np.einsum("pab,pjb,pj->pa", np.linalg.inv(s2)[body], plane[body], rel)
    pt_inertia = np.trace(mom, axis1=1, axis2=2)[:, None, None] * np.eye(3) - mom
    return body, p_ptr, offset, mean, frame, w, np.linalg.inv(pt_inertia)


def build_layout(tree: Tree, cfg: SimConfig) -> Layout:
    """The static solver data of ``tree`` under ``cfg``."""
    rods = build_rods(tree, cfg)
    free = ~rods.pinned
    idx = np.flatnonzero(free)
    if len(idx) == 0:
        raise ValueError("sim: every body of the tree is pinned; nothing can move")
    free_of = np.full(rods.n_bodies, -1, dtype=np.int64)
    free_of[idx] = np.arange(len(idx))
    parent = rods.parent[idx]
    parent_free = np.where(parent >= 0, free_of[np.maximum(parent, 0)], -1)
    if (parent_free >= np.arange(len(idx))).any():
        raise ValueError("sim: a body's parent must come before it (slices are base to tip)")
    levels, depth = _levels(parent_free)
    mid, direction, half = contact_segments(rods, idx)
    body, p_ptr, offset, mean, frame, w, inertia_inv = _fit(tree, rods)
    far = np.zeros(rods.n_bodies)
    np.maximum.at(far, body, np.linalg.norm(offset, axis=1))
    far = np.maximum(far, np.linalg.norm(rods.piece, axis=2).max(1))
    f32 = np.float32
    return Layout(
        rods=rods,
        h=float(cfg.dt / cfg.substeps),
        free_of=free_of.astype(np.int32),
        body_of_free=idx.astype(np.int32),
        parent=parent.astype(np.int32),
        parent_free=parent_free.astype(np.int32),
        levels=levels,
        depth=depth,
        seg_mid=mid.astype(f32),
        seg_dir=direction.astype(f32),
        seg_half=half.astype(f32),
        reach=far[idx].astype(f32),
        body_of=body.astype(np.int32),
        p_ptr=p_ptr.astype(np.int32),
        offset=offset.astype(f32),
        rest=np.asarray(tree.rest, f32),
        pinned=np.asarray(tree.pinned, bool),
        fit_w=w.astype(f32),
        fit_frame=frame.astype(f32),
        fit_mean=mean.astype(f32),
        fit_inertia_inv=inertia_inv.astype(f32),
    )


def _cross(v: np.ndarray) -> np.ndarray:
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack(
        [np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2
    )


def rest_matrices(lay: Layout) -> tuple[np.ndarray, np.ndarray]:
    """Dense (6F, 6F) stiffness and mass of the free bodies linearised at rest (float64): the
    matrices of the world's Gauss-Newton step without its time step."""
    rods = lay.rods
    f_n = lay.n_free
    k = np.zeros((6 * f_n, 6 * f_n))
    m = np.zeros((6 * f_n, 6 * f_n))
    for f, body in enumerate(lay.body_of_free):
        m[6 * f : 6 * f + 3, 6 * f : 6 * f + 3] = rods.mass[body] * np.eye(3)
        m[6 * f + 3 : 6 * f + 6, 6 * f + 3 : 6 * f + 6] = rods.inertia[body]
        if rods.parent[body] < 0:
            continue
        jc = np.zeros((6, 6))
        jc[:3, :3] = np.eye(3)
        jc[:3, 3:] = -_cross(rods.joint_child[body])
        jc[3:, 3:] = np.eye(3)
        jp = np.zeros((6, 6))
        jp[:3, :3] = -np.eye(3)
        jp[:3, 3:] = _cross(rods.joint_parent[body])
        jp[3:, 3:] = -np.eye(3)
        kj = np.zeros((6, 6))
        kj[:3, :3] = rods.k_pos[body]
        kj[3:, 3:] = rods.k_rot[body]
        sl_c = slice(6 * f, 6 * f + 6)
        k[sl_c, sl_c] += jc.T @ kj @ jc
        pf = lay.parent_free[f]
        if pf >= 0:
            sl_p = slice(6 * pf, 6 * pf + 6)
            k[sl_p, sl_p] += jp.T @ kj @ jp
            k[sl_c, sl_p] += jc.T @ kj @ jp
            k[sl_p, sl_c] += jp.T @ kj @ jc
    return k, m
