"""qgmg.data: the torch datasets over a tiny run (real interactions, schema-valid queries)."""

from __future__ import annotations

import os
import pickle
import uuid
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from qgmg import config
from qgmg.data import (
    DatasetError,
    InteractionDataset,
    InteractionGraphs,
    LabelDataset,
    QueryDataset,
    table_files,
)
from qgmg.graph import make_resolution
from qgmg.interactions import collect_interactions
from qgmg.models.interaction_data import InteractionSet
from qgmg.models.train_dynamics import DynamicsTask
from qgmg.records import labels_view
from qgmg.store import Run

pytestmark = pytest.mark.usefixtures("one_torch_thread")
SPLITS = ["train", "train", "train", "test", "train", "test"]  # of the six queries


@pytest.fixture(scope="module")
def tiny(taichi):
    """The tiny config, its tree, and two real interaction shards (3 trajectories each)."""
    from qgmg.sim.tree import make_tree
    from qgmg.sim.world import World

    cfg = config.preset("tiny")
    tree = make_tree(cfg.tree)
    res = make_resolution(tree, cfg.graph)
    w = World(tree, cfg.sim, batch=3)
    shards = []
    for seed in (1, 2):
        a = collect_interactions(w, res, cfg, np.random.default_rng(seed), 3)
        a.pop("n_unstable"), a.pop("n_no_start")
        shards.append(a)
    return cfg, tree, shards


def _query_arrays(rng, n: int, p: int, h: int, lengths: list[int]) -> dict[str, np.ndarray]:
    t = max(lengths)
    out = {}
    for pre in ("s1", "sg"):
        out[f"{pre}_pos"] = rng.standard_normal((n, p, 3)).astype(np.float32)
        out[f"{pre}_vel"] = rng.standard_normal((n, p, 3)).astype(np.float32)
        out[f"{pre}_ee_pos"] = rng.standard_normal((n, 3)).astype(np.float32)
        out[f"{pre}_ee_hist"] = rng.standard_normal((n, h, 3)).astype(np.float32)
        out[f"{pre}_vel_hist"] = rng.standard_normal((n, p, h, 3)).astype(np.float32)
    acts = np.zeros((n, t, 3), np.float32)
    for i, length in enumerate(lengths):
        acts[i, :length] = rng.standard_normal((length, 3))
    out["actions"], out["action_len"] = acts, np.asarray(lengths, np.int32)
    return out


def make_run(uri: str, tiny, *, labels: bool = True) -> Run:
    """A run with the two interaction shards, six queries in two array shards and (with
    ``labels``) a stage-2 row for each train query, one of them infeasible."""
    cfg, tree, shards = tiny
    run = Run.create(uri, config.to_dict(cfg), seed=cfg.seed)
    for i, a in enumerate(shards):
        run.write_arrays("interactions", f"i{i:05d}", a)
    rng = np.random.default_rng(5)
    h, p, k = cfg.sim.velocity_history, tree.n_particles, tree.n_segments
    rows, stage2 = [], []
    for s in range(2):
        lengths = [3 + s + j for j in range(3)]
        run.write_arrays("queries", f"traj-{s}", _query_arrays(rng, 3, p, h, lengths))
        for j in range(3):
            q = 3 * s + j
            qid = f"{SPLITS[q]}-{q}-{lengths[j]}"
            rows.append(
                {
                    "query_id": qid,
                    "run_seed": cfg.seed,
                    "tree_id": 0,
                    "trajectory_id": s,
                    "t_window": lengths[j],
                    "query_class": [j, k - 1],
                    "query_class_label": f"{j}-{k - 1}",
                    "target": 3,
                    "moved_fraction": 0.1 * q,
                    "max_displacement": 0.01 * q,
                    "split": SPLITS[q],
                    "array_shard": f"traj-{s}",
                    "array_index": j,
                }
            )
            if labels and SPLITS[q] == "train":
                stage2.append(_stage2_row(qid, q, k))
    run.write_rows("queries", "traj-0", rows[:3])
    run.write_rows("queries", "traj-1", rows[3:])
    if labels:
        run.write_rows("stage2", "s0", stage2)
    return run


