"""The thin worker actor, used directly (no Ray): each unit of work stores what its stage module
computes, and the benchmarks run the same functions."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from qgmg import config, records

pytestmark = pytest.mark.usefixtures("one_torch_thread")

# The evidence rule (tiny's) and the contact segment kept in stage 1, so that both are exercised.
CFG = config.override(config.preset("tiny"), ["stage1.keep_contact=true"])


def _untrained_model(cfg: config.Config, tree):
    import torch

    from qgmg.models.dynamics import DynamicsModel

    torch.manual_seed(0)
    model = DynamicsModel(cfg.model, cfg.graph, tree.n_segments, cfg.sim.velocity_history)
    model.target_norm.set(np.zeros(3), np.full(3, 1e-4))  # untrained: 0.1 mm-scale moves
    return model


@pytest.fixture(scope="module")
def source(tmp_path_factory, taichi):
    """A tiny run holding one trajectory's queries and an untrained dynamics model; each test
    works on its own copy, so no test sees another's rows."""
    from qgmg.models.checkpoint import DYNAMICS_CKPT
    from qgmg.models.dynamics import save_dynamics
    from qgmg.sim.tree import make_tree
    from qgmg.store import Run
    from qgmg.workers import Worker

    root = tmp_path_factory.mktemp("workers") / "run"
    run = Run.create(str(root), config.to_dict(CFG), seed=CFG.seed)  # the benchmarks' run seed
    save_dynamics(run.path(DYNAMICS_CKPT), _untrained_model(CFG, make_tree(CFG.tree)), CFG)
    w = Worker(config.to_dict(CFG), str(root))
    out = w.queries({"shard_id": "q0", "trajectory_ids": [0], "stream": "train"})
    assert out["queries"] >= 1, "the tiny preset's trajectory 0 yielded no query"
    return root


@pytest.fixture
def worker(source, tmp_path):
    from qgmg.workers import Worker

    shutil.copytree(source, tmp_path / "run")
    return Worker(config.to_dict(CFG), str(tmp_path / "run"))


def _queries(w) -> list:
    ids = sorted(r["query_id"] for r in w.run.read_table("queries").to_pylist())
    return [records.query_from(w.run.load_query(q)) for q in ids]


def _dynamics(w, bf16: bool):
    """A GNNDynamics of the run's checkpoint of its own, not the worker's cached copy."""
    from qgmg.models.checkpoint import DYNAMICS_CKPT
    from qgmg.models.dynamics import load_dynamics
    from qgmg.models.gnn_dynamics import GNNDynamics

    model, _cfg, _meta = load_dynamics(w.run.path(DYNAMICS_CKPT, mkdir=False))
    return GNNDynamics(model, w.resolution, CFG.sim, w.tree, device="cpu", bf16=bf16)


def _timeless(row: dict) -> dict:
    return {k: v for k, v in row.items() if k != "wall_s"}


def test_stage2_stores_the_labels_the_benchmark_computes(worker):
    # benchmarks.optimize labels with label_queries around run_lockstep on worlds and a model
    # of its own: the worker's stored rows are exactly those labels.
    from benchmarks.optimize import Worlds, stage2_labels
    from qgmg.models.precision import resolve_bf16

    query = _queries(worker)[0]
    prior = np.ones(worker.tree.n_segments, np.int8)
    out = worker.stage2({"queries": [{"query_id": query.query_id, "omega_prior": prior.tolist()}]})
    dyn = _dynamics(worker, resolve_bf16(None, CFG.model, "cpu"))
    (label,) = stage2_labels(Worlds(worker.tree, CFG.sim), dyn, [query], [prior], CFG)
    (row,) = worker.run.read_table("stage2").to_pylist()
    want = records.stage2_row(query.query_id, label)
    assert _timeless(row) == _timeless(want)
    assert row["n_mpc"] == label.result.n_mpc == out["n_mpc"] >= CFG.stage2.r0
    # Every episode is stored, paired by seed index with the reference's.
    episodes = worker.run.read_table("stage2_episodes").to_pylist()
    untimed = [{k: v for k, v in e.items() if k != "planning_s"} for e in episodes]
    want_eps = records.stage2_episode_rows(query.query_id, label)
    assert untimed == [{k: v for k, v in e.items() if k != "planning_s"} for e in want_eps]
    assert len(episodes) == row["n_mpc"] and episodes[0]["reference"]
    assert {e["seed_index"] for e in episodes if not e["reference"]} <= {
        e["seed_index"] for e in episodes if e["reference"]
    }
    assert out["queries"] == [query.query_id] and out["feasible"] == int(label.feasible)


def test_stage1_stores_the_stage_modules_prior(worker):
    from qgmg.optimize.stage1 import query_prior
    from qgmg.queries import contact_omega

    query = _queries(worker)[0]
    out = worker.stage1({"query_id": query.query_id})
    # Stage 1 rolls float32 (stage1.bf16 off), from the run seed and the query id.
    want = query_prior(query, _dynamics(worker, False), worker.tree, CFG, worker.run.seed)
    (row,) = worker.run.read_table("stage1").to_pylist()
    assert _timeless(row) == _timeless(records.stage1_row(query.query_id, want))
    assert out["omega_prior"] == want.omega_prior.tolist()
    contact = contact_omega(worker.tree, CFG, query.s1.pos[0], query.s1.ee_pos[0])
    assert np.all(want.omega_prior >= contact)  # stage1.keep_contact holds the segment


def test_interactions_store_the_modules_shard(worker):
    from qgmg.interactions import collect_shard, shard_row
    from qgmg.sim.world import World

    out = worker.interactions({"shard_id": "i0", "batch": 1, "n": 2})
    world = World(worker.tree, CFG.sim, 1)
    arrays, dropped, why = collect_shard(world, worker.resolution, CFG, worker.run.seed, "i0", 2)
    stored = worker.run.read_arrays("interactions", "i0")
    assert sorted(stored) == sorted(arrays)
    for name, value in arrays.items():
        np.testing.assert_array_equal(np.asarray(stored[name]), value, err_msg=name)
    (row,) = worker.run.read_table("interactions").to_pylist()
    assert _timeless(row) == _timeless(shard_row("i0", arrays, dropped, worker.run.seed, 0.0))
    assert out == {"shard_id": "i0", "rows": row["rows"], "dropped": dropped, "reasons": why}


def test_a_failing_unit_stores_nothing(worker, monkeypatch, tmp_path):
    from qgmg import faults

    query = _queries(worker)[0]
    monkeypatch.setenv(faults.FAULT_ENV, str(tmp_path))
    (tmp_path / f"raise-{query.query_id}").write_text("1")
    with pytest.raises(RuntimeError, match=f"injected failure for {query.query_id}"):
        worker.stage1({"query_id": query.query_id})
    assert worker.run.read_table("stage1").num_rows == 0


def test_the_label_audit_reruns_an_omega_on_fresh_seeds(worker):
    # With omega* = 1^K, the audit's "star" and "full" episodes are the same episode (same
    # omega, same fresh seed): equal costs, one row each.
    from benchmarks.audit import audit_rows

    query = _queries(worker)[0]
    full = [1] * worker.tree.n_segments
    rows = audit_rows(
        worker, {"query_ids": [query.query_id], "seeds": 1, "omega_star": {query.query_id: full}}
    )
    assert [r["omega"] for r in rows] == ["star", "full"]
    assert rows[0]["final_cost"] == rows[1]["final_cost"] and np.isfinite(rows[0]["final_cost"])
