"""A tree's skeleton: the trunk and its recursive branches as bent polylines, with randomised
angles, lengths and bends and radii tapering to the tips, drawn from ``cfg.seed`` alone (so the
same seed gives the same skeleton at any particle count; ``qgmg.sim.tree``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qgmg.config import TreeConfig


@dataclass
class Branch:
    """One branch: its axis as a polyline, a linear taper, and where it forks from its parent."""

    points: np.ndarray  # (n, 3) polyline of the axis
    arc: np.ndarray  # (n,) arc length at each point
    r0: float  # radius at the base
    r1: float  # radius at the tip
    depth: int
    parent: int  # parent branch id, -1 for the trunk
    fork_arc: float  # arc position of the fork on the parent
    t_start: float  # arc where particle sampling starts (outside the parent's volume)

    @property
    def length(self) -> float:
        return float(self.arc[-1])

    def radius_at(self, t: np.ndarray) -> np.ndarray:
        return self.r0 + (self.r1 - self.r0) * np.clip(t / self.length, 0.0, 1.0)

    def point_at(self, t: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(t, self.arc, self.points[:, d]) for d in range(3)], axis=-1)

    def tangent_at(self, t: np.ndarray) -> np.ndarray:
        seg = np.diff(self.points, axis=0)
        seg /= np.linalg.norm(seg, axis=1, keepdims=True)
        idx = np.clip(np.searchsorted(self.arc, t, side="right") - 1, 0, len(seg) - 1)
        return seg[idx]


def unit(v: np.ndarray) -> np.ndarray:
    """``v`` scaled to length 1."""
    return v / np.linalg.norm(v)


def perp_basis(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to ``t``; for a vertical ``t`` they are x and y."""
    ref = np.array([1.0, 0.0, 0.0]) if abs(t[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = unit(ref - np.dot(ref, t) * t)
    return e1, np.cross(t, e1)


def _grow(rng: np.random.Generator, start, direction, length: float, cfg: TreeConfig):
    """A bent polyline from ``start``: random wander plus a mild upward (phototropic) pull."""
    n = max(2, int(np.ceil(length / cfg.skeleton_step)))
    step = length / n
    up = np.array([0.0, 0.0, 1.0])
    d = unit(np.asarray(direction, dtype=np.float64))
    pts = [np.asarray(start, dtype=np.float64)]
    for _ in range(n):
        pts.append(pts[-1] + step * d)
        wander = rng.normal(size=3) * cfg.curvature * np.sqrt(step)
        pull = cfg.up_pull * step * (up - np.dot(up, d) * d)
        d = unit(d + wander - np.dot(wander, d) * d + pull)
    pts_arr = np.array(pts)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts_arr, axis=0), axis=1))])
    return pts_arr, arc


def grow_skeleton(cfg: TreeConfig) -> list[Branch]:
    """Every branch of the tree of ``cfg`` (drawn from ``cfg.seed``), the trunk first and each
    parent before its children."""
    rng = np.random.default_rng(cfg.seed)
    lean = np.deg2rad(cfg.trunk_lean_deg) * rng.uniform(0.3, 1.0)
    az = rng.uniform(0, 2 * np.pi)
    trunk_dir = np.array([np.sin(lean) * np.cos(az), np.sin(lean) * np.sin(az), np.cos(lean)])
    pts, arc = _grow(rng, np.zeros(3), trunk_dir, cfg.height, cfg)
    r0 = cfg.trunk_radius
    trunk = Branch(pts, arc, r0, r0 * cfg.tip_ratio, 0, -1, 0.0, 0.0)
    branches = [trunk]
    golden = np.pi * (3.0 - np.sqrt(5.0))

    def spawn(pid: int) -> None:
        parent = branches[pid]
        if parent.depth >= cfg.branch_levels:
            return
        m = cfg.branches_per_level
        lo, hi = (cfg.trunk_fork_lo, cfg.trunk_fork_hi) if parent.depth == 0 else (0.3, 0.8)
        az0 = rng.uniform(0, 2 * np.pi)
        kids = []
        for i in range(m):
            frac = lo + (hi - lo) * (i + 0.5 + rng.uniform(-0.3, 0.3)) / m
            t_fork = frac * parent.length
            tan = parent.tangent_at(np.array([t_fork]))[0]
            e1, e2 = perp_basis(tan)
            phi = az0 + i * golden + rng.normal(0.0, 0.2)
            ang = np.deg2rad(cfg.branch_angle_deg + rng.normal(0.0, cfg.angle_jitter_deg))
            ang = float(np.clip(ang, np.deg2rad(5.0), np.deg2rad(85.0)))
            side = np.cos(phi) * e1 + np.sin(phi) * e2
            direction = np.cos(ang) * tan + np.sin(ang) * side
            # Lower forks carry longer branches: a roughly conical crown.
            length = parent.length * cfg.length_ratio * (1.2 - 0.5 * (frac - lo) / (hi - lo))
            length *= 1.0 + rng.uniform(-cfg.length_jitter, cfg.length_jitter)
            start = parent.point_at(np.array([t_fork]))[0]
            pts, arc = _grow(rng, start, direction, length, cfg)
            r_parent = float(parent.radius_at(np.array([t_fork]))[0])
            rb = cfg.taper * r_parent
            # Sample from where the axis leaves the parent's volume, so volumes do not overlap.
            t_start = min(r_parent / max(np.sin(ang), 0.3), 0.5 * length)
            b = Branch(pts, arc, rb, rb * cfg.tip_ratio, parent.depth + 1, pid, t_fork, t_start)
            branches.append(b)
            kids.append(len(branches) - 1)
        for k in kids:
            spawn(k)

    spawn(0)
    return branches
