"""The resume bookkeeping of a run's stages: what each reads and writes, and its end markers.

A stage that ends leaves ``stages/<name>.json``: how many items it planned and committed, the
identity of its outputs (a digest of what they hold, not a token minted at each finish) and the
identities of the stages it read. A stage is fresh when it completed on the current identities
of its upstream stages and its outputs still have the identity it left; one whose inputs changed
is withdrawn (``invalidate``) and redone. An identity names files by their path in the run, so
a run copied or moved elsewhere is still fresh; markers written when identities named files by
their full path are read in today's names by ``upgrade_markers``. The pipeline
(``qgmg.pipeline``) runs the stages; this module only keeps their records.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable
from typing import Any

from qgmg.store import Run
from qgmg.store import fs as sfs

STAGES: tuple[str, ...] = (
    "interactions",
    "train_dynamics",
    "queries",
    "stage1",
    "stage2",
    "train_generator",
    "evaluate",
    "report",
)
UPSTREAM: dict[str, tuple[str, ...]] = {
    "interactions": (),
    "train_dynamics": ("interactions",),
    "queries": (),
    "stage1": ("queries", "train_dynamics"),
    "stage2": ("stage1",),
    "train_generator": ("stage2",),
    "evaluate": ("queries", "train_dynamics", "train_generator"),
    "report": ("evaluate",),
}
# What each stage writes, the one description of it: the shards it commits and the files it
# writes. Its identity is a digest of their content; when redone on new inputs it clears those
# shards and removes those files (when merely interrupted, it resumes over what it committed).
OUTPUTS: dict[str, dict[str, tuple[str, ...]]] = {
    "interactions": {"shards": ("interactions",)},
    "train_dynamics": {"files": ("models/dynamics",)},
    "queries": {"shards": ("queries",)},
    "stage1": {"shards": ("stage1",)},
    "stage2": {"shards": ("stage2", "stage2_episodes")},
    "train_generator": {"files": ("models/generator",)},
    "evaluate": {"shards": ("eval", "trajectories")},
    "report": {"files": ("eval/report.md", "eval/plots")},
}


# Stages that read their inputs' measured columns (the report shows planning times): they
# depend on those tables' exact bytes, not only on their content.
READS_MEASURED: frozenset[str] = frozenset({"report"})


# What a marker's identities name files by: their path in the run. Markers without it were
# written when identities named files by their full path (``upgrade_markers``).
PATHS = "run"


def marker_name(stage: str) -> str:
    """The run-relative file of ``stage``'s marker."""
    return f"stages/{stage}.json"


def marker(run: Run, stage: str) -> dict | None:
    """The record of ``stage``'s last end, or None if it never ended."""
    name = marker_name(stage)
    return run.read_json(name) if run.exists(name) else None


def identity(run: Run, stage: str, *, exact: bool = False) -> str:
    """A digest of what ``stage``'s outputs hold now: the content digests of its shards
    (measured times left out, unless ``exact``) and the sha256 of every file it wrote, each file
    named by its path in the run (so a copied or moved run keeps its identities)."""
    return _identity(run, stage, exact, lambda path: _relative(run, path))


def legacy_identity(run: Run, stage: str, *, exact: bool = False) -> str:
    """``identity`` as markers written before it named files by their path in the run held it:
    files named by their full path where the run is now (``upgrade_markers`` reads it)."""
    return _identity(run, stage, exact, lambda path: path)


def _identity(run: Run, stage: str, exact: bool, name: Callable[[str], str]) -> str:
    """The digest of ``identity``, each file written under the name ``name`` gives its path."""
    h = hashlib.sha256(stage.encode())
    out = OUTPUTS[stage]
    for table in out.get("shards", ()):
        h.update(f"\nshards {table} {run.content_digest(table, exact=exact)}".encode())
    for rel in out.get("files", ()):
        h.update(f"\nfiles {rel}".encode())
        for path in _files_under(run, rel):
            h.update(f"\n{name(path)} {sfs.sha256_hex(sfs.read_file(run.fs, path))}".encode())
    return "sha256:" + h.hexdigest()


def _files_under(run: Run, rel: str) -> list[str]:
    """Every file at or under ``rel`` in the run, sorted (temp files of a writer left out)."""
    path = run.path(rel, mkdir=False)
    info = sfs.file_info(run.fs, [path])[0]
    if sfs.is_file(info):
        return [path]
    if not sfs.is_dir(info):
        return []
    found = sfs.list_dir(run.fs, path, recursive=True)
    return sorted(i.path for i in found if sfs.is_file(i) and ".tmp-" not in i.path)


def _relative(run: Run, path: str) -> str:
    """``path`` (one ``_files_under`` found) relative to the run's root."""
    root = run.root.rstrip("/") + "/"
    if not path.startswith(root):
        raise ValueError(f"{path} is not under the run's root {run.root}")
    return path[len(root) :]


def current_inputs(run: Run, stage: str) -> dict[str, str | None] | None:
    """The identities of the upstream stages as they now stand, or None if one is unfinished."""
    inputs = {}
    for up in UPSTREAM[stage]:
        up_mark = marker(run, up)
        if up_mark is None or not up_mark.get("complete"):
            return None
        inputs[up] = up_mark.get("exact" if stage in READS_MEASURED else "identity")
    return inputs


def inputs_match(run: Run, stage: str, mark: dict) -> bool:
    """True when every upstream stage is complete and is what ``stage`` last ended on."""
    return current_inputs(run, stage) == mark.get("inputs")


