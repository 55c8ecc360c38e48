"""The world's control step in vectorised numpy: the benchmark's reference and a cross-check.

Same algorithm and layout as ``qgmg.sim.world.World`` (see its docstring), vectorised over envs,
clusters and particles with gathers and ``reduceat`` sums instead of serial loops.
"""

from __future__ import annotations

import math

import numpy as np

from qgmg.config import SimConfig
from qgmg.sim.capsule import AXES
from qgmg.sim.layout import build_layout
from qgmg.sim.state import State
from qgmg.sim.tree import Tree


def quat_mat(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (w, x, y, z) -> (..., 3, 3) rotation matrices."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) quaternions."""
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


def rotation_step(q: np.ndarray, a: np.ndarray) -> np.ndarray:
    """One step of Mueller et al.'s rotation extraction for (..., 4) q toward (..., 3, 3) a."""
    r = quat_mat(q)
    num = np.cross(r, a, axis=-2).sum(-1)  # sum_j col_j(R) x col_j(A)
    den = np.abs(np.einsum("...ij,...ij->...", r, a)) + 1e-9
    omega = num / den[..., None]
    ang = np.linalg.norm(omega, axis=-1, keepdims=True)
    ok = ang > 1e-9
    s = np.where(ok, np.sin(0.5 * ang) / np.where(ok, ang, 1.0), 0.0)
    dq = np.concatenate([np.where(ok, np.cos(0.5 * ang), 1.0), s * omega], -1)
    new = quat_mul(dq, q)
    new /= np.linalg.norm(new, axis=-1, keepdims=True)
    return np.where(ok, new, q).astype(np.float32)


def polar(a: np.ndarray, iters: int) -> np.ndarray:
    """Orthogonal polar factor of (..., 3, 3) a by scaled Newton; identity where det <= 0."""
    ok = np.linalg.det(a) > 1e-30
    x = np.where(ok[..., None, None], a, np.eye(3, dtype=a.dtype))
    for _ in range(iters):
        y = np.swapaxes(np.linalg.inv(x), -1, -2)
        g = np.sqrt(np.sqrt((y * y).sum((-1, -2)) / (x * x).sum((-1, -2))))[..., None, None]
        x = 0.5 * (g * x + y / g)
    return np.where(ok[..., None, None], x, np.eye(3, dtype=a.dtype))


def mat_quat(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (Shepperd's branches)."""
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
    return (q / np.linalg.norm(q, axis=-1, keepdims=True)).astype(np.float32)


class NumpyWorld:
    """A numpy twin of ``World`` with the same ``reset``/``step``/``get_state``/``set_state``."""

    def __init__(self, tree: Tree, cfg: SimConfig, batch: int):
        if batch < 1:
            raise ValueError(f"NumpyWorld batch must be >= 1, got {batch}")
        self.tree, self.cfg, self.batch = tree, cfg, int(batch)
        lay = build_layout(tree, cfg)
        self.layout = lay
        self.rest = lay.rest
        self.free = ~lay.pinned
        self.stiff = lay.stiff[:, None]
        self.cl_starts = lay.cl_ptr[:-1]
        self.pm_starts = lay.pm_ptr[:-1]
        self.pm_count = np.diff(lay.pm_ptr).astype(np.float32)[:, None]
        self.h = np.float32(cfg.dt / cfg.substeps)
        self.damp = np.float32(math.exp(-cfg.damping * cfg.dt / cfg.substeps))
        self.g = np.array([0.0, 0.0, cfg.gravity], np.float32)
        self.axis = np.array(AXES[cfg.capsule_axis], np.float32)
        from qgmg.sim.world import default_ee

        self._default_ee = default_ee(tree, cfg)
        self.reset()

    def reset(self, ee_pos: np.ndarray | None = None) -> None:
        """All envs to rest; capsules at ``ee_pos`` (B,3) or clear of the tree."""
        b, p, h = self.batch, len(self.rest), self.cfg.velocity_history
        ee = np.tile(self._default_ee, (b, 1)) if ee_pos is None else np.asarray(ee_pos)
        zeros = np.zeros((b, p, 3), np.float32)
        rest = np.broadcast_to(self.rest, (b, p, 3))
        self.set_state(State(rest, zeros, ee, np.zeros((b, h, 3)), np.zeros((b, p, h, 3))))

    def set_state(self, state: State) -> None:
        """Load a copy of ``state``."""
        if len(state) != self.batch or state.n_particles != len(self.rest):
            raise ValueError(f"state must have B={self.batch}, P={len(self.rest)}")
        s = state.copy()
        self.x, self.v, self.ee = s.pos, s.vel, s.ee_pos
        self.ee_hist, self.vel_hist = s.ee_hist, s.vel_hist
        self.flag = np.zeros(self.batch, bool)

    def get_state(self) -> State:
        """A copy of the state."""
        return State(self.x, self.v, self.ee, self.ee_hist, self.vel_hist).copy()

    def _moments(self) -> tuple[np.ndarray, np.ndarray]:
        lay = self.layout
        u = self.x - self.rest
        wu = lay.cl_w[:, None] * u[:, lay.cl_idx]  # (B, Mc, 3)
        cu = np.add.reduceat(wu, self.cl_starts, axis=1)
        a = lay.cl_s + np.add.reduceat(wu[..., :, None] * lay.cl_q[:, None, :], self.cl_starts, 1)
        return cu.astype(np.float32), a.astype(np.float32)

    def _fit(self, rot: np.ndarray, exact: bool = False):
        cu, a = self._moments()
        if exact:
            rot = mat_quat(polar(a, self.cfg.polar_iters))
        for _ in range(self.cfg.rotation_iters):
            rot = rotation_step(rot, a)
        return rot, quat_mat(rot).astype(np.float32), cu

    def _push_out(self, x: np.ndarray, e: np.ndarray) -> np.ndarray:
        cfg, u = self.cfg, self.axis
        d = x - e[:, None, :]
        t = np.clip(d @ u, -cfg.capsule_half_length, cfg.capsule_half_length)[..., None]
        n = d - t * u
        dist = np.linalg.norm(n, axis=-1, keepdims=True)
        fallback = np.array(AXES["x" if cfg.capsule_axis == "z" else "z"], np.float32)
        nn = np.where(dist > 1e-9, n / np.maximum(dist, 1e-9), fallback)
        inside = dist < cfg.capsule_radius
        return np.where(inside, e[:, None, :] + t * u + cfg.capsule_radius * nn, x)

    def step(self, actions: np.ndarray) -> np.ndarray:
        """One control step for all envs; returns the unstable flags."""
        cfg, lay = self.cfg, self.layout
        a = np.clip(np.asarray(actions, np.float32), -cfg.max_action, cfg.max_action)
        if a.shape != (self.batch, 3) or not np.isfinite(a).all():
            raise ValueError(f"actions must be finite with shape ({self.batch}, 3)")
        x_start = self.x.copy()
        e0 = self.ee.copy()
        rot, rmat, cu = self._fit(np.zeros((0, 4), np.float32), exact=True)
        free = self.free[None, :, None]
        fast = np.zeros(self.batch, bool)
        for s in range(cfg.substeps):
            e = e0 + a * np.float32((s + 1.0) / cfg.substeps)
            r_home = rmat[:, lay.home]  # (B, P, 3, 3)
            acc = self.g - r_home @ self.g
            v = np.where(free, (self.v + self.h * acc) * self.damp, self.v)
            x_prev = self.x
            self.x = np.where(free, self.x + self.h * v, self.x)
            for _ in range(cfg.solver_iterations):
                rot, rmat, cu = self._fit(rot)
                rq = np.einsum("bmij,mj->bmi", rmat[:, lay.pm_cl], lay.pm_q)
                goal = np.add.reduceat(cu[:, lay.pm_cl] + rq - lay.pm_q, self.pm_starts, 1)
                goal /= self.pm_count
                u = self.x - self.rest
                u = u + self.stiff * (goal - u)
                self.x = np.where(free, self._push_out(self.rest + u, e), self.x)
            self.v = np.where(free, (self.x - x_prev) / self.h, self.v).astype(np.float32)
            fast |= (np.linalg.norm(self.v, axis=-1) > cfg.unstable_speed).any(1)
        self.x = self.x.astype(np.float32)
        self.ee = (e0 + a).astype(np.float32)
        self.ee_hist = np.concatenate([(a / cfg.dt)[:, None], self.ee_hist[:, :-1]], 1)
        step_vel = ((self.x - x_start) / cfg.dt)[:, :, None]
        self.vel_hist = np.concatenate([step_vel, self.vel_hist[:, :, :-1]], 2)
        i, j = lay.edges[:, 0], lay.edges[:, 1]
        strain = np.abs(np.linalg.norm(self.x[:, i] - self.x[:, j], axis=-1) / lay.rest_len - 1)
        bad = ~np.isfinite(self.x).all((1, 2)) | ~np.isfinite(self.v).all((1, 2))
        bad |= fast
        bad |= (strain > cfg.unstable_strain).any(1)
        self.flag |= bad
        return self.flag.copy()
