"""The Encode-Process-Decode core: batching, permutation equivariance, locality of messages."""

import numpy as np
import pytest
import torch

from qgmg.models.gnn import EncodeProcessDecode


def _random_graph(rng: np.random.Generator, n: int, e: int, fn: int, fe: int):
    s = rng.integers(0, n, e)
    r = rng.integers(0, n, e)
    nodes = torch.tensor(rng.normal(size=(n, fn)), dtype=torch.float32)
    edges = torch.tensor(rng.normal(size=(e, fe)), dtype=torch.float32)
    return nodes, edges, torch.tensor(s), torch.tensor(r)


def _net(mp_steps=3, global_in=0, seed=0):
    torch.manual_seed(seed)
    return EncodeProcessDecode(
        5, 4, 3, latent=16, mp_steps=mp_steps, mlp_layers=3, global_in=global_in
    ).eval()


def test_batched_forward_equals_per_graph_forwards():
    rng = np.random.default_rng(0)
    net = _net(global_in=2)
    graphs = [_random_graph(rng, n, e, 5, 4) for n, e in ((7, 20), (1, 0), (12, 40), (3, 6))]
    glob = torch.tensor(rng.normal(size=(len(graphs), 2)), dtype=torch.float32)
    with torch.no_grad():
        singles = [
            net(nd, ed, s, r, glob[i : i + 1], torch.zeros(len(nd), dtype=torch.long))
            for i, (nd, ed, s, r) in enumerate(graphs)
        ]
        offs = np.cumsum([0] + [len(g[0]) for g in graphs])
        nodes = torch.cat([g[0] for g in graphs])
        edges = torch.cat([g[1] for g in graphs])
        s = torch.cat([g[2] + int(o) for g, o in zip(graphs, offs[:-1], strict=True)])
        r = torch.cat([g[3] + int(o) for g, o in zip(graphs, offs[:-1], strict=True)])
        ng = torch.cat([torch.full((len(g[0]),), i) for i, g in enumerate(graphs)])
        out = net(nodes, edges, s, r, glob, ng)
    for i, single in enumerate(singles):
        torch.testing.assert_close(out[offs[i] : offs[i + 1]], single, atol=1e-5, rtol=1e-5)


def test_permuting_vertices_permutes_outputs():
    rng = np.random.default_rng(1)
    net = _net()
    nodes, edges, s, r = _random_graph(rng, 30, 90, 5, 4)
    perm = torch.tensor(rng.permutation(30))
    inv = torch.argsort(perm)  # new index of each old vertex
    eperm = torch.tensor(rng.permutation(90))
    with torch.no_grad():
        out = net(nodes, edges, s, r)
        out_p = net(nodes[perm], edges[eperm], inv[s[eperm]], inv[r[eperm]])
    torch.testing.assert_close(out_p, out[perm], atol=1e-5, rtol=1e-5)


def _path_graph(n: int):
    a = torch.arange(n - 1)
    s = torch.cat([a, a + 1])
    r = torch.cat([a + 1, a])
    torch.manual_seed(3)
    return torch.randn(n, 5), torch.randn(len(s), 4), s, r


@pytest.mark.parametrize("mp_steps", [1, 2])
def test_edge_messages_reach_exactly_mp_steps_hops(mp_steps):
    # Path 0-1-2-3-4-5; perturb the input of edge 1->2. After one step only its receiver 2 moves;
    # after two the edge's latent has been passed on to 2's other neighbour 3, not to 4 or 5.
    net = _net(mp_steps=mp_steps)
    nodes, edges, s, r = _path_graph(6)
    k = int(torch.nonzero((s == 1) & (r == 2))[0])
    edges2 = edges.clone()
    edges2[k] += 1.0
    with torch.no_grad():
        diff = (net(nodes, edges2, s, r) - net(nodes, edges, s, r)).abs().sum(1)
    changed = set(torch.nonzero(diff > 1e-6).flatten().tolist())
    assert changed == ({2} if mp_steps == 1 else {1, 2, 3})


