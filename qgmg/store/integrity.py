"""Checking what a run holds, and setting aside what fails: verify, quarantine, orphans.

A shard that fails a check (its data missing, truncated or corrupt, or its record unsound) has
its record moved to ``quarantine/`` with the reason, kept for inspection, so it is no longer
committed and the next run of its stage redoes it. Orphans are data no sound record names and
the ``.tmp-*`` files of writers killed before renaming; ``verify(repair=True)`` removes them.
"""

from __future__ import annotations

import datetime as _dt
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from qgmg.store import fs as sfs
from qgmg.store.errors import StoreError
from qgmg.store.manifest import ShardRecord, record_path, store_checksum
from qgmg.store.provenance import now

if TYPE_CHECKING:
    from qgmg.store.catalog import Catalog

QUARANTINE = "quarantine"  # records set aside (corrupt, or naming corrupt data), for inspection


@dataclass(frozen=True)
class Problem:
    """One shard (or manifest record) that failed verification."""

    kind: str
    name: str
    shard_id: str
    path: str
    reason: str


@dataclass
class VerifyReport:
    """What ``Run.verify`` found, and with ``repair`` what it set aside and removed."""

    checked: int = 0
    problems: list[Problem] = field(default_factory=list)
    orphans: list[str] = field(default_factory=list)  # data no record names, and .tmp-* files
    uncommitted: list[str] = field(default_factory=list)  # records set aside by repair=True
    removed: list[str] = field(default_factory=list)  # orphans deleted by repair=True

    @property
    def ok(self) -> bool:
        return not self.problems


def verify(cat: Catalog, lock: AbstractContextManager, repair: bool) -> VerifyReport:
    """Check every record and every committed shard's checksums, holding ``lock`` for the
    whole walk; with ``repair`` set aside what fails and remove the orphans (``Run.verify``)."""
    report = VerifyReport()
    with lock:
        for kind, names in cat.kinds():
            for name in names:
                records, unsound = cat.scan(kind, name)
                for path, reason in unsound:
                    stem = path.rsplit("/", 1)[-1].removesuffix(".json")
                    report.problems.append(Problem(kind, name, stem, path, reason))
                    if repair:
                        quarantine(cat, path, reason)
                        report.uncommitted.append(f"{kind}:{name}/{stem}")
                for rec in records:
                    report.checked += 1
                    reason = verify_one(cat, rec)
                    if reason:
                        report.problems.append(
                            Problem(kind, name, rec.shard_id, cat.abs(rec.path), reason)
                        )
                        if repair and set_aside(cat, rec, reason):
                            report.uncommitted.append(f"{kind}:{name}/{rec.shard_id}")
        report.orphans = orphans(cat)
        if repair:
            for path in report.orphans:
                if cat.backend.delete(path):
                    report.removed.append(path)
    return report


def verify_one(cat: Catalog, rec: ShardRecord) -> str | None:
    """Why a committed shard's data does not match its record, or None if it does."""
    base = cat.abs(rec.path)
    try:
        if rec.kind == "table":
            data = cat.backend.read(base)
            ok = "sha256:" + sfs.sha256_hex(data) == rec.checksum
            size = f"{len(data)} bytes, {rec.bytes} recorded"
            return None if ok else f"checksum mismatch ({size})"
        for rel, digest in (rec.files or {}).items():
            if sfs.sha256_hex(cat.backend.read(sfs.join(base, rel))) != digest:
                return f"checksum mismatch in {rel}"
        if store_checksum(rec.files or {}) != rec.checksum:
            return "the record's file list does not match its checksum"
    except FileNotFoundError as e:
        return f"missing: {e}"
    return None


def orphans(cat: Catalog) -> list[str]:
    """Data entries in the table and group folders that no sound record names, and every
    ``.tmp-*`` file or folder anywhere in the run (writers killed before renaming)."""
    names = set(cat.schema.tables) | set(cat.schema.groups)
    expected = set()
    for kind, group in cat.kinds():
        for name in group:
            expected |= {cat.abs(r.path) for r in cat.scan(kind, name)[0]}
    out = set()
    fs = cat.backend.fs
    for name in sorted(names):
        for info in sfs.list_dir(fs, cat.abs(name)):
            base = info.base_name
            if base.endswith((".parquet", ".zarr")) and info.path not in expected:
                out.add(info.path)
    for info in sfs.list_dir(fs, cat.root, True):
        if info.base_name.startswith(".tmp-"):
            out.add(info.path)
    return sorted(out)


def bad_shard(cat: Catalog, rec: ShardRecord, reason: str) -> StoreError:
    """Set a shard that failed a read aside and say so (to be raised)."""
    moved = set_aside(cat, rec, reason)
    what = "set aside; a rerun of the stage that writes it redoes it" if moved else "reread"
    return StoreError(f"{reason} ({rec.kind} {rec.name}/{rec.shard_id} {what})")


def set_aside(cat: Catalog, rec: ShardRecord, reason: str) -> bool:
    """Move a bad shard's record to quarantine/ if it is still the current one (a rewrite
    in between may have replaced it); True if it was moved."""
    path = cat.abs(record_path(rec.kind, rec.name, rec.shard_id))
    got = cat.backend.read_raw(path)
    if got is None:
        return False
    try:
        current = cat.parse_record(path, rec.kind, rec.name, got[0])
    except StoreError:
        current = rec  # the record went bad itself: set it aside all the same
    if (current.commit, current.checksum) != (rec.commit, rec.checksum):
        return False
    quarantine(cat, path, reason, got)
    cat.table_cache.pop(rec.name, None)
    return True


def quarantine(
    cat: Catalog, record: str, reason: str, got: tuple[bytes, str | None] | None = None
) -> None:
    """Keep a record (and why) under quarantine/, then withdraw it from the manifest (on
    S3 only if it is still what was read: a rewrite in between is not withdrawn)."""
    rel = record[len(cat.root) + 1 :]
    got = got or cat.backend.read_raw(record)
    if got is None:
        return
    raw = got[0].decode("utf-8", "replace")
    note = {"record": rel, "reason": reason, "time": now(), "content": raw}
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S%f")
    cat.backend.put_atomic(cat.abs(f"{QUARANTINE}/{rel}.{stamp}.json"), sfs.json_bytes(note))
    cat.backend.withdraw(record, got[1])
