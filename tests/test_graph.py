"""BuildGraph: vertex choice per ω, connectivity, features, contact edges, batching."""

import numpy as np
import pytest
import torch

from qgmg import config
from qgmg.graph import (
    EDGE_FEATURES,
    GraphBuilder,
    check_omega,
    farthest_point_sampling,
    knn_connected,
    knn_edges,
    make_resolution,
    n_components,
)
from qgmg.graph.resolution import allocate
from qgmg.sim.state import State
from qgmg.sim.tree import make_tree


@pytest.fixture(scope="module")
def setup():
    cfg = config.preset("tiny")
    tree = make_tree(cfg.tree)
    res = make_resolution(tree, cfg.graph)
    return cfg, tree, res, GraphBuilder(tree, res, cfg.graph, cfg.sim)


def _all_omegas(k):
    return [np.array([(i >> j) & 1 for j in range(k)], dtype=np.int8) for i in range(2**k)]


def _rest_state(tree, ee_pos, h=5, vel_scale=0.0, seed=0):
    rng = np.random.default_rng(seed)
    p = tree.n_particles
    return State(
        pos=tree.rest[None].copy(),
        vel=np.zeros((1, p, 3)),
        ee_pos=np.asarray(ee_pos, dtype=np.float32)[None],
        ee_hist=rng.normal(size=(1, h, 3)) * vel_scale,
        vel_hist=rng.normal(size=(1, p, h, 3)) * vel_scale,
    )


def test_full_resolution_size_and_representatives(setup):
    cfg, tree, res, _ = setup
    k = tree.n_segments
    assert res.n_vertices(np.ones(k, int)) == cfg.graph.n_full_vertices
    assert res.n_vertices(np.zeros(k, int)) == k
    for s in range(k):
        members = np.flatnonzero(tree.segment == s)
        assert len(res.full[s]) >= 1 and np.isin(res.full[s], members).all()
        centroid = tree.rest[members].mean(0)
        nearest = members[np.argmin(np.linalg.norm(tree.rest[members] - centroid, axis=1))]
        assert res.rep[s] == nearest
    # Full subsets are in proportion to segment sizes (largest remainder, >= 1 each).
    sizes = np.bincount(tree.segment, minlength=k)
    assert (
        np.abs(np.array([len(f) for f in res.full]) - sizes / sizes.sum() * 48).max() < 1.0 + 1e-9
    )


def test_vertex_count_and_order_for_every_omega(setup):
    _, tree, res, _ = setup
    for om in _all_omegas(tree.n_segments):
        v = res.vertices(om)
        expected = sum(len(res.full[s]) if om[s] else 1 for s in range(len(om)))
        assert len(v) == expected == res.n_vertices(om)
        assert ((v >= 0) & (v < tree.n_particles)).all() and len(np.unique(v)) == len(v)
        assert (np.diff(tree.segment[v]) >= 0).all()  # ordered by segment
        collapsed = np.flatnonzero(om == 0)
        assert np.isin(res.rep[collapsed], v).all()


def test_graph_is_connected_and_bidirectional_for_every_omega(setup):
    _, tree, res, builder = setup
    for om in _all_omegas(tree.n_segments):
        t = builder.topology(om)
        assert n_components(t.n_vertices, t.senders, t.receivers) == 1
        assert (t.senders != t.receivers).all()
        fwd = set(zip(t.senders.tolist(), t.receivers.tolist(), strict=True))
        assert fwd == set(zip(t.receivers.tolist(), t.senders.tolist(), strict=True))
        assert len(fwd) == t.n_edges  # no repeats
        # k grows only where the graph is split, so the graph stays sparse for every ω
        assert t.n_edges <= 2 * (builder.graph_cfg.knn_k + 1) * t.n_vertices
        np.testing.assert_array_equal(t.particles, res.vertices(om))
    assert builder.topology(np.ones(8, int)) is builder.topology(np.ones(8, bool))  # cached


def test_knn_grows_k_until_connected():
    # Two far clusters: 2-NN connects each but not both; the smaller cluster's vertex nearest to
    # the other grows its k until it reaches across, every other vertex keeps k = 2.
    x = np.concatenate([np.arange(6.0), 100.0 + np.arange(4.0)])  # two lines far apart
    pts = np.stack([x, np.zeros(10), np.zeros(10)], 1)
    s, r, k = knn_connected(pts, 2)
    assert n_components(10, s, r) == 1 and k == 4
    base_s, _ = knn_edges(pts, 2)
    # only x=100 grew (k 2 -> 4): its 3rd and 4th neighbours (x=103 and x=5), both directions
    assert len(s) == len(base_s) + 4
    assert {(6, 5), (5, 6), (6, 9)} <= set(zip(s.tolist(), r.tolist(), strict=True))


