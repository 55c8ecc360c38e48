"""The generator's validation split by trajectory, label subsets, and the experiment trainer API
(``qgmg.trainers.train_generator(..., seed=, fraction=, out=)``)."""

from __future__ import annotations

import json
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch

from qgmg import config, trainers
from qgmg.models.generator_split import split_indices, trajectory_subset
from qgmg.models.query_graph import QueryLayout
from qgmg.models.train_generator import GeneratorData, GeneratorTask
from qgmg.models.train_generator import fit_generator as train_arrays
from qgmg.sim.tree import make_tree
from qgmg.store import Run

pytestmark = pytest.mark.usefixtures("one_torch_thread")

# Two quick epochs of the tiny generator: these tests compare runs, they do not need learning.
_QUICK = {"generator.max_epochs": 2, "generator.plot_every": 100}


@pytest.fixture(scope="module")
def cfg() -> config.Config:
    return config.preset("tiny", _QUICK)


@pytest.fixture(scope="module")
def tree(cfg):
    return make_tree(cfg.tree)


def _trajectories(n_traj: int, seed: int, lo: int = 2, hi: int = 6) -> np.ndarray:
    """Trajectory ids (sparse, shuffled rows) of n_traj trajectories of lo..hi queries each."""
    rng = np.random.default_rng(seed)
    ids = rng.choice(10_000, n_traj, replace=False)
    groups = np.repeat(ids, rng.integers(lo, hi + 1, n_traj))
    return rng.permutation(groups).astype(np.int64)


def _data(tree, groups: np.ndarray, seed: int, n_classes: int = 3) -> GeneratorData:
    """Random queries near rest, one per entry of ``groups``; a class per trajectory mostly
    (one query in five takes another), ω* a function of the class."""
    rng = np.random.default_rng(seed)
    n, p, k = len(groups), tree.n_particles, tree.n_segments
    _, of_group = np.unique(groups, return_inverse=True)
    labels = rng.integers(0, n_classes, of_group.max() + 1)[of_group]
    flip = rng.random(n) < 0.2
    labels[flip] = rng.integers(0, n_classes, flip.sum())
    s1 = (tree.rest[None] + rng.normal(0, 0.002, (n, p, 3))).astype(np.float32)
    sg = (s1 + rng.normal(0, 0.01, (n, p, 3))).astype(np.float32)
    ee1 = (tree.rest[rng.integers(0, p, n)] + 0.02).astype(np.float32)
    eeg = (ee1 + 0.05).astype(np.float32)
    om = np.zeros((n, k), np.int8)
    om[np.arange(n), 1 + labels % (k - 1)] = 1
    return GeneratorData(s1, sg, ee1, eeg, om, labels.astype(np.int64), groups)


# ---- the split -----------------------------------------------------------------------------


def test_split_holds_out_whole_trajectories_deterministically():
    groups = _trajectories(60, seed=1)
    n = len(groups)
    labels = np.random.default_rng(2).integers(0, 4, n)
    seen = []
    for seed in range(4):
        tr, va = split_indices(n, 0.1, seed, labels, groups)
        assert np.array_equal(np.sort(np.r_[tr, va]), np.arange(n))
        assert not set(groups[tr]) & set(groups[va])  # no trajectory on both sides
        assert abs(len(va) - round(0.1 * n)) <= 3  # within half the largest trajectory (6)
        again = split_indices(n, 0.1, seed, labels, groups)
        assert all(np.array_equal(a, b) for a, b in zip((tr, va), again, strict=True))
        seen.append(frozenset(groups[va].tolist()))
    assert len(set(seen)) == 4  # another seed holds out other trajectories
    # The same queries in another row order: the same trajectories held out.
    perm = np.random.default_rng(3).permutation(n)
    _, va_p = split_indices(n, 0.1, 0, labels[perm], groups[perm])
    assert frozenset(groups[perm][va_p].tolist()) == seen[0]
    # Without groups: the per-query split it always was.
    tr0, va0 = split_indices(n, 0.1, 0, labels)
    assert len(va0) == round(0.1 * n) and set(groups[tr0]) & set(groups[va0])


