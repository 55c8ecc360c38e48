"""What a run holds: its manifest records, which shards are visible, and their checked reads.

A table's or group's records are read from one listing of their folder; a record unchanged since
this process read it (or since the folder's index was compacted, on S3) is not read again. A
shard is visible when its record is sound and its data is there (a table file of its recorded
size); a table shard is read whole, its sha256, Parquet page checksums and declared schema
checked, and a shard that fails is set aside (``qgmg.store.integrity``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from qgmg.store import fs as sfs
from qgmg.store import integrity, zarr_io
from qgmg.store.backends import Backend
from qgmg.store.errors import StoreError
from qgmg.store.manifest import (
    INDEX_FILE,
    RecordError,
    ShardRecord,
    check_shard_id,
    index_bytes,
    parse_index,
    record_dir,
    record_path,
)
from qgmg.store.schema import META_VERSION, Schema, TableSpec, types_match

Stamped = list[tuple[str, Any]]


class Catalog:
    """The records and visible shards of one run, with the caches that spare rereads."""

    def __init__(self, backend: Backend, uri: str, root: str, schema: Schema):
        self.backend, self.uri, self.root, self.schema = backend, uri, root, schema
        # Parsed records by (path, stamp) and verified tables by their records: a worker that
        # loads one query after another reads each record and shard once.
        self.record_cache: dict[str, tuple[Any, ShardRecord]] = {}
        self.table_cache: dict[str, tuple[tuple, pa.Table]] = {}
        self.index_cache: dict[str, tuple[Any, dict[str, tuple[str, Any]]]] = {}

    def abs(self, rel: str) -> str:
        """The full path of ``rel`` (relative to the run root)."""
        return sfs.join(self.root, rel)

    def kinds(self) -> tuple[tuple[str, Any], ...]:
        """(kind, the schema's names of that kind) for tables and array groups."""
        return (("table", self.schema.tables), ("arrays", self.schema.groups))

    # ---------------------------------------------------------------- records

    def parse_record(
        self, path: str, kind: str, name: str, data: bytes | dict[str, Any]
    ) -> ShardRecord:
        """A record read from ``path`` (its bytes, or its entry in an index), checked to be the
        one its place in the manifest says."""
        if isinstance(data, (bytes, bytearray, memoryview)):
            rec = ShardRecord.from_json(data, path)
        else:
            rec = ShardRecord.from_obj(data, path)
        if (
            rec.kind != kind
            or rec.name != name
            or path.rsplit("/", 1)[-1] != f"{rec.shard_id}.json"
        ):
            raise RecordError(
                f"manifest record {path}: says {rec.kind} {rec.name}/{rec.shard_id}, which is "
                "not the shard its place in the manifest names"
            )
        return rec

    def record(self, kind: str, name: str, shard_id: str) -> ShardRecord | None:
        """One shard's record, or None; StoreError if it is unsound."""
        path = self.abs(record_path(kind, name, shard_id))
        got = self.backend.read_raw(path)
        return None if got is None else self.parse_record(path, kind, name, got[0])

    def scan(
        self, kind: str, name: str, listing: Stamped | None = None
    ) -> tuple[list[ShardRecord], list[tuple[str, str]]]:
        """The sound records of a table or group (by shard id), and (path, reason) of each
        unsound one, from one listing of its folder. Records unchanged since this process read
        them, or since the folder's index was compacted, are not read again."""
        good, bad = [], []
        folder = self.abs(record_dir(kind, name))
        if listing is None:
            listing = self.backend.list_stamped(folder)
        index = self.index(folder, listing)
        for path, stamp in listing:
            base = path.rsplit("/", 1)[-1]
            if base.startswith(".") or not base.endswith(".json"):
                continue
            cached = self.record_cache.get(path)
            if cached is not None and cached[0] == stamp:
                good.append(cached[1])
                continue
            try:
                hit = index.get(base)
                if hit is not None and hit[0] == stamp:
                    rec = self.parse_record(path, kind, name, hit[1])
                else:
                    got = self.backend.read_raw(path)
                    if got is None:  # removed by a concurrent rerun of that shard
                        continue
                    # The stamp of what was read (a rewrite may have come after the listing).
                    stamp = got[1] or stamp
                    rec = self.parse_record(path, kind, name, got[0])
            except RecordError as e:
                bad.append((path, str(e)))
                continue
            self.record_cache[path] = (stamp, rec)
            good.append(rec)
        return sorted(good, key=lambda r: r.shard_id), bad

    def records(self, kind: str, name: str) -> list[ShardRecord]:
        """The records of a table or group; StoreError naming the first unsound one."""
        good, bad = self.scan(kind, name)
        if bad:
            raise StoreError(f"{bad[0][1]}; `qgmg info {self.uri} --verify --repair` sets it aside")
        return good

    # ---------------------------------------------------------------- the compacted index

    def index(self, folder: str, listing: Stamped) -> dict[str, tuple[str, Any]]:
        """The compacted index of a records folder as the listing shows it ({} if none)."""
        path = sfs.join(folder, INDEX_FILE)
        stamp = next((st for p, st in listing if p == path), None)
        if stamp is None:
            return {}
        cached = self.index_cache.get(folder)
        if cached is not None and cached[0] == stamp:
            return cached[1]
        got = self.backend.read_raw(path)
        if got is None:
            return {}
        index = parse_index(got[0])
        self.index_cache[folder] = (got[1] or stamp, index)
        return index

    def compact(self) -> int:
        """Write each folder's index where its records changed since the last one, on a
        backend where it pays (S3); returns how many were written."""
        if not self.backend.indexed:
            return 0
        written = 0
        for kind, names in self.kinds():
            for name in names:
                folder = self.abs(record_dir(kind, name))
                listing = self.backend.list_stamped(folder)
                good = {id(r) for r in self.scan(kind, name, listing)[0]}
                entries = {}
                for path, _stamp in listing:
                    cached = self.record_cache.get(path)
                    if cached is not None and id(cached[1]) in good:  # sound, as read now
                        entries[path.rsplit("/", 1)[-1]] = cached
                current = self.index(folder, listing)
                if {b: st for b, (st, _r) in entries.items()} == {
                    b: st for b, (st, _r) in current.items()
                }:
                    continue
                if not entries and not current:
                    continue
                self.backend.put(sfs.join(folder, INDEX_FILE), index_bytes(entries))
                written += 1
        return written

    # ---------------------------------------------------------------- visible shards

    def present(
        self, kind: str, name: str
    ) -> tuple[list[tuple[ShardRecord, tuple]], list[tuple[ShardRecord, str]]]:
        """(record, (mtime, size) of its data) of each shard whose data is present (a table
        file of its recorded size), and (record, reason) of the others, from one listing of
        the data folder."""
        records = self.records(kind, name)
        entries = {i.base_name: i for i in sfs.list_dir(self.backend.fs, self.abs(name))}
        ok, bad = [], []
        for rec in records:
            info = entries.get(rec.path.rsplit("/", 1)[-1])
            if info is None or not (sfs.is_file(info) if kind == "table" else sfs.is_dir(info)):
                bad.append((rec, f"{self.abs(rec.path)}: missing"))
            elif kind == "table" and info.size != rec.bytes:
                bad.append(
                    (
                        rec,
                        f"{self.abs(rec.path)}: {info.size} bytes, the manifest recorded "
                        f"{rec.bytes}: the shard is truncated or was replaced outside the store",
                    )
                )
            else:
                ok.append((rec, (info.mtime_ns, info.size)))
        return ok, bad

    def visible(self, name: str) -> list[tuple[ShardRecord, tuple]]:
        """A table's readable shards; a shard whose data is missing or of the wrong size is
        set aside and named in a StoreError, so no read silently leaves rows out."""
        ok, bad = self.present("table", name)
        if bad:
            for rec, reason in bad:
                integrity.set_aside(self, rec, reason)
            raise StoreError(
                f"table {name!r}: {len(bad)} bad shard(s) set aside ({bad[0][1]}); rerun the "
                f"stage that writes {name!r} to redo them"
            )
        return ok

    def table(self, spec: TableSpec) -> pa.Table:
        """Every visible shard of a table, concatenated (cached until a record or file
        changes)."""
        name = spec.name
        present = self.visible(name)
        # Reread when a record or a file changed (a file rewritten behind the store's back too).
        key = tuple((r.shard_id, r.commit, r.checksum, stamp) for r, stamp in present)
        cached = self.table_cache.get(name)
        if cached is None or cached[0] != key:
            schema = spec.arrow_schema()
            parts = [self.read_table_shard(spec, rec) for rec, _stamp in present]
            table = pa.concat_tables(parts) if parts else schema.empty_table()
            self.table_cache[name] = cached = (key, table)
        return cached[1]

    def read_table_shard(self, spec: TableSpec, rec: ShardRecord) -> pa.Table:
        """One Parquet shard, checked against its record and the declared schema."""
        path = self.abs(rec.path)
        try:
            data = self.backend.read(path)
        except FileNotFoundError:
            raise integrity.bad_shard(self, rec, f"{path}: missing") from None
        if "sha256:" + sfs.sha256_hex(data) != rec.checksum:
            raise integrity.bad_shard(self, rec, f"{path}: checksum mismatch, the shard is corrupt")
        declared = spec.arrow_schema()
        try:
            pf = pq.ParquetFile(pa.BufferReader(data), page_checksum_verification=True)
            check_file_schema(path, pf.schema_arrow, declared)
            table = pf.read(columns=list(declared.names))
        except (pa.ArrowInvalid, OSError) as e:
            reason = f"{path}: not a readable Parquet file ({e})"
            raise integrity.bad_shard(self, rec, reason) from None
        return table.cast(declared)

    # ---------------------------------------------------------------- array shards

    def array_record(self, group: str, shard_id: str) -> ShardRecord:
        """The record of a committed array shard (its group already checked to exist)."""
        check_shard_id(shard_id)
        rec = self.record("arrays", group, shard_id)
        if rec is None or not sfs.is_file(
            sfs.file_info(self.backend.fs, [self.abs(rec.path + "/zarr.json")])[0]
        ):
            raise StoreError(f"array group {group!r} has no committed shard {shard_id!r}")
        return rec

    def array_files(
        self, rec: ShardRecord, want: Callable[[str], bool], verify: bool = True
    ) -> dict[str, bytes]:
        """The files of an array shard whose key ``want`` accepts, each checked against its
        record when ``verify`` (a missing or corrupt one sets the shard aside)."""
        base = self.abs(rec.path)
        files: dict[str, bytes] = {}
        for rel, digest in (rec.files or {}).items():
            if not want(rel):
                continue
            where = sfs.join(base, rel)
            try:
                data = self.backend.read(where)
            except FileNotFoundError:
                reason = f"{where}: missing from committed shard"
                raise integrity.bad_shard(self, rec, reason) from None
            if verify and sfs.sha256_hex(data) != digest:
                reason = f"{where}: checksum mismatch, the shard is corrupt"
                raise integrity.bad_shard(self, rec, reason)
            files[rel] = data
        return files

    def decode(
        self, rec: ShardRecord, files: dict[str, bytes], version: int, row: int | None = None
    ) -> dict[str, np.ndarray]:
        """An array shard's arrays (or sample ``row`` of each) from its files, checked to be
        of schema ``version``."""
        base = self.abs(rec.path)
        try:
            attrs, arrays = zarr_io.decode(files, row)
        except Exception as e:  # zarr raises many types on garbage; all mean one thing here
            raise integrity.bad_shard(
                self, rec, f"{base}: not a readable Zarr store ({e})"
            ) from None
        if attrs.get(META_VERSION) != version:
            raise StoreError(
                f"{base}: schema_version {attrs.get(META_VERSION)!r}, the run's is {version}"
            )
        return arrays

    def read_sample(
        self, rec: ShardRecord, row: int, version: int, count: str
    ) -> tuple[int, dict[str, np.ndarray] | None]:
        """(samples in the shard, as array ``count`` says; sample ``row`` of every array, or
        None if ``row`` is outside the shard), reading only the metadata and that sample's
        chunks."""
        meta = self.array_files(rec, zarr_io.is_metadata)
        try:
            n = zarr_io.samples(meta, count)
            keys = set(zarr_io.row_keys(meta, rec.files or {}, row)) if 0 <= row < n else None
        except (KeyError, TypeError, ValueError, AttributeError, ArithmeticError) as e:
            reason = f"{self.abs(rec.path)}: not a readable Zarr store ({e!r})"
            raise integrity.bad_shard(self, rec, reason) from None
        if keys is None:
            return n, None
        chunks = self.array_files(rec, keys.__contains__)
        return n, self.decode(rec, {**meta, **chunks}, version, row)


def check_file_schema(path: str, physical: pa.Schema, declared: pa.Schema) -> None:
    """StoreError unless a Parquet file's schema is the declared one (version, columns, types)."""
    meta = physical.metadata or {}
    version = meta.get(META_VERSION.encode(), b"").decode() or None
    want = (declared.metadata or {}).get(META_VERSION.encode(), b"").decode()
    if version != want:
        raise StoreError(f"{path}: schema_version {version!r}, the run's is {want}")
    for f in declared:
        idx = physical.get_field_index(f.name)
        if idx < 0:
            raise StoreError(f"{path}: missing column {f.name!r}")
        if not types_match(physical.field(idx).type, f.type):
            raise StoreError(
                f"{path}: column {f.name!r} is {physical.field(idx).type}, declared {f.type}"
            )
