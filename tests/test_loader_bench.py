"""benchmarks.loader's helpers on a tiny synthetic run (the figures themselves are not tested)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_data import make_run
from test_stats import _interactions

from benchmarks.loader import available, grow_run, line, make_dataset, measure
from qgmg import config
from qgmg.data import InteractionDataset, LabelDataset, QueryDataset

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def src(tmp_path_factory) -> str:
    from qgmg.sim.tree import make_tree

    cfg = config.preset("tiny")
    tree = make_tree(cfg.tree)
    rng = np.random.default_rng(0)
    h, k, t = cfg.sim.velocity_history, tree.n_segments, cfg.interactions.steps_per_trajectory
    shards = [_interactions(rng, 2, t, 5, h, k) for _ in range(2)]
    uri = str(tmp_path_factory.mktemp("bench") / "run")
    make_run(uri, (cfg, tree, shards))
    return uri


def test_a_grown_run_holds_the_same_samples_k_times(src, tmp_path):
    big = grow_run(src, str(tmp_path / "x3"), 3)
    assert available(big) == available(src) == ["interactions", "queries", "labels"]
    for make in (InteractionDataset, QueryDataset, LabelDataset):
        a, b = make(src), make(big)
        assert len(b) == 3 * len(a)
        for i in (0, len(a) - 1):
            x = a[i]
            copies = [
                j
                for j in range(len(b))
                if b.shard_ids[b.shard_of[j]].split("x")[0] == a.shard_ids[a.shard_of[i]]
                and b.row_of[j] == a.row_of[i]
            ]
            if make is InteractionDataset:  # same trajectory row, same step
                copies = [j for j in copies if int(b[j]["step"]) == int(x["step"])]
            assert len(copies) == 3
            for j in copies:
                y = b[j]
                assert all(torch.equal(x[k], y[k]) for k in x if k not in ("index", "trajectory"))


def test_the_in_memory_baseline_gives_the_streaming_items(src):
    for name in ("interactions", "queries", "labels"):
        stream, memory = make_dataset(name, src, False), make_dataset(name, src, True)
        assert len(stream) == len(memory) and memory.cache.shards.keys() == set(stream.shard_ids)
        for i in range(0, len(stream), 7):
            a, b = stream[i], memory[i]
            assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_case_measures_one_epoch_and_its_line_has_the_issues_keys(src):
    got = measure("queries", src, workers=0, in_memory=False, batch=4)
    assert got["samples"] == 6 and got["samples_per_s"] > 0 and got["peak_rss_gib"] > 0
    mem = measure("queries", src, workers=0, in_memory=True, batch=4)
    r = line("queries", "local", 0, 1, got, mem)
    assert set(r) >= {"bench", "dataset", "source", "workers", "samples_per_s"}
    assert set(r) >= {"in_memory_samples_per_s", "ratio", "peak_rss_gib"}
    assert r["bench"] == "loader"
    assert r["ratio"] == pytest.approx(got["samples_per_s"] / mem["samples_per_s"], abs=1e-3)


def test_peak_rss_counts_the_workers_too():
    import subprocess
    import sys

    from benchmarks.loader import PeakRSS

    with PeakRSS(every_s=0.01) as alone:
        pass
    code = "import time; b = bytearray(300 << 20); time.sleep(0.5)"
    with PeakRSS(every_s=0.01) as with_child:
        subprocess.run([sys.executable, "-c", code], check=True)
    assert with_child.gib - alone.gib > 0.25  # the child's 300 MiB
