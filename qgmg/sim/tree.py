"""Procedural, seeded tree: skeleton -> particles -> K segments, rest pose, particle graph.

The skeleton (trunk + recursive branches with randomised angles, lengths and bends, radii tapering
to the tips) is drawn from ``cfg.seed`` alone (``qgmg.sim.skeleton``). Particles are then placed
through the branch volumes on cross-sections ("slices") a spacing ``h`` apart, each slice a centre
particle plus rings of spacing ``h``; ``h`` is bisected so the count is close to
``cfg.n_particles`` (``qgmg.sim.particles``). Because the skeleton does not depend on ``h``, the
same seed gives visibly the same tree at any particle count.

Segments are unions of whole slices: 0 is the trunk base, 1 the top of the tree (trunk above the
highest fork), then each main branch (a child of the trunk, in fork order) is cut along its axis
into base / middle / tip pieces, its side branches going with the piece they fork from
(``qgmg.sim.segments``). This module holds the ``Tree`` and assembles one (``make_tree``,
``make_rod``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from qgmg.config import TreeConfig
from qgmg.sim.particles import Slices, particle_edges, sample_slices, tune_spacing
from qgmg.sim.segments import segment_slices
from qgmg.sim.skeleton import Branch, grow_skeleton
from qgmg.union_find import connected_components


@dataclass(frozen=True, eq=False)
class Tree:
    """A tree as data: rest pose, radii, segments, particle adjacency, pins, skeleton slices.

    A slice is a cross-section of a branch: its particles lie in the plane through
    ``slice_center`` perpendicular to ``slice_tangent``. The slices of a branch split its axis
    into consecutive pieces (``slice_length``, which sum to the branch's length beyond the
    parent's volume), so a slice's wood (``slice_volume``) does not depend on the spacing.
    """

    rest: np.ndarray  # (P, 3) float32 rest positions (the equilibrium pose)
    radius: np.ndarray  # (P,) float32 branch radius at each particle (>= thin_min * h)
    segment: np.ndarray  # (P,) int32 segment label in [0, K)
    edges: np.ndarray  # (E, 2) int32 particle adjacency (neighbours within edge_radius * h), i < j
    pinned: np.ndarray  # (P,) bool, particles fixed to the base
    n_segments: int  # K
    seed: int
    branch: np.ndarray  # (P,) int32 branch id (0 = trunk)
    depth: np.ndarray  # (P,) int32 branching level (0 = trunk)
    reach: np.ndarray  # (P,) float32 skeleton distance from the base / the largest such distance
    slice_of: np.ndarray  # (P,) int32 cross-section each particle was sampled on
    slice_parent: np.ndarray  # (S,) int32 neighbouring slice toward the base (-1 at the root)
    slice_center: np.ndarray  # (S, 3) float32 slice centres on the branch axes
    slice_radius: np.ndarray  # (S,) float32 true branch radius at each slice (not clamped)
    slice_tangent: np.ndarray  # (S, 3) float32 unit branch axis at each slice (base to tip)
    slice_length: np.ndarray  # (S,) float32 metres of branch axis each slice stands for
    slice_volume: np.ndarray  # (S,) float32 wood volume of that length of branch (m^3)
    segment_names: tuple[str, ...] = field(default=())  # K human-readable names
    spacing: float = 0.0  # particle spacing h (metres)

    @property
    def n_particles(self) -> int:
        """P, the number of particles."""
        return int(self.rest.shape[0])

    def save(self, path: str | Path) -> None:
        """Write the tree to an ``.npz`` file (no pickles)."""
        arrays = {}
        for f in fields(self):
            value = getattr(self, f.name)
            arrays[f.name] = np.asarray(value if f.name != "segment_names" else list(value))
        with open(path, "wb") as fh:
            np.savez(fh, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> Tree:
        """Read a tree written by ``save``; ValueError if fields are missing."""
        with np.load(path, allow_pickle=False) as data:
            missing = [f.name for f in fields(cls) if f.name not in data.files]
            if missing:
                raise ValueError(f"{path}: not a saved Tree, missing fields {missing}")
            kw = {f.name: data[f.name] for f in fields(cls)}
        kw["n_segments"] = int(kw["n_segments"])
        kw["seed"] = int(kw["seed"])
        kw["spacing"] = float(kw["spacing"])
        kw["segment_names"] = tuple(str(s) for s in kw["segment_names"])
        return cls(**kw)


def make_tree(cfg: TreeConfig) -> Tree:
    """Build the tree of ``cfg`` (pure: same config, bit-identical tree)."""
    if not isinstance(cfg, TreeConfig):
        raise ValueError(f"make_tree expects a TreeConfig, got {type(cfg).__name__}")
    if cfg.trunk_fork_lo >= cfg.trunk_fork_hi:
        raise ValueError(
            f"tree.trunk_fork_lo={cfg.trunk_fork_lo} must be below "
            f"tree.trunk_fork_hi={cfg.trunk_fork_hi}"
        )
    branches = grow_skeleton(cfg)
    h = tune_spacing(branches, cfg)
    return _assemble(branches, h, cfg, lambda slices: segment_slices(branches, slices, cfg))


def make_rod(cfg: TreeConfig, length: float, radius: float, spacing: float) -> Tree:
    """A straight vertical rod of one ``radius`` (m), pinned at its base like a trunk, sampled
    like the tree's branches at ``spacing`` (m): one segment. A beam to check the material
    against (tip stiffness 3EI/L^3, first mode 0.56 sqrt(EI/(rho A)) / L^2)."""
    for name, value in (("length", length), ("radius", radius), ("spacing", spacing)):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"make_rod: {name} must be a positive number of metres, got {value}")
    if spacing > 0.5 * length:
        raise ValueError(f"make_rod: spacing {spacing} m leaves fewer than 3 slices on {length} m")
    n = max(2, int(np.ceil(length / cfg.skeleton_step)))
    pts = np.zeros((n + 1, 3))
    pts[:, 2] = np.linspace(0.0, length, n + 1)
    rod = Branch(pts, pts[:, 2].copy(), float(radius), float(radius), 0, -1, 0.0, 0.0)

    def one_segment(slices: Slices):
        return np.zeros(len(slices.branch), dtype=np.int64), ("rod",)

    return _assemble([rod], float(spacing), replace(cfg, n_segments=1), one_segment)


def _assemble(branches: list[Branch], h: float, cfg: TreeConfig, segment_fn) -> Tree:
    pos, rad, slice_of, slices = sample_slices(branches, h, cfg)
    edges = particle_edges(pos, slice_of, slices, h, cfg)
    comp = connected_components(len(pos), edges)
    if (comp != 0).any():
        raise ValueError("tree: particle graph is not connected (skeleton sampling failed)")
    seg_of_slice, names = segment_fn(slices)
    sb = slices.branch[slice_of]
    depth = np.array([branches[b].depth for b in sb])
    dist = slices.dist[slice_of]
    trunk_arc = np.where(sb == 0, slices.arc[slice_of], np.inf)
    pinned = trunk_arc <= max(cfg.pin_height, 1.01 * h)
    return Tree(
        rest=pos.astype(np.float32),
        radius=rad.astype(np.float32),
        segment=seg_of_slice[slice_of].astype(np.int32),
        edges=edges,
        pinned=pinned,
        n_segments=int(cfg.n_segments),
        seed=int(cfg.seed),
        branch=sb.astype(np.int32),
        depth=depth.astype(np.int32),
        reach=(dist / dist.max()).astype(np.float32),
        slice_of=slice_of.astype(np.int32),
        slice_parent=slices.parent.astype(np.int32),
        slice_center=slices.center.astype(np.float32),
        slice_radius=slices.radius.astype(np.float32),
        slice_tangent=slices.tangent.astype(np.float32),
        slice_length=slices.length.astype(np.float32),
        slice_volume=slices.volume.astype(np.float32),
        segment_names=names,
        spacing=float(h),
    )