def test_split_by_trajectory_is_stratified_and_keeps_a_trajectory_of_every_class():
    # Class c's queries all come from the trajectories of class c: 30, 15 and 5 trajectories of
    # 4 queries, and one of its own for class 3.
    sizes = [30, 15, 5, 1]
    groups = np.arange(sum(sizes)).repeat(4)
    labels = np.repeat(np.arange(4), sizes).repeat(4)
    tr, va = split_indices(len(groups), 0.2, 0, labels, groups)
    assert np.bincount(labels[va], minlength=4).tolist() == [24, 12, 4, 0]  # 20% of each class
    assert set(labels[tr]) == {0, 1, 2, 3}
    # Where whole trajectories allow no more: each class keeps its last one for training.
    two = np.array([0, 0, 1, 1, 1, 2])
    tr, va = split_indices(6, 0.9, 0, np.zeros(6, int), two)
    assert len(np.unique(two[tr])) == 1 and len(va) >= 2
    assert not set(two[tr]) & set(two[va])
    tr, va = split_indices(5, 0.5, 0, None, np.full(5, 7))  # one trajectory: nothing held out
    assert len(va) == 0 and len(tr) == 5
    tr, va = split_indices(40, 0.0, 0, None, np.arange(40) // 4)
    assert len(va) == 0
    with pytest.raises(ValueError, match=r"groups must be \(N,\)"):
        split_indices(6, 0.1, 0, None, two[:5])


def test_the_task_splits_by_trajectory_and_a_resume_keeps_its_split(tree, cfg, tmp_path):
    layout = QueryLayout.from_tree(tree, cfg)
    data = _data(tree, _trajectories(12, seed=4), seed=5)
    task = GeneratorTask(data, layout, cfg, torch.device("cpu"))
    assert len(task.val_idx) > 0
    assert not set(data.groups[task.train_idx]) & set(data.groups[task.val_idx])
    one = train_arrays(
        data, layout, config.override(cfg, {"generator.max_epochs": 1}), tmp_path, progress=False
    )
    resumed = train_arrays(data, layout, cfg, tmp_path, progress=False)
    straight = train_arrays(data, layout, cfg, tmp_path / "straight", progress=False)
    assert one.epochs == 1 and resumed.resumed and resumed.metrics == straight.metrics
    assert resumed.metrics["n_val"] == len(task.val_idx)
    for a, b in zip(resumed.history, straight.history, strict=True):
        assert a["val_loss"] == pytest.approx(b["val_loss"], rel=1e-6)
    # Other trajectories for the same examples are other data: no resume of that split.
    moved = GeneratorData(**{**data.__dict__, "groups": data.groups[::-1].copy()})
    with pytest.raises(ValueError, match="other examples"):
        train_arrays(moved, layout, cfg, tmp_path, progress=False)


def test_groups_are_checked_and_fingerprinted(tree):
    data = _data(tree, _trajectories(5, seed=6), seed=7)
    p, k = tree.n_particles, tree.n_segments
    old = GeneratorData(*(getattr(data, f) for f in ("s1", "sg", "ee1", "eeg", "omega_star")))
    om = np.ascontiguousarray(old.omega_star, dtype=np.int8)
    head = json.dumps([list(old.s1.shape), list(om.shape)]).encode()
    assert old.fingerprint() == zlib.crc32(om.tobytes(), zlib.crc32(head))  # as it always was
    assert data.fingerprint() != old.fingerprint()
    with pytest.raises(ValueError, match=r"groups must be \(N,\)"):
        GeneratorData(**{**data.__dict__, "groups": data.groups[:-1]}).check(p, k)
    with pytest.raises(ValueError, match="groups must be integer"):
        GeneratorData(**{**data.__dict__, "groups": data.groups * 0.5}).check(p, k)
    part = data.take(np.array([3, 1]))
    assert np.array_equal(part.groups, data.groups[[3, 1]]) and len(part) == 2
    assert np.array_equal(part.s1, data.s1[[3, 1]])
    assert np.array_equal(part.labels, data.labels[[3, 1]])


# ---- label subsets -------------------------------------------------------------------------


def test_label_fractions_are_nested_seeded_whole_trajectories():
    groups = _trajectories(80, seed=8)
    n = len(groups)
    for seed in (0, 1):
        subsets = {f: trajectory_subset(groups, f, seed) for f in (0.1, 0.25, 0.5, 0.75, 1.0)}
        assert np.array_equal(subsets[1.0], np.arange(n))
        kept = {f: set(groups[rows].tolist()) for f, rows in subsets.items()}
        for f, rows in subsets.items():
            assert abs(len(rows) - f * n) <= 3, (f, len(rows))  # half the largest trajectory
            assert set(np.flatnonzero(np.isin(groups, list(kept[f])))) == set(rows)  # whole
        fs = sorted(kept)
        assert all(kept[a] <= kept[b] for a, b in zip(fs, fs[1:], strict=False))  # nested
        assert np.array_equal(trajectory_subset(groups, 0.25, seed), subsets[0.25])
    by_seed = [set(groups[trajectory_subset(groups, 0.5, seed)]) for seed in (0, 1)]
    assert by_seed[0] != by_seed[1]  # another seed, other trajectories
    assert len(trajectory_subset(groups, 1 / n, 0)) >= 1
    with pytest.raises(ValueError, match="fraction"):
        trajectory_subset(groups, 0.5 / n, 0)


# ---- the trainer API over a run ------------------------------------------------------------


def _stored(data: GeneratorData, folder, cfg: config.Config) -> Run:
    """A run holding ``data`` as what ``trainers.generator_data`` reads (it reads a run through
    ``qgmg.data.LabelDataset``): one queries shard, in order, and a feasible stage-2 row each
    (the other state arrays zero); ``run.data`` keeps what it was built from."""
    run = Run.create(str(folder / "run"), config.to_dict(cfg), seed=cfg.seed)
    n, p = data.s1.shape[:2]
    h = cfg.sim.velocity_history
    arrays = {"s1_pos": data.s1, "sg_pos": data.sg, "s1_ee_pos": data.ee1, "sg_ee_pos": data.eeg}
    for pre in ("s1", "sg"):
        arrays[f"{pre}_vel"] = np.zeros((n, p, 3), np.float32)
        arrays[f"{pre}_ee_hist"] = np.zeros((n, h, 3), np.float32)
        arrays[f"{pre}_vel_hist"] = np.zeros((n, p, h, 3), np.float32)
    arrays["actions"], arrays["action_len"] = np.zeros((n, 1, 3), np.float32), np.ones(n, np.int32)
    run.write_arrays("queries", "a0", arrays)
    rows, labels = [], []
    for i in range(n):
        qid, c = f"train-{i}-1", int(data.labels[i])
        rows.append(
            {
                **{"query_id": qid, "run_seed": cfg.seed, "tree_id": 0, "t_window": 1},
                **{"trajectory_id": int(data.groups[i]), "query_class": [c], "target": 0},
                **{"query_class_label": f"class-{c}", "moved_fraction": 0.0, "split": "train"},
                **{"max_displacement": 0.0, "array_shard": "a0", "array_index": i},
            }
        )
        labels.append(
            {
                **{"query_id": qid, "omega_star": data.omega_star[i].tolist(), "c_star": 0.0},
                **{"history": [], "feasible": True, "reason": None, "seeds": 1, "n_mpc": 1},
                **{"prior_cost": 0.0, "nothing_cost": 0.0, "stop_reason": "grace"},
                **{"wall_s": 0.0, "traj_shard": None, "traj_index": None},
            }
        )
    run.write_rows("queries", "a0", rows)
    run.write_rows("stage2", "s0", labels)
    run.data = data
    return run


@pytest.fixture(scope="module")
def run(cfg, tree, tmp_path_factory):
    data = _data(tree, _trajectories(16, seed=9), seed=10)
    return _stored(data, tmp_path_factory.mktemp("run"), cfg)


@pytest.fixture(scope="module")
def pipeline(cfg, run):
    """The pipeline's model: the defaults, into the run's own folder."""
    return trainers.train_generator(cfg, run)


def _weights(folder) -> dict[str, torch.Tensor]:
    return trainers.load_generator(folder).net.state_dict()


def test_generator_data_reads_each_querys_trajectory(run):
    data = trainers.generator_data(run)
    assert data.groups.dtype == np.int64 and np.array_equal(data.groups, run.data.groups)
    assert np.array_equal(data.omega_star, run.data.omega_star)


def test_the_default_seed_is_the_configs_and_the_pipelines_model(cfg, run, pipeline, tmp_path):
    own = Path(run.root) / "models/generator"
    assert (own / "best.pt").exists()
    n = len(run.data)
    assert pipeline["seed"] == cfg.seed and pipeline["fraction"] == 1.0
    assert pipeline["examples"] == n and pipeline["trajectories"] == 16
    same = trainers.train_generator(cfg, run, seed=cfg.seed, out=tmp_path / "same")
    for k, v in _weights(own).items():
        torch.testing.assert_close(_weights(tmp_path / "same")[k], v, atol=0, rtol=0)
    assert same["best_val"] == pipeline["best_val"] and same["metrics"] == pipeline["metrics"]
    # Another seed: other weights, recorded in the checkpoint's config, beside the run's model.
    before = (own / "best.pt").read_bytes()
    other = trainers.train_generator(cfg, run, seed=5, out=str(tmp_path / "five"))
    assert other["seed"] == 5 and other["examples"] == n
    five = trainers.load_generator(tmp_path / "five")
    assert five.cfg.seed == 5 and five.cfg == config.override(cfg, {"seed": 5})
    assert any(not torch.equal(five.net.state_dict()[k], v) for k, v in _weights(own).items())
    assert (own / "best.pt").read_bytes() == before  # the run's own model is untouched
    # A folder trained with one seed is not resumed with another.
    with pytest.raises(ValueError, match="seed 5, not 6"):
        trainers.train_generator(cfg, run, seed=6, out=tmp_path / "five")


def test_a_fraction_trains_on_nested_whole_trajectories(cfg, run, tmp_path):
    n = len(run.data)
    half = trainers.train_generator(cfg, run, seed=3, fraction=0.5, out=tmp_path / "half")
    rows = trajectory_subset(run.data.groups, 0.5, 3)
    assert half["fraction"] == 0.5 and half["seed"] == 3 and half["examples"] == len(rows)
    assert abs(half["examples"] - n / 2) <= 3 and half["trajectories"] < 16
    m = half["metrics"]
    assert m["n_train"] + m["n_val"] == len(rows)
    quarter = set(run.data.groups[trajectory_subset(run.data.groups, 0.25, 3)])
    assert quarter <= set(run.data.groups[rows])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"fraction": 0.0}, r"fraction must be in \(0, 1\]"),
        ({"fraction": 1.5}, r"fraction must be in \(0, 1\]"),
        ({"fraction": float("nan")}, r"fraction must be in \(0, 1\]"),
        ({"fraction": "0.5"}, "fraction must be a number"),
        ({"fraction": True}, "fraction must be a number"),
        ({"fraction": 1e-4}, "fraction=0.0001 of .* labels leaves less than one label"),
        ({"seed": -1}, r"seed must be in \[0, 2147483647\]"),
        ({"seed": 2**31}, r"seed must be in \[0, 2147483647\]"),
        ({"seed": 1.5}, "seed must be an integer"),
        ({"seed": True}, "seed must be an integer"),
        ({"out": "s3://bucket/models"}, "out must be a local folder"),
        ({"out": 3}, "out must be a local folder"),
    ],
)
def test_bad_arguments_raise_errors_naming_them(cfg, run, tmp_path, kwargs, match):
    kwargs.setdefault("out", tmp_path / "never")
    with pytest.raises(ValueError, match=match):
        trainers.train_generator(cfg, run, **kwargs)
    assert not (tmp_path / "never").exists()


def test_load_generator_needs_a_trained_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="best.pt"):
        trainers.load_generator(tmp_path)
