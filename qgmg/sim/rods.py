"""The tree as a network of elastic rods: rigid pieces of branch and the joints between them.

A body is a run of consecutive slices (cross-sections) of one branch about ``segment_length``
metres long (whole slices: round(segment_length / h) of them, at least one; pinned slices are
bodies of their own), so the rod is discretised in metres whatever the particle count. Its mass
is the wood of the branch length its slices stand for (``tree.slice_volume`` times the density),
its inertia that of its slices as short solid cylinders, about their common centre of mass.

Each body is joined to its parent body (toward the base) at the midpoint between its first slice
and that slice's parent slice, by an elastic joint with the stiffness of the rod between the two
centres of mass: two pieces in series, from each centre to the joint, of the radius of the slice
next to the joint on that side (Cosserat / Timoshenko rod; Kugelstadt & Schoemer 2016, Deul et
al. 2018). With A = pi r^2, I = pi r^4 / 4, J = 2 I, a piece of length l has

    positional (shear, stretch):  compliance l / (G A) across the axis, l / (E A) along it
    rotational (bend, twist):     compliance l / (E I) across the axis, l / (G J) about it

so bending stiffness follows r^4 along the tree by construction, and a rod sampled at another
spacing is the same rod. Every body's frame is the world frame at rest, so stiffnesses are stored
in rest coordinates and the rest pose is unstrained.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qgmg.config import SimConfig
from qgmg.sim.tree import Tree


@dataclass(frozen=True, eq=False)
class Rods:
    """N bodies (a root body has no joint: joint arrays are per child body)."""

    body_of_slice: np.ndarray  # (S,) int64 body of each slice
    first_slice: np.ndarray  # (N+1,) int64 slices of body n are first_slice[n]:first_slice[n+1]
    center: np.ndarray  # (N, 3) float64 rest centres of mass (the bodies' origins)
    parent: np.ndarray  # (N,) int64 parent body, -1 at the root
    pinned: np.ndarray  # (N,) bool fixed bodies (the trunk base)
    mass: np.ndarray  # (N,) kg
    inertia: np.ndarray  # (N, 3, 3) kg m^2 about the centre, rest frame
    axis: np.ndarray  # (N, 3) unit branch axis (rest)
    piece: np.ndarray  # (N, 2, 3) the body's piece of branch for contact: its ends, body frame
    contact_radius: np.ndarray  # (N,) its particles' farthest distance from the piece (m)
    joint_child: np.ndarray  # (N, 3) joint point - body centre (rest); zero at a root
    joint_parent: np.ndarray  # (N, 3) joint point - parent centre (rest)
    k_pos: np.ndarray  # (N, 3, 3) positional joint stiffness (N/m), rest frame
    k_rot: np.ndarray  # (N, 3, 3) rotational joint stiffness (N m/rad), rest frame
    joint_axis: np.ndarray  # (N, 3) unit axis the joint stiffnesses are symmetric about (rest)
    # (N, 4) the same stiffnesses as scalars: positional across, along, rotational across, along
    # the joint axis (k_pos = across (1 - t t^T) + along t t^T; the kernels use this form)
    k_axial: np.ndarray

    @property
    def n_bodies(self) -> int:
        """N."""
        return int(len(self.mass))


def _axial(t: np.ndarray, across: np.ndarray, along: np.ndarray) -> np.ndarray:
    """(n, 3, 3) tensors ``across`` (1 - t t^T) + ``along`` t t^T for unit axes t (n, 3)."""
    tt = t[:, :, None] * t[:, None, :]
    return across[:, None, None] * (np.eye(3) - tt) + along[:, None, None] * tt


def slices_per_body(tree: Tree, cfg: SimConfig) -> int:
    """Whole slices per body: the segment length in particle spacings, at least one."""
    return max(1, int(round(cfg.segment_length / tree.spacing)))


def group_slices(tree: Tree, cfg: SimConfig) -> np.ndarray:
    """(S,) body of each slice: runs of ``slices_per_body`` slices along each branch, pinned
    slices alone. Slices are numbered base to tip within a branch and branch after branch, so
    bodies are too (a body's parent body comes before it)."""
    parent = np.asarray(tree.slice_parent)
    n = len(parent)
    branch = np.zeros(n, dtype=np.int64)
    branch[tree.slice_of] = tree.branch
    pinned = np.zeros(n, dtype=bool)
    pinned[np.asarray(tree.slice_of)[np.asarray(tree.pinned)]] = True
    per = slices_per_body(tree, cfg)
    body = np.zeros(n, dtype=np.int64)
    current, count = -1, per
    for s in range(n):
        new_run = s == 0 or branch[s] != branch[s - 1] or parent[s] != s - 1
        if new_run or count >= per or pinned[s] or pinned[s - 1]:
            current += 1
            count = 0
        body[s] = current
        count += 1
    return body


def build_rods(tree: Tree, cfg: SimConfig) -> Rods:
    """Bodies and joints of ``tree`` in the material of ``cfg`` (pure, float64)."""
    s_center = np.asarray(tree.slice_center, dtype=np.float64)
    s_parent = np.asarray(tree.slice_parent, dtype=np.int64)
    s_radius = np.asarray(tree.slice_radius, dtype=np.float64)
    s_length = np.asarray(tree.slice_length, dtype=np.float64)
    s_axis = np.asarray(tree.slice_tangent, dtype=np.float64)
    s_axis = s_axis / np.linalg.norm(s_axis, axis=1, keepdims=True)
    s_mass = cfg.density * np.asarray(tree.slice_volume, dtype=np.float64)
    if (s_radius <= 0).any() or (s_length <= 0).any():
        raise ValueError("sim: every slice needs a positive radius and length")
    body_of = group_slices(tree, cfg)
    n = int(body_of.max()) + 1
    first = np.searchsorted(body_of, np.arange(n + 1))
    mass = np.bincount(body_of, weights=s_mass, minlength=n)
    center = (
        np.stack(
            [np.bincount(body_of, weights=s_mass * s_center[:, k], minlength=n) for k in range(3)],
            1,
        )
        / mass[:, None]
    )
    # each slice a short solid cylinder (about a diameter m (r^2/4 + l^2/12), about its axis
    # m r^2/2), moved to the body's centre of mass
    own = _axial(s_axis, s_mass * (s_radius**2 / 4 + s_length**2 / 12), s_mass * s_radius**2 / 2)
    d = s_center - center[body_of]
    shift = s_mass[:, None, None] * (
        np.einsum("si,si->s", d, d)[:, None, None] * np.eye(3) - d[:, :, None] * d[:, None, :]
    )
    inertia = np.zeros((n, 3, 3))
    np.add.at(inertia, body_of, own + shift)
    axis = s_axis[first[:-1]]

    pinned_slice = np.zeros(len(s_center), dtype=bool)
    pinned_slice[np.asarray(tree.slice_of)[np.asarray(tree.pinned)]] = True
    pinned = np.zeros(n, dtype=bool)
    pinned[body_of[pinned_slice]] = True

    # joints: at the midpoint between a body's first slice and that slice's parent slice
    head = first[:-1]
    s_par = s_parent[head]
    parent = np.where(s_par >= 0, body_of[np.maximum(s_par, 0)], -1)
    child = np.flatnonzero(parent >= 0)
    joint = np.zeros((n, 3))
    joint[child] = 0.5 * (s_center[head[child]] + s_center[s_par[child]])
    joint_child = np.zeros((n, 3))
    joint_parent = np.zeros((n, 3))
    joint_child[child] = joint[child] - center[child]
    joint_parent[child] = joint[child] - center[parent[child]]
    j_axis = np.tile([0.0, 0.0, 1.0], (n, 1))
    span = center[child] - center[parent[child]]
    if (np.linalg.norm(span, axis=1) <= 0).any():
        raise ValueError("sim: two joined bodies share a centre")
    j_axis[child] = span / np.linalg.norm(span, axis=1, keepdims=True)
    len_c = np.zeros(n)
    len_p = np.zeros(n)
    len_c[child] = np.linalg.norm(joint_child[child], axis=1)
    len_p[child] = np.linalg.norm(joint_parent[child], axis=1)
    r_c = np.ones(n)
    r_p = np.ones(n)
    r_c[child] = s_radius[head[child]]
    r_p[child] = s_radius[s_par[child]]
    e, g = float(cfg.youngs_modulus), float(cfg.shear_modulus)

    def series(per_len: np.ndarray, per_len_p: np.ndarray) -> np.ndarray:
        # stiffness of the two pieces in series (roots have none: zero length, set to 0 below)
        with np.errstate(divide="ignore"):
            return 1.0 / (len_c / per_len + len_p / per_len_p)

    area_c, area_p = np.pi * r_c**2, np.pi * r_p**2
    second_c, second_p = np.pi * r_c**4 / 4.0, np.pi * r_p**4 / 4.0
    root = parent < 0

    k_axial = np.stack(
        [
            series(g * area_c, g * area_p),
            series(e * area_c, e * area_p),
            series(e * second_c, e * second_p),
            series(2 * g * second_c, 2 * g * second_p),
        ],
        axis=1,
    )
    k_axial[root] = 0.0
    k_pos = _axial(j_axis, k_axial[:, 0], k_axial[:, 1])
    k_rot = _axial(j_axis, k_axial[:, 2], k_axial[:, 3])

    # contact pieces: from the joint with the parent to the joint with the child on the same
    # branch (or the last slice's centre at a branch's tip), so they join end to end
    piece = np.zeros((n, 2, 3))
    piece[:, 0] = np.where(root[:, None], s_center[head] - center, joint_child)
    tail = first[1:] - 1
    piece[:, 1] = s_center[tail] - center
    nxt = np.arange(1, n + 1)
    for b in range(n - 1):
        if parent[nxt[b]] == b and head[nxt[b]] == tail[b] + 1:
            piece[b, 1] = joint[nxt[b]] - center[b]
    # the cylinder's radius: its farthest particle from the piece (a curved branch's slice
    # centres sit off the chord), so no particle is closer to the capsule than its piece
    p_body = body_of[np.asarray(tree.slice_of)]
    rel = np.asarray(tree.rest, np.float64) - center[p_body]
    a, seg = piece[p_body, 0], piece[p_body, 1] - piece[p_body, 0]
    t = np.clip(np.einsum("pi,pi->p", rel - a, seg) / np.maximum(np.sum(seg * seg, 1), 1e-30), 0, 1)
    contact = np.zeros(n)
    np.maximum.at(contact, p_body, np.linalg.norm(rel - a - t[:, None] * seg, axis=1))
    return Rods(
        body_of_slice=body_of,
        first_slice=first,
        center=center,
        parent=parent,
        pinned=pinned,
        mass=mass,
        inertia=inertia,
        axis=axis,
        piece=piece,
        contact_radius=contact,
        joint_child=joint_child,
        joint_parent=joint_parent,
        k_pos=k_pos,
        k_rot=k_rot,
        joint_axis=j_axis,
        k_axial=k_axial,
    )