def test_union_find_labels_components_by_their_smallest_node():
    from qgmg.union_find import connected_components

    rng = np.random.default_rng(0)
    for n, e in ((1, 0), (12, 6), (50, 40), (200, 150)):
        edges = rng.integers(0, n, size=(e, 2))
        labels = connected_components(n, edges)
        # reference: grow each component from its smallest node by breadth-first search
        adj = {i: set() for i in range(n)}
        for i, j in edges.tolist():
            adj[i].add(j)
            adj[j].add(i)
        want = np.full(n, -1)
        for start in range(n):
            if want[start] >= 0:
                continue
            want[start], todo = start, [start]
            while todo:
                for j in adj[todo.pop()]:
                    if want[j] < 0:
                        want[j] = start
                        todo.append(j)
        np.testing.assert_array_equal(labels, want)
        # the labels do not depend on the order or direction of the edges
        shuffled = edges[rng.permutation(len(edges))][:, ::-1]
        np.testing.assert_array_equal(connected_components(n, shuffled), labels)
    assert connected_components(3, np.zeros((0, 2), np.int64)).tolist() == [0, 1, 2]
    with pytest.raises(ValueError, match=r"\(E, 2\)"):
        connected_components(3, np.array([0, 1, 2]))
    with pytest.raises(ValueError, match=r"outside \[0, 3\)"):
        connected_components(3, np.array([[0, 3]]))


def test_bad_omega_names_expected_k(setup):
    _, tree, res, builder = setup
    neg, wide = -np.ones(8, int), np.full(8, 257)  # 257 would cast to int8 as 1
    bad_values = (neg, wide, np.full(8, 2, np.uint8))
    for bad in (np.ones(7, int), *bad_values, np.ones(8, float), [[1] * 8], "11111111"):
        with pytest.raises(ValueError, match="K=8|\\(8,\\)"):
            check_omega(bad, 8)
    with pytest.raises(ValueError, match="8"):
        builder.topology(np.ones(9, int))
    assert check_omega([1, 0, 1, 0, 1, 0, 1, 0], 8).dtype == np.int8
    ok = np.array([1, 0, 0, 0, 0, 0, 0, 1])
    for good in (ok.astype(bool), ok.astype(np.uint8), ok.astype(np.int64)):
        np.testing.assert_array_equal(check_omega(good, 8), ok)


def test_features_follow_the_state(setup):
    cfg, tree, res, builder = setup
    state = _rest_state(tree, ee_pos=[2.0, 2.0, 2.0], vel_scale=0.1)
    om = np.array([1, 0, 1, 1, 0, 1, 0, 1])
    g = builder.build(state, om, action=np.array([[0.01, -0.02, 0.005]]))
    t = builder.topology(om)
    v, h, k = t.n_vertices, cfg.sim.velocity_history, tree.n_segments
    assert g.nodes.shape == (v + 1, builder.node_in) and g.edges.shape[1] == EDGE_FEATURES
    np.testing.assert_array_equal(g.particles[:v].numpy(), t.particles)
    assert g.particles[v] == -1
    torch.testing.assert_close(g.pos[:v], torch.from_numpy(tree.rest[t.particles]))
    torch.testing.assert_close(g.pos[v], torch.tensor([2.0, 2.0, 2.0]))  # capsule far away
    dt = cfg.sim.dt
    vel = torch.from_numpy(state.vel_hist[0, t.particles] * dt)
    torch.testing.assert_close(g.nodes[:v, 6 : 6 + 3 * h], vel.reshape(v, -1))
    seg_onehot = g.nodes[:v, 6 + 3 * h : 6 + 3 * h + k]
    np.testing.assert_array_equal(seg_onehot.argmax(1).numpy(), tree.segment[t.particles])
    np.testing.assert_array_equal(g.nodes[:v, 6 + 3 * h + k].numpy(), om[t.segment] == 0)
    # Never an action on object rows; the capsule reaches no vertex, so its row (position,
    # velocities, action) and the globals are zero: it cannot act on the tree.
    assert (g.nodes[:, -3:] == 0).all()
    assert (g.nodes[v, :3] == 0).all() and (g.globals == 0).all()
    # At rest with the capsule far away: no contact edges, zero strain on every mesh edge.
    assert len(g.senders) == t.n_edges
    assert g.edges[:, 4:8].abs().max() < 1e-6