def test_global_input_changes_outputs_and_is_required():
    rng = np.random.default_rng(2)
    net = _net(global_in=2)
    nodes, edges, s, r = _random_graph(rng, 10, 30, 5, 4)
    ng = torch.zeros(10, dtype=torch.long)
    with torch.no_grad():
        a = net(nodes, edges, s, r, torch.zeros(1, 2), ng)
        b = net(nodes, edges, s, r, torch.ones(1, 2), ng)
    assert (a - b).abs().max() > 1e-4
    with pytest.raises(ValueError, match="globals_"):
        net(nodes, edges, s, r)


def test_bad_shapes_raise_value_errors():
    net = _net()
    rng = np.random.default_rng(3)
    nodes, edges, s, r = _random_graph(rng, 10, 30, 5, 4)
    with pytest.raises(ValueError, match="nodes must be"):
        net(nodes[:, :4], edges, s, r)
    with pytest.raises(ValueError, match="edges must be"):
        net(nodes, edges[:, :3], s, r)
    with pytest.raises(ValueError, match="senders"):
        net(nodes, edges, s[:5], r)
    with pytest.raises(ValueError, match="latent"):
        EncodeProcessDecode(5, 4, 3, latent=0, mp_steps=1, mlp_layers=1)


def test_flops_grow_linearly_with_graph_size():
    net = _net()
    f1, f2 = net.flops(100, 400), net.flops(200, 800)
    assert f2 == 2 * f1 and f1 > 0


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_fused_inference_path_matches_the_plain_path(dtype):
    from qgmg.models import gnn

    if not gnn.fused_linear_available(dtype):
        # the choice falls back to the plain kernel here rather than failing at the first call
        assert not _net(global_in=2).to(dtype).use_fused_kernels()
        pytest.skip(f"this torch build or CPU has no oneDNN fused linear in {dtype}")
    rng = np.random.default_rng(4)
    plain = _net(global_in=2).to(dtype)
    fused = _net(global_in=2).to(dtype)
    assert fused.use_fused_kernels() and not plain.use_fused_kernels(False)
    nodes, edges, s, r = _random_graph(rng, 40, 120, 5, 4)
    glob, ng = torch.randn(1, 2), torch.zeros(40, dtype=torch.long)
    args = (nodes.to(dtype), edges.to(dtype), s, r, glob.to(dtype), ng)
    train_out = plain(*args)  # grad enabled: the plain path trains
    with torch.inference_mode():
        fast = fused(*args)
        slow = plain(*args)
    tol = 1e-5 if dtype == torch.float32 else 3e-2
    torch.testing.assert_close(fast.float(), slow.float(), atol=tol, rtol=tol)
    torch.testing.assert_close(slow, train_out.detach(), atol=0, rtol=0)
    # the choice is made once, on the modules: every hidden layer took it
    mlps = [m for m in fused.modules() if isinstance(m, gnn.MLP)]
    assert mlps and all(m.linear is gnn.fused_linear for m in mlps)
    assert all(m.linear is gnn.plain_linear for m in plain.modules() if isinstance(m, gnn.MLP))


def test_global_update_reaches_across_the_graph_in_one_step():
    # Path 0-1-...-9; perturb node 0. Two steps without a global update reach node 2; with it the
    # global latent, updated after the first step, carries the change to every node.
    n = 10
    a = torch.arange(n - 1)
    s, r = torch.cat([a, a + 1]), torch.cat([a + 1, a])
    torch.manual_seed(0)
    nodes, edges = torch.randn(n, 5), torch.randn(len(s), 4)
    nodes2 = nodes.clone()
    nodes2[0] += 1.0
    glob, ng = torch.zeros(1, 2), torch.zeros(n, dtype=torch.long)
    for update, expected in ((False, {0, 1, 2}), (True, set(range(n)))):
        torch.manual_seed(1)
        net = EncodeProcessDecode(5, 4, 3, 16, 2, 2, global_in=2, global_update=update).eval()
        with torch.no_grad():
            diff = (net(nodes2, edges, s, r, glob, ng) - net(nodes, edges, s, r, glob, ng)).abs()
        assert set(torch.nonzero(diff.sum(1) > 1e-6).flatten().tolist()) == expected
    with pytest.raises(ValueError, match="global_update"):
        EncodeProcessDecode(5, 4, 3, 16, 1, 2, global_in=0, global_update=True)


