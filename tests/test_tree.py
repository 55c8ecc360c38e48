"""The procedural tree: counts, segments, determinism, adjacency, save/load, bad input."""

import numpy as np
import pytest

from qgmg import config
from qgmg.sim.particles import radius_pairs
from qgmg.sim.tree import Tree, make_rod, make_tree
from qgmg.union_find import connected_components

SEEDS = range(5)


def _tree(preset: str, seed: int, **over) -> Tree:
    cfg = config.preset(preset, {"tree.seed": seed, **{f"tree.{k}": v for k, v in over.items()}})
    return make_tree(cfg.tree)


@pytest.fixture(scope="module")
def trees() -> dict[tuple[str, int], Tree]:
    return {(p, s): _tree(p, s) for p in ("paper", "local", "tiny") for s in SEEDS}


@pytest.mark.parametrize("preset", ["paper", "local", "tiny"])
def test_particle_count_within_ten_percent(trees, preset):
    target = config.preset(preset).tree.n_particles
    for s in SEEDS:
        t = trees[(preset, s)]
        assert abs(t.n_particles - target) <= 0.1 * target, (preset, s, t.n_particles)


@pytest.mark.parametrize("preset", ["paper", "local", "tiny"])
def test_every_segment_nonempty_and_connected(trees, preset):
    for s in SEEDS:
        t = trees[(preset, s)]
        assert t.n_segments == 8 and len(t.segment_names) == 8
        assert set(np.unique(t.segment)) == set(range(t.n_segments)), (preset, s)
        for k in range(t.n_segments):
            idx = np.flatnonzero(t.segment == k)
            local = {int(p): n for n, p in enumerate(idx)}
            inside = [(local[i], local[j]) for i, j in t.edges if i in local and j in local]
            comp = connected_components(len(idx), np.array(inside).reshape(-1, 2))
            assert (comp == 0).all(), f"{preset} seed {s}: segment {k} is not connected"


def test_segments_are_task_meaningful(trees):
    for s in SEEDS:
        t = trees[("paper", s)]
        names = list(t.segment_names)
        # the pinned trunk base is segment 0; the highest trunk particle is in the top segment
        assert (t.segment[t.pinned] == names.index("trunk")).all()
        trunk = np.flatnonzero(t.branch == 0)
        assert t.segment[trunk[np.argmax(t.rest[trunk, 2])]] == names.index("top")
        # a main branch cut into base, middle and tip, ordered outward along the branch
        ids = [names.index(f"branch0.{p}") for p in ("base", "middle", "tip")]
        mean_reach = [t.reach[t.segment == k].mean() for k in ids]
        assert mean_reach[0] < mean_reach[1] < mean_reach[2]
        # every branch segment is off the trunk
        for k, n in enumerate(names):
            if n.startswith("branch"):
                assert (t.depth[t.segment == k] >= 1).all()


def test_same_seed_same_tree_bit_for_bit():
    a, b = _tree("paper", 3), _tree("paper", 3)
    for name in ("rest", "radius", "segment", "edges", "pinned", "branch", "reach", "slice_of"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), name
        assert x.tobytes() == y.tobytes()
    assert a.segment_names == b.segment_names and a.spacing == b.spacing


def test_different_seeds_give_different_trees(trees):
    tops = [trees[("paper", s)].rest[:, :2].std(0) for s in SEEDS]
    assert len({tuple(np.round(t, 4)) for t in tops}) == len(SEEDS)


def test_shapes_dtypes_and_geometry(trees):
    for (preset, s), t in trees.items():
        p = t.n_particles
        assert t.rest.shape == (p, 3) and t.rest.dtype == np.float32
        assert t.radius.shape == (p,) and (t.radius > 0).all()
        assert t.segment.dtype == np.int32 and t.edges.dtype == np.int32
        assert t.pinned.dtype == bool and 0 < t.pinned.sum() < p / 4
        # the trunk base sits at the origin and the pins are the lowest trunk particles
        assert np.abs(t.rest[t.pinned, 2]).max() < 0.1 + t.spacing
        assert t.rest[:, 2].min() > -t.radius.max()
        # radii taper from the trunk to the branches
        depth_r = [t.radius[t.depth == d].mean() for d in range(t.depth.max() + 1)]
        assert all(a > b for a, b in zip(depth_r[:-1], depth_r[1:], strict=True)), (preset, s)
        # every particle lies inside its branch volume, within its slice's cross-section
        off = np.linalg.norm(t.rest - t.slice_center[t.slice_of], axis=1)
        assert (off <= t.radius + 1e-5).all()
        assert t.radius.min() >= config.preset(preset).tree.thin_min * t.spacing - 1e-6


def test_edges_valid_and_graph_connected(trees):
    for t in trees.values():
        e = t.edges
        assert e.ndim == 2 and e.shape[1] == 2 and (e[:, 0] < e[:, 1]).all()
        assert e.min() >= 0 and e.max() < t.n_particles
        assert len(np.unique(e, axis=0)) == len(e)
        length = np.linalg.norm(t.rest[e[:, 0]] - t.rest[e[:, 1]], axis=1)
        assert (length > 0).all() and (length < 3 * t.spacing).all()
        assert (connected_components(t.n_particles, e) == 0).all()


