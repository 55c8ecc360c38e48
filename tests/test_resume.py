"""The resume bookkeeping on a real run without Ray: markers, identities, freshness, withdrawal."""

from __future__ import annotations

import pytest
from store_helpers import sample_rows

from qgmg import config, resume
from qgmg.store import Run


@pytest.fixture
def run(tmp_path) -> Run:
    return Run.create(str(tmp_path / "run"), config.to_dict(config.preset("tiny")), seed=3)


def _query_shard(run: Run, shard: str, seed: int = 0) -> None:
    rows = sample_rows("queries", 1, run.dims, seed=seed, prefix=shard)
    run.write_rows("queries", shard, rows)


def _finish(run: Run, stage: str, failed: int = 0) -> dict:
    return resume.mark_finished(run, stage, {"n": 1}, planned=2, failed=failed, committed=2)


def test_a_finished_stage_is_fresh_until_its_outputs_change(run):
    assert resume.marker(run, "queries") is None and not resume.is_fresh(run, "queries")
    _query_shard(run, "a")
    resume.mark_started(run, "queries")
    assert resume.marker(run, "queries")["complete"] is False
    assert not resume.is_fresh(run, "queries")  # started, never ended
    mark = _finish(run, "queries")
    assert mark == resume.marker(run, "queries") and mark["complete"] and mark["inputs"] == {}
    assert resume.is_fresh(run, "queries")
    resume.note_time(run, "queries", 1.5, 2.0)  # the card's figures: no part of freshness
    assert resume.marker(run, "queries")["wall_s"] == 1.5 and resume.is_fresh(run, "queries")
    _query_shard(run, "b", seed=1)  # its outputs now hold more than it left
    assert resume.identity(run, "queries") != mark["identity"]
    assert not resume.is_fresh(run, "queries")


def test_a_stage_with_failed_items_is_not_complete(run):
    _query_shard(run, "a")
    mark = _finish(run, "queries", failed=1)
    assert mark["complete"] is False and mark["failed"] == 1
    assert not resume.is_fresh(run, "queries")


def test_a_stage_whose_inputs_changed_is_stale_and_is_withdrawn(run):
    _query_shard(run, "a")
    _finish(run, "queries")
    run.write_bytes("models/dynamics/best.pt", b"weights")
    _finish(run, "train_dynamics")  # upstream of stage 1, with stage 1's other input
    assert resume.current_inputs(run, "stage2") is None  # stage 1 never ended
    run.write_rows("stage1", "s", sample_rows("stage1", 1, run.dims))
    mark = _finish(run, "stage1")
    assert set(mark["inputs"]) == {"queries", "train_dynamics"} and resume.is_fresh(run, "stage1")
    # The model's bytes change and its stage ends again: stage 1 ran on other inputs.
    run.write_bytes("models/dynamics/best.pt", b"other weights")
    assert not resume.is_fresh(run, "train_dynamics")
    _finish(run, "train_dynamics")
    assert not resume.inputs_match(run, "stage1", mark) and not resume.is_fresh(run, "stage1")
    resume.invalidate(run, "stage1")
    assert run.committed("stage1") == set()
    resume.invalidate(run, "train_dynamics")  # files removed
    assert not run.exists("models/dynamics/best.pt")


def test_the_report_reads_its_inputs_exact_identity(run):
    assert resume.READS_MEASURED == {"report"}
    run.write_rows("eval", "e", sample_rows("eval", 1, run.dims))
    mark = _finish(run, "evaluate")
    assert mark["exact"] != mark["identity"]  # the exact one counts measured times in
    assert resume.current_inputs(run, "report") == {"evaluate": mark["exact"]}
    assert set(resume.STAGES) == set(resume.UPSTREAM) == set(resume.OUTPUTS)
