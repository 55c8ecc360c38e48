"""The resume bookkeeping on a real run without Ray: markers, identities, freshness, withdrawal."""

from __future__ import annotations

import hashlib
import shutil

import pytest
from store_helpers import sample_rows

from qgmg import config, resume
from qgmg.store import Run
from qgmg.store import fs as sfs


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


# --------------------------------------------------------------------------------------------
# A copied or moved run, and markers of before identities named files by their path in the run
# --------------------------------------------------------------------------------------------


def _finished_run(run: Run) -> Run:
    """Every stage ended in order, each with outputs: shards, and the trainers' and the
    report's files (the outputs an identity names by path)."""
    files = {
        "train_dynamics": ("models/dynamics/best.pt", "models/dynamics/last.pt"),
        "train_generator": ("models/generator/best.pt",),
        "report": ("eval/report.md", "eval/plots/cost.png"),
    }
    for stage in resume.STAGES:
        for name in set(resume.OUTPUTS[stage].get("shards", ())) & set(run.tables()):
            run.write_rows(name, "s0", sample_rows(name, 1, run.dims, prefix=stage))
        for rel in files.get(stage, ()):
            run.write_bytes(rel, f"{stage} {rel}".encode())
        _finish(run, stage)
    assert all(resume.is_fresh(run, stage) for stage in resume.STAGES)
    return run


def _rerun_nothing(run: Run, monkeypatch) -> dict:
    """``run_stages`` over every stage of ``run`` with no stage allowed to run."""
    from qgmg import pipeline

    def redo(ctx):
        raise AssertionError("a fresh stage was run again")

    monkeypatch.setattr(pipeline, "STAGE_FUNCS", dict.fromkeys(resume.STAGES, redo))
    cfg = config.preset("tiny")
    return pipeline.run_stages(pipeline.Context(cfg=cfg, run=run, log=lambda m: None))


def test_a_copied_run_is_fresh_and_reruns_nothing(run, tmp_path, monkeypatch):
    _finished_run(run)
    copy = shutil.copytree(run.root, tmp_path / "elsewhere" / "run")
    moved = Run.open(str(copy))
    assert all(resume.is_fresh(moved, stage) for stage in resume.STAGES)
    assert resume.upgrade_markers(moved) == []  # today's markers need nothing
    result = _rerun_nothing(moved, monkeypatch)
    assert result["stages"] == dict.fromkeys(resume.STAGES, {"skipped": True})


def _old_identity(run: Run, stage: str, exact: bool = False) -> str:
    """``resume.identity`` as an earlier qgmg computed it: files named by their full path."""
    h = hashlib.sha256(stage.encode())
    out = resume.OUTPUTS[stage]
    for name in out.get("shards", ()):
        h.update(f"\nshards {name} {run.content_digest(name, exact=exact)}".encode())
    for rel in out.get("files", ()):
        h.update(f"\nfiles {rel}".encode())
        for path in resume._files_under(run, rel):
            h.update(f"\n{path} {sfs.sha256_hex(sfs.read_file(run.fs, path))}".encode())
    return "sha256:" + h.hexdigest()


def _write_old_markers(run: Run) -> None:
    """The markers as an earlier qgmg would have left the same run."""
    for stage in resume.STAGES:
        mark = resume.marker(run, stage)
        key = "exact" if stage in resume.READS_MEASURED else "identity"
        inputs = {up: _old_identity(run, up, key == "exact") for up in resume.UPSTREAM[stage]}
        old = _old_identity(run, stage), _old_identity(run, stage, True)
        earlier = {k: v for k, v in mark.items() if k != "paths"}  # an earlier qgmg wrote none
        run.write_json(
            resume.marker_name(stage),
            {**earlier, "identity": old[0], "exact": old[1], "inputs": inputs},
        )


def test_markers_of_full_path_identities_are_upgraded_where_the_run_was_written(run, monkeypatch):
    _finished_run(run)
    today = {stage: resume.marker(run, stage) for stage in resume.STAGES}
    _write_old_markers(run)
    assert resume.marker(run, "train_dynamics")["identity"] != today["train_dynamics"]["identity"]
    assert not resume.is_fresh(run, "train_dynamics")  # read as today's: stale
    # The stages that wrote files, and those that read them, have markers to upgrade.
    result = _rerun_nothing(run, monkeypatch)  # the pipeline upgrades them first
    assert result["stages"] == dict.fromkeys(resume.STAGES, {"skipped": True})
    assert {stage: resume.marker(run, stage) for stage in resume.STAGES} == today
    assert resume.upgrade_markers(run) == []  # once is enough


def test_old_markers_name_what_is_upgraded_and_a_moved_old_run_redoes_its_files(run, tmp_path):
    _finished_run(run)
    _write_old_markers(run)
    copy = shutil.copytree(run.root, tmp_path / "elsewhere" / "run")
    assert resume.upgrade_markers(run) == [
        "train_dynamics",
        "stage1",
        "train_generator",
        "evaluate",
        "report",
    ]
    # Moved before the upgrade: the old identities named files where they no longer are, so
    # what the stages left cannot be told from a change; the stages that wrote files redo.
    moved = Run.open(str(copy))
    resume.upgrade_markers(moved)
    stale = [stage for stage in resume.STAGES if not resume.is_fresh(moved, stage)]
    assert {"train_dynamics", "train_generator", "report"} <= set(stale)
    assert {"interactions", "queries"}.isdisjoint(stale)
