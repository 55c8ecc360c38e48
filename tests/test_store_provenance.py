"""run.json: what a run was made with, and a restarted job refused unless it computes the same."""

from __future__ import annotations

import json
import multiprocessing

import pytest
from store_helpers import new_run, tiny_config

from qgmg.store import SCHEMA_VERSION, Run, StoreError


@pytest.fixture
def run(tmp_path) -> Run:
    return new_run(tmp_path)


def test_run_json_holds_config_versions_seed_and_schema_version(run):
    meta = json.loads(open(run.path("run.json")).read())
    assert meta["schema_version"] == SCHEMA_VERSION and meta["seed"] == 3
    assert meta["config"] == tiny_config() and meta["dims"] == {"K": 8, "H": 5}
    assert "pyarrow" in meta["versions"] and "zarr" in meta["versions"]
    assert "git" in meta and meta["schema_digest"].startswith("sha256:")
    again = Run.open(run.uri)
    assert again.config == run.config and again.seed == 3


def test_run_of_another_schema_version_or_config_is_refused(tmp_path, run):
    with pytest.raises(FileNotFoundError, match="no run.json"):
        Run.open(str(tmp_path / "empty"))
    other = tiny_config()
    other["tree"]["n_segments"] = 6
    with pytest.raises(StoreError, match="another config .*tree.n_segments"):
        Run.create(run.uri, other, seed=3)
    with pytest.raises(StoreError, match="seed 3, not 4"):
        Run.create(run.uri, tiny_config(), seed=4)
    with pytest.raises(StoreError, match="exist_ok=False"):
        Run.create(run.uri, tiny_config(), seed=3, exist_ok=False)
    assert Run.create(run.uri, tiny_config(), seed=3).seed == 3
    more_cpus = tiny_config()
    more_cpus["ray"]["num_cpus"] = 64  # how to compute, not what: resuming is fine
    assert Run.create(run.uri, more_cpus, seed=3).config["ray"]["num_cpus"] == 2
    meta = json.loads(open(run.path("run.json")).read())
    meta["schema_version"] = 5
    open(run.path("run.json"), "w").write(json.dumps(meta))
    with pytest.raises(StoreError, match=r"run.json: schema_version 5, this qgmg reads 1, 2, 3, 4"):
        Run.open(run.uri)


def _create_with_seed(uri: str, cfg: dict, seed: int) -> str:
    try:
        Run.create(uri, cfg, seed=seed)
        return "created"
    except StoreError as e:
        return str(e)


def test_a_run_written_before_a_key_was_renamed_resumes_under_the_new_name(tmp_path):
    old = tiny_config()
    old["stage2"]["seeds"] = old["stage2"].pop("repeats")  # as run.json said before the rename
    old["eval"]["n_timed"] = old["eval"].pop("n_alone")
    Run.create(str(tmp_path / "r"), old, seed=3)
    assert Run.create(str(tmp_path / "r"), tiny_config(), seed=3).config == old  # kept as stored
    other = tiny_config()
    other["stage2"]["repeats"] += 1  # the renamed key with another value is another config
    with pytest.raises(StoreError, match="another config .*stage2.repeats"):
        Run.create(str(tmp_path / "r"), other, seed=3)


def test_racing_creates_of_one_run_with_different_seeds_leave_exactly_one(tmp_path):
    ctx = multiprocessing.get_context("spawn")
    for attempt in range(3):
        uri = str(tmp_path / f"run{attempt}")
        with ctx.Pool(4) as pool:
            results = pool.starmap(_create_with_seed, [(uri, tiny_config(), s) for s in range(4)])
        winner = Run.open(uri).seed
        assert results[winner] == "created", results
        losers = [r for s, r in enumerate(results) if s != winner]
        assert all(f"existing run has seed {winner}" in r for r in losers), results