def test_contact_edges_use_the_capsule_axis_segment(setup):
    cfg, tree, res, builder = setup
    om = np.ones(8, int)
    t = builder.topology(om)
    target = t.rest[t.n_vertices // 2]
    axis = builder.axis
    r = cfg.graph.contact_radius
    perp = np.cross(axis, [0.0, 0.0, 1.0] if abs(axis[2]) < 0.9 else [1.0, 0.0, 0.0])
    perp /= np.linalg.norm(perp)
    # Along the axis, within the half length: the vertex is contacted although the centre is far.
    along = target + axis * (cfg.sim.capsule_half_length + 0.5 * r)
    # The same centre distance sideways is beyond the contact radius.
    side = target + perp * (cfg.sim.capsule_half_length + 0.5 * r)

    def contacts(ee):
        g = builder.build(_rest_state(tree, ee), om, action=np.array([[0.01, 0.0, -0.01]]))
        c = g.edges[:, 8] == 1
        return g, set(g.receivers[c].tolist()) | set(g.senders[c].tolist())

    idx = t.n_vertices // 2
    g, near = contacts(along)
    assert idx in near and t.n_vertices in near
    # touching: the effector row and the globals carry the capsule's position and action
    torch.testing.assert_close(g.nodes[t.n_vertices, -3:], torch.tensor([0.01, 0.0, -0.01]))
    torch.testing.assert_close(g.globals[0, :3], torch.from_numpy(along.astype(np.float32)))
    c = g.edges[:, 8] == 1
    # contact edges come in both directions with opposite displacements
    assert c.sum() % 2 == 0 and c.sum() > 0
    d_in = g.edges[c][: c.sum() // 2, :3]
    d_out = g.edges[c][c.sum() // 2 :, :3]
    torch.testing.assert_close(d_in, -d_out)
    assert (g.edges[c, 3] < r).all()
    _, near_side = contacts(side)
    assert idx not in near_side


def test_batch_of_mixed_omegas_unbatches(setup):
    _, tree, res, builder = setup
    oms = [np.ones(8, int), np.zeros(8, int), np.array([1, 0, 0, 1, 1, 0, 0, 1])]
    batch = builder.batch(oms)
    assert batch.n_graphs == 3
    pieces = batch.split(batch.particles)
    for om, piece in zip(oms, pieces, strict=True):
        np.testing.assert_array_equal(piece.numpy(), res.vertices(om))
    # every edge stays within its graph
    ng = batch.node_graph
    assert (ng[batch.mesh_senders] == ng[batch.mesh_receivers]).all()
    assert batch.effector.tolist() == (batch.node_offsets[1:] - 1).tolist()
    # each graph's rows and edges are those of the graph batched alone, shifted to its offset
    start, edge = 0, 0
    for om in oms:
        one = builder.batch([om])
        n, e = one.n_nodes, len(one.mesh_senders)
        for name in ("particles", "static", "rest", "free"):
            torch.testing.assert_close(getattr(batch, name)[start : start + n], getattr(one, name))
        torch.testing.assert_close(batch.mesh_rest[edge : edge + e], one.mesh_rest)
        torch.testing.assert_close(batch.mesh_senders[edge : edge + e], one.mesh_senders + start)
        d = one.rest[one.mesh_senders] - one.rest[one.mesh_receivers]
        torch.testing.assert_close(one.mesh_rest, torch.cat([d, d.norm(dim=1, keepdim=True)], 1))
        start, edge = start + n, edge + e
    assert (start, edge) == (batch.n_nodes, len(batch.mesh_senders))


def test_batched_state_builds_one_graph_per_env(setup):
    _, tree, res, builder = setup
    s1 = _rest_state(tree, [2.0, 0.0, 0.0], vel_scale=0.1, seed=1)
    s2 = _rest_state(tree, [0.0, 2.0, 0.0], vel_scale=0.1, seed=2)
    both = State.concat([s1, s2])
    om = np.array([0, 1, 1, 0, 1, 0, 1, 1])
    g = builder.build(both, om)
    singles = [builder.build(s, om) for s in (s1, s2)]
    n = singles[0].nodes.shape[0]
    torch.testing.assert_close(g.nodes[:n], singles[0].nodes)
    torch.testing.assert_close(g.nodes[n:], singles[1].nodes)


def test_fps_spreads_points_and_allocate_sums():
    rng = np.random.default_rng(0)
    pts = rng.uniform(size=(500, 3))
    idx = farthest_point_sampling(pts, 20)
    chosen = pts[idx]
    d = np.linalg.norm(chosen[:, None] - chosen[None], axis=-1) + np.eye(20) * 9
    rand = pts[rng.choice(500, 20, replace=False)]
    dr = np.linalg.norm(rand[:, None] - rand[None], axis=-1) + np.eye(20) * 9
    assert d.min() > dr.min()
    out = allocate(np.array([100, 10, 1, 1]), 20)
    assert out.sum() == 20 and (out >= 1).all() and (out <= [100, 10, 1, 1]).all()
    with pytest.raises(ValueError):
        farthest_point_sampling(pts, 0)


def test_lift_is_identity_at_full_and_exact_for_rigid_motion(setup):
    _cfg, tree, resolution, _builder = setup
    k = tree.n_segments
    ones, zeros = np.ones(k, np.int8), np.zeros(k, np.int8)
    ref = np.asarray(tree.rest, dtype=np.float64)
    full = resolution.vertices(ones)
    pos = ref[full] + np.random.default_rng(0).normal(0, 0.01, (len(full), 3))
    np.testing.assert_array_equal(resolution.lift(ones, pos, ref), pos)
    shift = np.array([0.03, -0.01, 0.02])
    coarse = ref[resolution.vertices(zeros)] + shift
    np.testing.assert_allclose(resolution.lift(zeros, coarse, ref), ref[full] + shift)
    with pytest.raises(ValueError, match="positions for ω"):
        resolution.lift(zeros, pos, ref)
