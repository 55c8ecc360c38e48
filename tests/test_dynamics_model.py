"""The GNN dynamics model on the tiny tree: rollouts through ``GNNDynamics`` (shapes, pins,
chunking, equilibrium, bf16), flat batches of mixed graphs, shared rest twins, checkpoints."""

import numpy as np
import pytest
import torch
from dynamics_helpers import dyn_model, near_branch, override, tiny_setup
from dynamics_helpers import state as make_state

from qgmg.models.dynamics import DYNAMICS_FORMAT, load_dynamics, save_dynamics
from qgmg.models.gnn_dynamics import GNNDynamics


@pytest.fixture(scope="module")
def tiny():
    return tiny_setup()


def test_rollout_shapes_pins_effector_and_chunking(tiny):
    cfg, tree, res = tiny
    model = dyn_model(cfg, tree)
    state = make_state(tree, cfg, near_branch(tree, cfg))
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
    from qgmg.sim.state import State

    cfg, tree, res = tiny
    model = dyn_model(cfg, tree, seed=3)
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
    cfg, tree, res = tiny
    model = dyn_model(cfg, tree)
    state = make_state(tree, cfg, near_branch(tree, cfg))
    acts = torch.full((4, 6, 3), 0.01)
    om = np.ones(8, np.int8)
    f32 = GNNDynamics(model, res, cfg.sim, tree, device="cpu", bf16=False).rollout(state, om, acts)
    b16 = GNNDynamics(model, res, cfg.sim, tree, device="cpu", bf16=True).rollout(state, om, acts)
    start = torch.from_numpy(state.pos[0, f32.particles])
    motion = (f32.positions - start).norm(dim=-1).mean()
    diff = (b16.positions - f32.positions).norm(dim=-1).mean()
    assert diff < 0.05 * motion


def test_rollout_rejects_bad_input(tiny):
    from qgmg.sim.state import State

    cfg, tree, res = tiny
    dyn = GNNDynamics(dyn_model(cfg, tree), res, cfg.sim, tree, device="cpu")
    state = make_state(tree, cfg, near_branch(tree, cfg))
    with pytest.raises(ValueError, match="K=8"):
        dyn.rollout(state, np.ones(7, np.int8), torch.zeros(2, 3, 3))
    with pytest.raises(ValueError, match="B=1"):
        dyn.rollout(State.concat([state, state]), np.ones(8, np.int8), torch.zeros(2, 3, 3))
    with pytest.raises(ValueError, match="actions"):
        dyn.rollout(state, np.ones(8, np.int8), torch.zeros(2, 3))


def test_checkpoint_round_trip_gives_identical_outputs(tiny, tmp_path):
    cfg, tree, res = tiny
    model = dyn_model(cfg, tree, seed=5)
    rng = np.random.default_rng(1)
    stats = {}
    for kind, size in model.stats_sizes().items():
        mean, std = rng.normal(0.1, 0.05, size), rng.uniform(0.2, 0.6, size)
        stats[kind] = {"mean": mean.tolist(), "std": std.tolist()}
    model.set_stats(stats)
    path = save_dynamics(tmp_path / "m.pt", model, cfg, meta={"epoch": 3})
    loaded, cfg2, meta = load_dynamics(path)
    assert cfg2 == cfg and meta == {"epoch": 3}
    torch.testing.assert_close(loaded.target_norm.std, model.target_norm.std, atol=0, rtol=0)
    state = make_state(tree, cfg, near_branch(tree, cfg))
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
        save_dynamics(tmp_path / "x.pt", model, override(cfg, "model.latent=8"))
    # The model's history is the state's: a config with another one is refused, not padded.
    with pytest.raises(ValueError, match=r"cfg\.sim\.velocity_history=3, the model's history 5"):
        save_dynamics(tmp_path / "x.pt", model, override(cfg, "sim.velocity_history=3"))
    short = override(cfg, "sim.velocity_history=3").sim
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

    from qgmg import config

    cfg, tree, res = tiny
    model = dyn_model(cfg, tree, seed=6)
    v1 = {
        "format": "qgmg.dynamics",
        "format_version": 1,
        "data_schema_version": 1,
        "config": config.dumps(cfg),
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


def test_dynamics_on_a_mixed_batch_equals_per_graph(tiny):
    # Graphs of different ω and sizes in one flat batch give each graph's own outputs (1e-5).
    from qgmg.graph import GraphBuilder, make_graph

    cfg, tree, res = tiny
    model = dyn_model(cfg, tree, seed=2)
    builder = GraphBuilder(tree, res, cfg.graph, cfg.sim)
    geo = (builder.axis, builder.half_length, builder.contact_radius)
    oms = [np.ones(8, np.int8), np.zeros(8, np.int8), np.array([0, 1, 1, 0, 1, 0, 0, 1], np.int8)]
    states = [make_state(tree, cfg, near_branch(tree, cfg) + 0.01 * i, seed=i) for i in range(3)]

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


def test_shared_rest_twins_give_each_graphs_own_output(tiny):
    # Samples of one ω share one rest twin in training (forward_twinned with twin rows): the
    # outputs equal forward() with each graph's own twin (1e-5).
    from qgmg.graph import GraphBuilder, make_graph, rest_graph

    cfg, tree, res = tiny
    model = dyn_model(cfg, tree, seed=3)
    builder = GraphBuilder(tree, res, cfg.graph, cfg.sim)
    geo = (builder.axis, builder.half_length, builder.contact_radius)
    a, b = np.ones(8, np.int8), np.array([0, 1, 1, 0, 1, 0, 0, 1], np.int8)
    oms = [a, b, a, a]
    states = [make_state(tree, cfg, near_branch(tree, cfg) + 0.01 * i, seed=i) for i in range(4)]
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