# --------------------------------------------------------------------------------------------
# The dynamics model on the tiny tree
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny():
    from qgmg import config as C
    from qgmg.graph import make_resolution
    from qgmg.sim.tree import make_tree

    torch.set_num_threads(1)
    cfg = C.preset("tiny")
    tree = make_tree(cfg.tree)
    res = make_resolution(tree, cfg.graph)
    return cfg, tree, res


def _dyn_model(cfg, tree, seed=0):
    from qgmg.models.dynamics import DynamicsModel

    torch.manual_seed(seed)
    model = DynamicsModel(cfg.model, cfg.graph, tree.n_segments, cfg.sim.velocity_history).eval()
    model.target_norm.set(torch.zeros(3), torch.full((3,), 1e-3))  # small, sane accelerations
    return model


def _state(tree, cfg, ee, seed=0, scale=0.002):
    from qgmg.sim.state import State

    rng = np.random.default_rng(seed)
    p, h = tree.n_particles, cfg.sim.velocity_history
    free = ~tree.pinned[:, None]
    return State(
        pos=(tree.rest + rng.normal(0, scale, (p, 3)) * free)[None],
        vel=np.zeros((1, p, 3)),
        ee_pos=np.asarray(ee, np.float32)[None],
        ee_hist=rng.normal(0, 0.1, (1, h, 3)),
        vel_hist=(rng.normal(0, 0.02, (p, h, 3)) * free[:, :, None])[None],
    )


def _near_branch(tree, cfg):
    free = np.flatnonzero(~tree.pinned)
    p = free[np.argsort(tree.rest[free, 2])[int(0.8 * len(free))]]
    return tree.rest[p] + np.array([0.0, -cfg.sim.capsule_radius, 0.0], np.float32)


def test_rollout_shapes_pins_effector_and_chunking(tiny):
    from qgmg.models.dynamics import GNNDynamics

    cfg, tree, res = tiny
    model = _dyn_model(cfg, tree)
    state = _state(tree, cfg, _near_branch(tree, cfg))
    om = np.array([1, 0, 1, 1, 0, 1, 0, 1], np.int8)
    acts = torch.tensor(np.random.default_rng(0).normal(0, 0.03, (6, 4, 3)), dtype=torch.float32)
    outs = []
    for chunk in (1, 4, 64):
        dyn = GNNDynamics(model, res, cfg.sim, tree, device="cpu", bf16=False, chunk_graphs=chunk)
        outs.append(dyn.rollout(state, om, acts))
    ro = outs[0]
    v = res.n_vertices(om)
    assert ro.positions.shape == (6, 4, v, 3)
    np.testing.assert_array_equal(ro.particles, res.vertices(om))
    for other in outs[1:]:  # graphs in one flat batch do not interact
        torch.testing.assert_close(other.positions, ro.positions, atol=1e-5, rtol=1e-5)
    pinned = torch.from_numpy(tree.pinned[ro.particles])
    start = torch.from_numpy(state.pos[0, ro.particles])
    assert pinned.any()
    assert (ro.positions[:, :, pinned] == start[pinned]).all()
    assert (ro.positions[:, :, ~pinned] != start[~pinned]).any()
    # the same sequence twice gives the same prediction; different sequences differ
    dyn = GNNDynamics(model, res, cfg.sim, tree, device="cpu", bf16=False)
    same = dyn.rollout(state, om, acts[[0, 0]])
    torch.testing.assert_close(same.positions[0], same.positions[1])
    assert (ro.positions[0] - ro.positions[1]).abs().max() > 0