def _stage2_row(qid: str, q: int, k: int) -> dict:
    feasible = q != 1
    return {
        "query_id": qid,
        "omega_star": [int(b) for b in np.binary_repr(q + 1, k)],
        "c_star": 0.001 * q,
        "history": [],
        "feasible": feasible,
        "reason": None if feasible else "no progress",
        "seeds": 2,
        "prior_cost": 0.002 * q,
        "nothing_cost": 0.003 * q,
        "stop_reason": "grace" if feasible else "infeasible",
        "n_mpc": 4,
        "wall_s": 1.0,
        "traj_shard": None,
        "traj_index": None,
    }


@pytest.fixture(scope="module")
def run(tiny, tmp_path_factory) -> Run:
    return make_run(str(tmp_path_factory.mktemp("data") / "run"), tiny)


# --------------------------------------------------------------------------------------------
# interactions
# --------------------------------------------------------------------------------------------


def test_interaction_items_are_the_trainers_samples_and_graphs(tiny, run):
    cfg, tree, shards = tiny
    ds = InteractionDataset(run)
    steps = cfg.interactions.steps_per_trajectory
    assert len(ds) == 6 * steps
    data = InteractionSet.from_shards(
        shards, tree.n_particles, cfg.sim.velocity_history, cfg.sim.dt
    )
    task = DynamicsTask(data, tree, cfg)
    i = 4 * steps + 7  # trajectory 4 (the second shard's second), step 7
    item = ds[i]
    assert (int(item["trajectory"]), int(item["step"])) == (4, 7)
    np.testing.assert_array_equal(item["pos"].numpy(), shards[1]["pos"][1, 7])
    np.testing.assert_array_equal(item["action"].numpy(), shards[1]["actions"][1, 7])
    np.testing.assert_array_equal(item["vel_hist"].numpy(), data.vseq[4, 4 + 7 : 7 - 1 : -1])
    assert item["vel_hist"].shape == (cfg.sim.velocity_history, len(shards[0]["particles"]), 3)
    # The collate builds exactly the rows the trainer builds for the same samples.
    pick = [0, 3, steps + 1, i, 5 * steps + steps - 1]
    got = InteractionGraphs(tree, cfg)([ds[j] for j in pick])
    g, acc, free = task.graph(ds.samples[pick])
    assert torch.equal(got["graph"].nodes, g.nodes) and torch.equal(got["graph"].edges, g.edges)
    assert torch.equal(got["graph"].globals, g.globals)
    assert torch.equal(got["accel"], acc) and torch.equal(got["free"], free)


def test_interaction_splits_are_the_trainers_and_partition_the_run(tiny, run):
    cfg, tree, shards = tiny
    train, val = InteractionDataset(run, "train"), InteractionDataset(run, "validation")
    data = InteractionSet.from_shards(
        shards, tree.n_particles, cfg.sim.velocity_history, cfg.sim.dt
    )
    task = DynamicsTask(data, tree, cfg)
    assert np.array_equal(train.trajectories, task.train_traj)
    assert np.array_equal(val.trajectories, task.val_traj)
    assert len(train) + len(val) == len(InteractionDataset(run))
    assert not set(train.trajectories) & set(val.trajectories) and len(val) > 0
    assert np.array_equal(train.samples, task.train_samples)


class _WhoReads(InteractionDataset):
    """Items that say which process read them and which process opened the run they used."""

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        item = super().__getitem__(i)
        self.handle.get()
        return {**item, "pid": torch.tensor(os.getpid()), "run_pid": torch.tensor(self.handle._pid)}


def test_dataloader_with_two_workers_gives_what_one_process_reads(run):
    ds = _WhoReads(run, cache_shards=1)
    serial = [ds[i] for i in ds.sampler(seed=3)]
    loader = DataLoader(ds, batch_size=8, sampler=ds.sampler(seed=3), num_workers=2)
    batches = list(loader)
    got = torch.cat([b["pos"] for b in batches])
    assert torch.equal(got, torch.stack([s["pos"] for s in serial]))
    steps = torch.cat([b["step"] for b in batches])
    assert torch.equal(steps, torch.stack([s["step"] for s in serial]))
    pids = torch.cat([b["pid"] for b in batches])
    assert len(set(pids.tolist())) == 2 and os.getpid() not in pids.tolist()
    assert torch.equal(pids, torch.cat([b["run_pid"] for b in batches]))  # each its own handle
    # A dataset travels without its handles or decoded shards (spawned workers, pickles).
    clone = pickle.loads(pickle.dumps(ds))
    assert clone.cache._lru == {} and clone.handle._run is None
    assert torch.equal(clone[5]["accel"], ds[5]["accel"])