def is_fresh(run: Run, stage: str) -> bool:
    """True when ``stage`` completed on the current outputs of its upstream stages and its own
    outputs still hold what it left."""
    mark = marker(run, stage)
    return (
        mark is not None
        and bool(mark.get("complete"))
        and inputs_match(run, stage, mark)
        and identity(run, stage) == mark.get("identity")
    )


def upgrade_markers(run: Run) -> list[str]:
    """Rewrite the markers written when identities named files by their full path
    (``legacy_identity``) in today's identities, where the run still is where they were written:
    a stage's own identities and those its downstream stages recorded as their inputs. Returns
    the stages whose identities changed. Today's markers say so (``PATHS``), so a run written
    since costs no digest here. A run moved since keeps such markers (its outputs cannot be told
    from changed ones), and the stages that wrote files are redone."""
    if run.read_only:
        return []  # a run of an older schema is not resumed (and cannot be written)
    marks = {stage: marker(run, stage) for stage in STAGES}
    marks = {s: m for s, m in marks.items() if m is not None}
    old = {s: m for s, m in marks.items() if m.get("paths") != PATHS}
    if not old:
        return []  # the usual case: every marker was written by today's code
    today: dict[str, set[str]] = {}  # file-writing stage -> its identities now
    renamed: dict[str, dict[str, str]] = {}  # stage -> {legacy identity: identity}
    for stage in STAGES:
        if not OUTPUTS[stage].get("files"):
            continue  # without files both identities are one
        now, exact = identity(run, stage), identity(run, stage, exact=True)
        today[stage] = {now, exact}
        if _held_identities(old, stage) <= today[stage]:
            continue  # nothing holds an identity of the old kind
        renamed[stage] = {
            legacy_identity(run, stage): now,
            legacy_identity(run, stage, exact=True): exact,
        }
    changed = []
    for stage, mark in old.items():
        upgraded = _renamed(stage, mark, renamed)
        if upgraded != mark:
            changed.append(stage)
        if _current(stage, upgraded, today):
            upgraded["paths"] = PATHS  # nothing left to upgrade: not looked at again
        if upgraded != mark:
            run.write_json(marker_name(stage), upgraded)
    return changed


def _current(stage: str, mark: dict, today: dict[str, set[str]]) -> bool:
    """Whether every identity ``mark`` holds, its own and its inputs', is one of today's
    (``today``: the file-writing stages' identities now; the others have only one kind)."""
    own = {mark.get(k) for k in ("identity", "exact")} - {None}
    if stage in today and not own <= today[stage]:
        return False
    inputs = mark.get("inputs") or {}
    return all(v is None or up not in today or v in today[up] for up, v in inputs.items())


def _held_identities(marks: dict[str, dict | None], stage: str) -> set[str]:
    """Every identity of ``stage`` a marker holds: its own marker's, and those its downstream
    stages recorded as their inputs."""
    held = set()
    for name, mark in marks.items():
        if mark is None:
            continue
        if name == stage:
            held |= {mark[k] for k in ("identity", "exact") if mark.get(k) is not None}
        elif stage in (mark.get("inputs") or {}) and mark["inputs"][stage] is not None:
            held.add(mark["inputs"][stage])
    return held


def _renamed(stage: str, mark: dict, renamed: dict[str, dict[str, str]]) -> dict:
    """``stage``'s ``mark`` with its own identities and its inputs' in the new names that
    ``renamed`` gives each stage's old ones; one it does not name is kept as it is."""
    out = dict(mark)
    own = renamed.get(stage, {})
    for key in ("identity", "exact"):
        if out.get(key) in own:
            out[key] = own[out[key]]
    inputs = mark.get("inputs")
    if isinstance(inputs, dict):
        out["inputs"] = {up: renamed.get(up, {}).get(v, v) for up, v in inputs.items()}
    return out


def invalidate(run: Run, stage: str) -> None:
    """Withdraw a stage's outputs (its inputs changed): shards cleared, files removed."""
    out = OUTPUTS[stage]
    for name in out.get("shards", ()):
        run.clear(name)
    for rel in out.get("files", ()):
        run.remove(rel)


def mark_started(run: Run, stage: str) -> None:
    """Until it ends, the marker says what ``stage`` runs on and that it is not complete: nothing
    downstream trusts it, and a rerun after a crash knows whether to resume or redo."""
    started = {"stage": stage, "inputs": current_inputs(run, stage), "complete": False}
    started["paths"] = PATHS
    run.write_json(marker_name(stage), {**started, "started": time.time()})


def mark_finished(
    run: Run, stage: str, summary: dict, *, planned: int, failed: int, committed: int
) -> dict[str, Any]:
    """Write and return the marker of ``stage``'s end: complete when no item ``failed``."""
    mark = {
        "stage": stage,
        "identity": identity(run, stage),
        "exact": identity(run, stage, exact=True),
        "inputs": current_inputs(run, stage),
        "paths": PATHS,
        "planned": planned,
        "committed": committed,
        "failed": failed,
        "complete": not failed,
        "summary": summary,
        "finished": time.time(),
    }
    run.write_json(marker_name(stage), mark)
    return mark


def note_time(run: Run, stage: str, wall_s: float, cores: float | None) -> None:
    """Add how long ``stage`` took and the CPUs Ray had to its marker (for the dataset card);
    neither is part of what a rerun compares."""
    name = marker_name(stage)
    run.write_json(name, {**run.read_json(name), "wall_s": wall_s, "cores": cores})