def test_rest_pose_is_an_exact_equilibrium(tiny):
    # The prediction is anchored at the rest pose: at rest with the capsule far away and still,
    # nothing moves, for any weights.
    from qgmg.models.dynamics import GNNDynamics
    from qgmg.sim.state import State

    cfg, tree, res = tiny
    model = _dyn_model(cfg, tree, seed=3)
    p, h = tree.n_particles, cfg.sim.velocity_history
    far = np.array([5.0, 5.0, 5.0], np.float32)
    rest = State(
        tree.rest[None], np.zeros((1, p, 3)), far[None], np.zeros((1, h, 3)), np.zeros((1, p, h, 3))
    )
    dyn = GNNDynamics(model, res, cfg.sim, tree, device="cpu", bf16=False)
    for om in (np.ones(8, np.int8), np.zeros(8, np.int8)):
        ro = dyn.rollout(rest, om, torch.zeros(3, 5, 3))
        expected = torch.from_numpy(tree.rest[ro.particles])
        assert (ro.positions == expected).all()


def test_bf16_rollout_stays_close_to_fp32(tiny):
    from qgmg.models.dynamics import GNNDynamics

    cfg, tree, res = tiny
    model = _dyn_model(cfg, tree)
    state = _state(tree, cfg, _near_branch(tree, cfg))
    acts = torch.full((4, 6, 3), 0.01)
    om = np.ones(8, np.int8)
    f32 = GNNDynamics(model, res, cfg.sim, tree, device="cpu", bf16=False).rollout(state, om, acts)
    b16 = GNNDynamics(model, res, cfg.sim, tree, device="cpu", bf16=True).rollout(state, om, acts)
    start = torch.from_numpy(state.pos[0, f32.particles])
    motion = (f32.positions - start).norm(dim=-1).mean()
    diff = (b16.positions - f32.positions).norm(dim=-1).mean()
    assert diff < 0.05 * motion


def test_model_bf16_means_bf16_only_where_the_cpu_runs_it_natively(tiny, monkeypatch):
    from qgmg.models import dynamics

    cfg, tree, res = tiny
    model = _dyn_model(cfg, tree)
    assert model.model_cfg.bf16
    cases = [({"avx2", "fma"}, False), ({"avx2", "amx_bf16"}, True), ({"avx512_bf16"}, True)]
    for flags, native in cases:
        monkeypatch.setattr(dynamics, "cpu_flags", lambda flags=flags: frozenset(flags))
        dyn = dynamics.GNNDynamics(model, res, cfg.sim, tree, device="cpu")
        assert dyn.bf16 is native
        dtype = next(dyn.model.net.parameters()).dtype
        assert dtype == (torch.bfloat16 if native else torch.float32)
        # an explicit request is obeyed whatever the CPU
        assert dynamics.GNNDynamics(model, res, cfg.sim, tree, device="cpu", bf16=True).bf16
    from qgmg import config as C

    off = C.override(cfg, ["model.bf16=false"])
    monkeypatch.setattr(dynamics, "cpu_flags", lambda: frozenset({"amx_bf16"}))
    model_off = _dyn_model(off, tree)
    assert not dynamics.GNNDynamics(model_off, res, off.sim, tree, device="cpu").bf16


def test_gnn_dynamics_chooses_its_kernels_once_on_its_own_copy(tiny, monkeypatch):
    from qgmg.models import gnn
    from qgmg.models.dynamics import GNNDynamics

    cfg, tree, res = tiny
    model = _dyn_model(cfg, tree)
    dyn = GNNDynamics(model, res, cfg.sim, tree, device="cpu", bf16=True)
    assert dyn.fused == gnn.fused_linear_available(torch.bfloat16)
    kernel = gnn.fused_linear if dyn.fused else gnn.plain_linear
    assert all(m.linear is kernel for m in dyn.model.modules() if isinstance(m, gnn.MLP))
    # The caller's model is left as it was: float32, plain kernels, so it can still train.
    assert dyn.model is not model and next(model.net.parameters()).dtype == torch.float32
    assert all(m.linear is gnn.plain_linear for m in model.modules() if isinstance(m, gnn.MLP))
    # In float32 the fused kernel pays with AVX-512 only, on large batches only (sized_linear);
    # on AVX2 it is slower on small batches and no faster on large ones.
    for flags, kernel in (({"avx2", "fma"}, gnn.plain_linear), ({"avx512f"}, gnn.sized_linear)):
        monkeypatch.setattr(gnn, "cpu_flags", lambda flags=flags: frozenset(flags))
        if not gnn.fused_linear_available(torch.float32):
            kernel = gnn.plain_linear
        f32 = GNNDynamics(model, res, cfg.sim, tree, device="cpu", bf16=False)
        assert f32.fused is (kernel is not gnn.plain_linear)
        assert gnn.fastest_linear(torch.float32) is kernel
        assert all(m.linear is kernel for m in f32.model.modules() if isinstance(m, gnn.MLP))


