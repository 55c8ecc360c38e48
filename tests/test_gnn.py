"""The Encode-Process-Decode core: batching, permutation equivariance, locality of messages,
the fused inference kernels, and the gather plan's backward."""

import numpy as np
import pytest
import torch

from qgmg.models import gnn, precision
from qgmg.models.gnn import EncodeProcessDecode, gather_bag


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
    if not precision.fused_linear_available(dtype):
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
    assert mlps and all(m.linear is precision.fused_linear for m in mlps)
    plain_mlps = [m for m in plain.modules() if isinstance(m, gnn.MLP)]
    assert all(m.linear is precision.plain_linear for m in plain_mlps)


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


def test_gather_sum_backward_equals_indexing_gradients():
    # The gather plan's own backward (one sparse matmul) gives indexing's gradients (1e-5).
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