def test_sampler_visits_every_item_once_a_shard_at_a_time(run):
    ds = InteractionDataset(run)
    order = list(ds.sampler(seed=1))
    assert sorted(order) == list(range(len(ds)))
    shards = ds.shard_of[order]
    assert (np.diff(shards) != 0).sum() == len(set(shards)) - 1  # each shard in one stretch
    s = ds.sampler(seed=1)
    s.set_epoch(1)
    assert list(s) != order and list(ds.sampler(shuffle=False)) == sorted(order)
    ds.cache.capacity = 1
    ds.clear_cache()
    ds.cache.reads = 0
    for i in order:
        ds[i]
    assert ds.cache.reads == 2  # one decode per shard per epoch


# --------------------------------------------------------------------------------------------
# queries and labels
# --------------------------------------------------------------------------------------------


def test_label_dataset_is_the_labels_view_with_its_arrays(run):
    ds = LabelDataset(run)
    view = labels_view(run).to_pylist()
    assert [r["query_id"] for r in view] == ds.query_ids and len(ds) == 3  # one infeasible
    item = ds[1]
    row = view[1]
    arrays = run.read_arrays("queries", row["array_shard"])
    np.testing.assert_array_equal(item["s1_pos"].numpy(), arrays["s1_pos"][row["array_index"]])
    np.testing.assert_array_equal(
        item["sg_vel_hist"].numpy(), arrays["sg_vel_hist"][row["array_index"]]
    )
    assert item["omega_star"].tolist() == row["omega_star"]
    assert item["c_star"].item() == pytest.approx(row["c_star"])
    assert item["query_class"].sum() == len(row["query_class"]) and bool(item["feasible"])
    everything = LabelDataset(run, feasible_only=False)
    assert len(everything) == 4 and not all(bool(everything[i]["feasible"]) for i in range(4))
    assert len(LabelDataset(run, split="train")) == 3
    batch = next(iter(DataLoader(ds, batch_size=3)))  # the default collate batches it
    assert batch["s1_pos"].shape[0] == 3 and batch["omega_star"].shape == (3, ds.k)


def test_query_dataset_splits_and_pads_actions(run):
    all_q, test_q = QueryDataset(run), QueryDataset(run, split="test")
    assert len(all_q) == 6 and len(test_q) == 2
    assert all(qid.startswith("test-") for qid in test_q.query_ids)
    item = all_q[4]
    assert item["actions"].shape == (int(item["action_len"]), 3) == (int(item["t_window"]), 3)
    batch = next(iter(DataLoader(all_q, batch_size=6, collate_fn=QueryDataset.collate)))
    lens = batch["action_len"]
    assert batch["actions"].shape == (6, int(lens.max()), 3)
    for j in range(6):
        assert torch.equal(batch["actions"][j, : lens[j]], all_q[j]["actions"])
        assert not batch["actions"][j, lens[j] :].any()


# --------------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------------


def test_bad_input_is_one_line_naming_the_run_and_the_shard(tiny, run, tmp_path):
    bare = Run.create(str(tmp_path / "bare"), config.to_dict(tiny[0]), seed=1)
    with pytest.raises(DatasetError, match=r"bare: no interaction shards"):
        InteractionDataset(bare)
    with pytest.raises(DatasetError, match=r"bare: table 'queries' is empty"):
        QueryDataset(bare)
    unlabelled = make_run(str(tmp_path / "unlabelled"), tiny, labels=False)
    with pytest.raises(DatasetError, match=r"unlabelled: table 'stage2' is empty; run stages"):
        LabelDataset(unlabelled)
    for make, split in ((InteractionDataset, "test"), (QueryDataset, "validation")):
        with pytest.raises(DatasetError, match=rf"run: .* has no split '{split}'; it holds"):
            make(run, split)
    # A corrupt shard: one line naming the run and the shard, and the shard set aside.
    broken = make_run(str(tmp_path / "broken"), tiny)
    ds = InteractionDataset(broken)
    rec = broken.shards("interactions", "arrays")[1]
    chunk = next(p for p in sorted(Path(broken.path(rec.path)).rglob("c/*")) if p.is_file())
    chunk.write_bytes(b"garbage" + chunk.read_bytes()[7:])
    with pytest.raises(DatasetError) as err:
        ds[len(ds) - 1]
    msg = str(err.value)
    assert "\n" not in msg and str(tmp_path / "broken") in msg and "'i00001'" in msg
    assert "checksum mismatch" in msg and "set aside" in msg
    assert broken.committed("interactions", "arrays") == {"i00000"}
    assert list(Path(broken.path("quarantine", mkdir=False)).rglob("i00001.json.*.json"))
    ds[0]  # the sound shard still reads