def test_sized_kernel_agrees_with_the_plain_one_below_and_above_its_threshold():
    from qgmg.models import gnn

    torch.manual_seed(0)
    lin = torch.nn.Linear(16, 8)
    rows_tried = [3, gnn._FUSED_F32_MIN_ROWS - 1]
    if gnn.fused_linear_available(torch.float32):
        rows_tried += [gnn._FUSED_F32_MIN_ROWS, 3000]
    else:  # a torch build without oneDNN's fused linear never gets the sized kernel
        assert gnn.fastest_linear(torch.float32) is gnn.plain_linear
    for rows in rows_tried:
        x = torch.randn(rows, 16)
        for relu in (True, False):
            with torch.no_grad():
                got = gnn.sized_linear(x, lin, relu)
                want = gnn.plain_linear(x, lin, relu)
            assert got.shape == (rows, 8)
            torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


def test_rollout_rejects_bad_input(tiny):
    from qgmg.models.dynamics import GNNDynamics
    from qgmg.sim.state import State

    cfg, tree, res = tiny
    dyn = GNNDynamics(_dyn_model(cfg, tree), res, cfg.sim, tree, device="cpu")
    state = _state(tree, cfg, _near_branch(tree, cfg))
    with pytest.raises(ValueError, match="K=8"):
        dyn.rollout(state, np.ones(7, np.int8), torch.zeros(2, 3, 3))
    with pytest.raises(ValueError, match="B=1"):
        dyn.rollout(State.concat([state, state]), np.ones(8, np.int8), torch.zeros(2, 3, 3))
    with pytest.raises(ValueError, match="actions"):
        dyn.rollout(state, np.ones(8, np.int8), torch.zeros(2, 3))


def test_checkpoint_round_trip_gives_identical_outputs(tiny, tmp_path):
    from qgmg.models.dynamics import (
        DYNAMICS_FORMAT,
        GNNDynamics,
        RunningStats,
        load_dynamics,
        save_dynamics,
    )

    cfg, tree, res = tiny
    model = _dyn_model(cfg, tree, seed=5)
    rng = np.random.default_rng(1)
    stats = []
    for norm in (model.node_norm, model.edge_norm, model.global_norm, model.target_norm):
        rs = RunningStats(norm.mean.numel())
        rs.add(rng.normal(0.1, 0.5, (50, norm.mean.numel())))
        stats.append(rs)
    model.set_stats(*stats)
    path = save_dynamics(tmp_path / "m.pt", model, cfg, meta={"epoch": 3})
    loaded, cfg2, meta = load_dynamics(path)
    assert cfg2 == cfg and meta == {"epoch": 3}
    torch.testing.assert_close(loaded.target_norm.std, model.target_norm.std, atol=0, rtol=0)
    state = _state(tree, cfg, _near_branch(tree, cfg))
    acts = torch.full((3, 4, 3), 0.005)
    om = np.array([1, 1, 0, 0, 1, 1, 0, 0], np.int8)
    a = GNNDynamics(model, res, cfg.sim, tree, device="cpu", bf16=False).rollout(state, om, acts)
    b = GNNDynamics(loaded, res, cfg.sim, tree, device="cpu", bf16=False).rollout(state, om, acts)
    assert torch.equal(a.positions, b.positions)
    # the file holds only tensors and plain data: it loads with weights_only
    blob = torch.load(path, weights_only=True)
    assert blob["data_schema_version"] == DYNAMICS_FORMAT.data_schema
    assert blob["format_version"] == DYNAMICS_FORMAT.version == 2
    assert blob["model"] == {"n_segments": 8} and "resume" not in blob
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        load_dynamics(tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="config sections"):
        save_dynamics(tmp_path / "x.pt", model, _override(cfg, "model.latent=8"))
    # The model's history is the state's: a config with another one is refused, not padded.
    with pytest.raises(ValueError, match=r"cfg\.sim\.velocity_history=3, the model's history 5"):
        save_dynamics(tmp_path / "x.pt", model, _override(cfg, "sim.velocity_history=3"))
    short = _override(cfg, "sim.velocity_history=3").sim
    with pytest.raises(ValueError, match=r"sim\.velocity_history=3: the model reads 5"):
        GNNDynamics(model, res, short, tree, device="cpu")
    future = dict(blob, format_version=99)
    torch.save(future, tmp_path / "future.pt")
    with pytest.raises(ValueError, match="format_version 99; this code reads 2"):
        load_dynamics(tmp_path / "future.pt")