def test_slices_carry_the_true_wood_whatever_the_spacing(trees):
    for s in SEEDS:
        paper, local = trees[("paper", s)], trees[("local", s)]
        for t in (paper, local):
            n = len(t.slice_parent)
            assert t.slice_radius.shape == (n,) and t.slice_length.shape == (n,)
            assert t.slice_tangent.shape == (n, 3) and t.slice_volume.shape == (n,)
            np.testing.assert_allclose(np.linalg.norm(t.slice_tangent, axis=1), 1.0, atol=1e-5)
            # the drawn radius is clamped at thin_min * h; the true one is not
            drawn = np.zeros(n)
            np.maximum.at(drawn, t.slice_of, t.radius)
            assert (t.slice_radius <= drawn + 1e-6).all() and (t.slice_radius > 0).all()
            # particles lie in their slice's cross-section plane
            off = t.rest - t.slice_center[t.slice_of]
            assert np.abs(np.sum(off * t.slice_tangent[t.slice_of], 1)).max() < 1e-5
        # same skeleton: the same axis length and wood at either particle count
        assert paper.slice_length.sum() == pytest.approx(local.slice_length.sum(), rel=1e-4)
        assert paper.slice_volume.sum() == pytest.approx(local.slice_volume.sum(), rel=1e-4)
        assert len(paper.slice_parent) > len(local.slice_parent)


def test_rod_is_a_straight_pinned_cylinder():
    cfg = config.preset("tiny").tree
    rod = make_rod(cfg, 0.5, 0.02, 0.025)
    assert rod.n_segments == 1 and rod.segment_names == ("rod",)
    assert np.abs(rod.slice_center[:, :2]).max() < 1e-9
    np.testing.assert_allclose(rod.slice_radius, 0.02)
    assert rod.slice_length.sum() == pytest.approx(0.5, rel=1e-5)
    assert rod.slice_volume.sum() == pytest.approx(np.pi * 0.02**2 * 0.5, rel=1e-4)
    assert rod.pinned.any() and (rod.rest[rod.pinned, 2] <= 0.05 + 1e-6).all()
    assert (np.linalg.norm(rod.rest[:, :2], axis=1) <= 0.02 + 1e-6).all()
    with pytest.raises(ValueError, match="radius must be a positive"):
        make_rod(cfg, 0.5, -0.01, 0.025)
    with pytest.raises(ValueError, match="fewer than 3 slices"):
        make_rod(cfg, 0.5, 0.01, 0.4)


def test_rods_cut_the_tree_into_pieces_of_the_segment_length():
    from qgmg.sim.rods import build_rods

    for preset in ("local", "paper"):
        cfg = config.preset(preset)
        tree = make_tree(cfg.tree)
        rods = build_rods(tree, cfg.sim)
        free = ~rods.pinned
        span = np.array(
            [
                tree.slice_length[a:b].sum()
                for a, b in zip(rods.first_slice[:-1], rods.first_slice[1:], strict=True)
            ]
        )
        # inner pieces are about segment_length; a branch's last piece may be shorter
        assert 0.6 * cfg.sim.segment_length < np.median(span[free]) < 1.4 * cfg.sim.segment_length
        assert rods.mass.sum() == pytest.approx(cfg.sim.density * tree.slice_volume.sum())
        assert (rods.parent[1:] < np.arange(1, rods.n_bodies)).all() and rods.parent[0] == -1
        # the stiffest joint is at the trunk's base, the softest at a twig
        bend = rods.k_rot[free].trace(axis1=1, axis2=2)
        assert np.argmax(bend) == 0 or rods.parent[np.flatnonzero(free)[np.argmax(bend)]] <= 1
    local, paper = (
        build_rods(make_tree(config.preset(p).tree), config.preset(p).sim)
        for p in ("local", "paper")
    )
    assert abs(local.n_bodies - paper.n_bodies) < 0.15 * paper.n_bodies


def test_radius_pairs_matches_brute_force():
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, size=(300, 3))
    got = {tuple(p) for p in radius_pairs(x, 0.3)}
    d = np.linalg.norm(x[:, None] - x[None], axis=2)
    want = {(i, j) for i, j in zip(*np.nonzero(d <= 0.3), strict=True) if i < j}
    assert got == want


def test_save_load_round_trip(tmp_path, trees):
    t = trees[("local", 1)]
    path = tmp_path / "tree.npz"
    t.save(path)
    u = Tree.load(path)
    assert u.n_segments == t.n_segments and u.seed == t.seed and u.spacing == t.spacing
    assert u.segment_names == t.segment_names
    for name in ("rest", "radius", "segment", "edges", "pinned", "slice_parent", "slice_center"):
        assert np.array_equal(getattr(u, name), getattr(t, name)), name
        assert getattr(u, name).dtype == getattr(t, name).dtype


def test_load_rejects_other_files(tmp_path):
    path = tmp_path / "other.npz"
    np.savez(path, rest=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="missing fields"):
        Tree.load(path)


def test_bad_input_is_a_value_error():
    with pytest.raises(ValueError, match="TreeConfig"):
        make_tree(config.preset("tiny"))  # the whole config, not its tree section
    with pytest.raises(ValueError, match="n_segments"):
        _tree("tiny", 0, n_segments=64)
    with pytest.raises(ValueError, match="trunk_fork_lo"):
        _tree("tiny", 0, trunk_fork_lo=0.8, trunk_fork_hi=0.5)
    with pytest.raises(ValueError, match="n_particles"):
        # 120 branches of at least 3 particles each cannot make 50 particles
        _tree("tiny", 0, n_particles=50, branch_levels=4)


def test_show_tree_command_writes_a_png(tmp_path):
    from qgmg.cli import main

    out = tmp_path / "tree.png"
    assert main(["show-tree", "--preset", "tiny", "--seed", "2", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