# --------------------------------------------------------------------------------------------
# other readers of the same tables
# --------------------------------------------------------------------------------------------


def test_hugging_face_polars_and_duckdb_read_the_tables(run, tmp_path, monkeypatch):
    datasets = pytest.importorskip("datasets")
    pl = pytest.importorskip("polars")
    duckdb = pytest.importorskip("duckdb")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_DATASETS_CACHE", str(tmp_path / "hf"))
    files = table_files(run, "queries")
    assert len(files) == 2 and all(f.endswith(".parquet") for f in files)
    want = run.read_table("queries").sort_by("query_id").to_pylist()
    hf = datasets.load_dataset(
        "parquet", data_files=files, split="train", cache_dir=str(tmp_path / "hf")
    )
    assert sorted(hf.to_list(), key=lambda r: r["query_id"]) == want
    assert pl.read_parquet(files).sort("query_id").to_dicts() == want
    got = duckdb.sql(f"SELECT * FROM read_parquet({files!r}) ORDER BY query_id")
    assert got.to_arrow_table().to_pylist() == want


# --------------------------------------------------------------------------------------------
# s3
# --------------------------------------------------------------------------------------------


def test_datasets_read_an_s3_run_as_a_local_one(tiny, run, tmp_path, monkeypatch):
    pytest.importorskip("moto")
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from servers import S3Server

    server = S3Server(tmp_path / "s3").start()
    for k, v in server.env.items():  # DataLoader's workers inherit them
        monkeypatch.setenv(k, v)
    try:
        server.bucket("qgmg-data")
        remote = make_run(f"s3://qgmg-data/runs/{uuid.uuid4().hex[:8]}", tiny)
        for make in (InteractionDataset, LabelDataset, QueryDataset):
            here, there = make(run), make(remote)
            assert len(here) == len(there)
            for i in (0, len(here) - 1):
                a, b = here[i], there[i]
                assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
        loader = DataLoader(InteractionDataset(remote), batch_size=16, num_workers=2)
        assert sum(len(b["step"]) for b in loader) == len(InteractionDataset(run))
    finally:
        server.stop()


# --------------------------------------------------------------------------------------------
# the trainers read through the datasets
# --------------------------------------------------------------------------------------------


def test_the_generators_examples_come_from_the_label_dataset_unchanged(run):
    from qgmg.trainers import generator_data, query_clouds

    data = generator_data(run)
    view = labels_view(run)  # what the trainer read before the datasets: the same examples
    rows = view.select(["array_shard", "array_index"]).to_pylist()
    got_all = (data.s1, data.sg, data.ee1, data.eeg)
    for got, want in zip(got_all, query_clouds(run, rows), strict=True):
        assert got.dtype == want.dtype and np.array_equal(got, want)
    assert data.omega_star.tolist() == view.column("omega_star").to_pylist()
    assert data.omega_star.dtype == np.int8
    assert data.groups.tolist() == view.column("trajectory_id").to_pylist()
    labels = view.column("query_class_label").to_pylist()
    codes = {lab: i for i, lab in enumerate(sorted(set(labels)))}
    assert data.labels.tolist() == [codes[lab] for lab in labels]


def test_the_dynamics_trainer_reads_the_shards_the_dataset_reads(tiny, run):
    cfg, tree, shards = tiny
    ds = InteractionDataset(run, shards=["i00001"], cache_shards=1)
    assert len(ds) == 3 * cfg.interactions.steps_per_trajectory
    (only,) = list(ds.shard_arrays())
    assert all(np.array_equal(only[k], shards[1][k]) for k in shards[1])
    with pytest.raises(DatasetError, match="interactions shard 'i00009' is not committed"):
        InteractionDataset(run, shards=["i00009"])


def test_the_readmes_training_loop_runs(run):
    text = (Path(__file__).parents[1] / "README.md").read_text()
    section = text[text.index("## Use the data") :]
    code = section[section.index("```python\n") + 10 :]
    code = code[: code.index("```")]
    assert "LabelDataset" in code and len(code.strip().splitlines()) <= 13
    code = code.replace('"runs/demo"', repr(run.uri)).replace("range(10)", "range(2)")
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    assert torch.isfinite(scope["loss"]) and scope["labels"].split == "train"