def test_a_version_1_dynamics_checkpoint_still_loads(tiny, tmp_path):
    # Version 1 (before the shared checkpoint layout) kept K at the top level and meta as JSON;
    # its weights are the same, so runs trained before still plan.
    import json

    from qgmg import config as C
    from qgmg.models.dynamics import load_dynamics

    cfg, tree, res = tiny
    model = _dyn_model(cfg, tree, seed=6)
    v1 = {
        "format": "qgmg.dynamics",
        "format_version": 1,
        "data_schema_version": 1,
        "config": C.dumps(cfg),
        "n_segments": 8,
        "state_dict": model.state_dict(),
        "meta": json.dumps({"epoch": 4, "val_loss": 0.5}),
        "extra": {},
    }
    torch.save(v1, tmp_path / "v1.pt")
    loaded, cfg2, meta = load_dynamics(tmp_path / "v1.pt")
    assert cfg2 == cfg and meta == {"epoch": 4, "val_loss": 0.5}
    for k, v in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v)


def _override(cfg, item):
    from qgmg import config as C

    return C.override(cfg, [item])


def test_running_stats_and_standardiser():
    from qgmg.models.dynamics import RunningStats, Standardiser

    rng = np.random.default_rng(0)
    x = rng.normal([1.0, -2.0], [0.5, 3.0], (4000, 2))
    rs = RunningStats(2)
    rs.add(x[:1000])
    rs.add(torch.from_numpy(x[1000:]))
    mean, std = rs.result()
    np.testing.assert_allclose(mean, x.mean(0), rtol=1e-9)
    np.testing.assert_allclose(std, x.std(0), rtol=1e-9)
    norm = Standardiser(2, eps=1e-6)
    norm.set(mean, np.array([0.0, std[1]]))  # a constant feature: std floored, finite
    y = norm(torch.tensor(x[:5], dtype=torch.float32))
    assert torch.isfinite(y).all()
    torch.testing.assert_close(norm.inverse(y), torch.tensor(x[:5], dtype=torch.float32))
    with pytest.raises(ValueError, match="no rows"):
        RunningStats(2).result()
    with pytest.raises(ValueError, match="finite"):
        norm.set(np.array([np.nan, 0.0]), np.ones(2))


def test_dynamics_on_a_mixed_batch_equals_per_graph(tiny):
    # Graphs of different ω and sizes in one flat batch give each graph's own outputs (1e-5).
    from qgmg.graph import GraphBuilder, make_graph

    cfg, tree, res = tiny
    model = _dyn_model(cfg, tree, seed=2)
    builder = GraphBuilder(tree, res, cfg.graph, cfg.sim)
    geo = (builder.axis, builder.half_length, builder.contact_radius)
    oms = [np.ones(8, np.int8), np.zeros(8, np.int8), np.array([0, 1, 1, 0, 1, 0, 0, 1], np.int8)]
    states = [_state(tree, cfg, _near_branch(tree, cfg) + 0.01 * i, seed=i) for i in range(3)]

    def graph(omegas, sts):
        batch = builder.batch(omegas)
        rows = [builder.state_rows(builder.batch([o]), s) for o, s in zip(omegas, sts, strict=True)]
        pos = torch.cat([r[0] for r in rows])
        vel = torch.cat([r[1] for r in rows])
        act = torch.tensor([[0.01, 0.0, 0.0]] * len(omegas))
        return make_graph(batch, pos, vel, act, *geo)

    with torch.no_grad():
        together = model(graph(oms, states))
        g = graph(oms, states)
        assert (g.edges[:, 8] == 1).any()  # the capsule touches: contact edges and globals
        for i, (om, st) in enumerate(zip(oms, states, strict=True)):
            alone = model(graph([om], [st]))
            piece = g.batch.split(together, objects_only=False)[i]
            torch.testing.assert_close(piece, alone, atol=1e-5, rtol=1e-5)


def test_gather_sum_backward_equals_indexing_gradients():
    # The gather plan's own backward (one sparse matmul) gives indexing's gradients (1e-5).
    from qgmg.models.gnn import gather_bag

    torch.manual_seed(0)
    v, e, g = 50, 300, 4
    s, r, eg = torch.randint(0, v, (e,)), torch.randint(0, v, (e,)), torch.randint(0, g, (e,))
    a, b, c = (torch.randn(n, 6, requires_grad=True) for n in (v, v, g))
    plan = gather_bag([s, r, eg], [v, v, g])
    y = plan.sum(torch.cat([a, b, c]))
    gy = torch.randn_like(y)
    y.backward(gy)
    ours = [t.grad.clone() for t in (a, b, c)]
    for t in (a, b, c):
        t.grad = None
    plain = a[s] + b[r] + c[eg]
    plain.backward(gy)
    torch.testing.assert_close(y, plain, atol=1e-5, rtol=1e-5)
    for got, t in zip(ours, (a, b, c), strict=True):
        torch.testing.assert_close(got, t.grad, atol=1e-5, rtol=1e-5)
    with torch.no_grad():  # no gradient wanted: the plain embedding_bag path, same sums
        torch.testing.assert_close(plan.sum(torch.cat([a, b, c])), plain)


def test_shared_rest_twins_give_each_graphs_own_output(tiny):
    # Samples of one ω share one rest twin in training (forward_twinned with twin rows): the
    # outputs equal forward() with each graph's own twin (1e-5).
    from qgmg.graph import GraphBuilder, make_graph, rest_graph

    cfg, tree, res = tiny
    model = _dyn_model(cfg, tree, seed=3)
    builder = GraphBuilder(tree, res, cfg.graph, cfg.sim)
    geo = (builder.axis, builder.half_length, builder.contact_radius)
    a, b = np.ones(8, np.int8), np.array([0, 1, 1, 0, 1, 0, 0, 1], np.int8)
    oms = [a, b, a, a]
    states = [_state(tree, cfg, _near_branch(tree, cfg) + 0.01 * i, seed=i) for i in range(4)]
    batch = builder.batch(oms)
    rows = [builder.state_rows(builder.batch([o]), s) for o, s in zip(oms, states, strict=True)]
    act = torch.tensor([[0.01, 0.0, 0.0]] * 4)
    g = make_graph(
        batch, torch.cat([r[0] for r in rows]), torch.cat([r[1] for r in rows]), act, *geo
    )
    twins_batch = builder.batch([a, b])
    which = np.array([0, 1, 0, 0])  # each graph's twin in twins_batch
    ng = batch.node_graph.numpy()
    local = np.arange(batch.n_nodes) - batch.node_offsets[ng]
    twin_rows = torch.from_numpy(twins_batch.node_offsets[which[ng]] + local)
    twins = rest_graph(twins_batch, cfg.sim.velocity_history)
    with torch.no_grad():
        torch.testing.assert_close(
            model.forward_twinned(g, twins, twin_rows), model(g), atol=1e-5, rtol=1e-5
        )
