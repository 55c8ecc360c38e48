"""The commit protocol: a shard's data under a key of its own, then its record put in place.

A write of a shard puts its data under ``<name>/<shard_id>.<commit>.*`` (``commit`` fresh for
every write), so no two writes ever touch the same data, and then puts its manifest record in
place in one step (``Backend.put_record``: a rename, or a conditional put on S3). Only then is
the data of the record it replaced deleted: at no instant does a record name missing data. Each
record also carries a digest of the shard's content without its measured times, so a
deterministic rewrite of a shard keeps the identity of everything built on it.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from qgmg.config import StoreConfig
from qgmg.faults import crash_point
from qgmg.store import fs as sfs
from qgmg.store import zarr_io
from qgmg.store.catalog import Catalog
from qgmg.store.errors import StoreError
from qgmg.store.manifest import ShardRecord, data_path, new_commit, record_path, store_checksum
from qgmg.store.provenance import now
from qgmg.store.schema import META_NAME, META_SHARD, META_VERSION, SCHEMA_VERSION, TableSpec


def commit_rows(
    cat: Catalog,
    spec: TableSpec,
    shard_id: str,
    data: pa.Table,
    sc: StoreConfig,
    writer: str | None,
    writable: Callable[[], None],
) -> ShardRecord:
    """Commit rows already conformed to ``spec`` as one Parquet shard (page checksums on)."""
    data = data.replace_schema_metadata(
        {**data.schema.metadata, META_SHARD.encode(): shard_id.encode()}
    )
    sink = pa.BufferOutputStream()
    compression = sc.parquet_compression
    level = sc.parquet_level if compression in ("zstd", "gzip") else None
    pq.write_table(
        data, sink, compression=compression, compression_level=level, write_page_checksum=True
    )
    buf = sink.getvalue()

    def write(path: str) -> None:
        cat.backend.put(path, buf)

    return commit(
        cat,
        "table",
        spec.name,
        shard_id,
        write,
        writer=writer,
        writable=writable,
        rows=data.num_rows,
        checksum="sha256:" + sfs.sha256_hex(buf),
        nbytes=buf.size,
        content=table_content(spec, data),
    )


def commit_arrays(
    cat: Catalog,
    spec: Any,
    shard_id: str,
    arrays: dict[str, np.ndarray],
    n: int,
    sc: StoreConfig,
    writer: str | None,
    writable: Callable[[], None],
) -> ShardRecord:
    """Commit ``n`` samples of arrays already conformed to the group ``spec`` as one Zarr v3
    store."""
    attrs = {
        META_VERSION: SCHEMA_VERSION,
        META_NAME: spec.name,
        META_SHARD: shard_id,
    }
    units = {a.name: a.unit for a in spec.arrays}
    files = zarr_io.encode(arrays, attrs, units, sc.zarr_level, sc.chunk_bytes)
    sums = {rel: sfs.sha256_hex(data) for rel, data in files.items()}

    def write(path: str) -> None:
        for name, data in files.items():
            cat.backend.put(sfs.join(path, name), data)

    return commit(
        cat,
        "arrays",
        spec.name,
        shard_id,
        write,
        writer=writer,
        writable=writable,
        rows=n,
        checksum=store_checksum(sums),
        nbytes=sum(len(b) for b in files.values()),
        content=arrays_content(arrays),
        files=sums,
    )


def commit(
    cat: Catalog,
    kind: str,
    name: str,
    shard_id: str,
    write: Callable[[str], None],
    *,
    writer: str | None,
    writable: Callable[[], None],
    rows: int,
    checksum: str,
    nbytes: int,
    content: str,
    files: dict[str, str] | None = None,
) -> ShardRecord:
    """Write a shard's data under a fresh key (``write(path)``), then put its record in
    place; the data of the record it replaced is deleted only after that. ``writable`` raises
    if the run may not be written."""
    writable()
    commit_id = new_commit()
    rel = data_path(kind, name, shard_id, commit_id)
    final = cat.abs(rel)
    cat.backend.place(final, write)
    crash_point("before_record")
    rec = ShardRecord(
        kind=kind,
        name=name,
        shard_id=shard_id,
        rows=rows,
        path=rel,
        checksum=checksum,
        bytes=nbytes,
        time=now(),
        files=files,
        commit=commit_id,
        content=content,
        writer=writer,
    )
    return put_record(cat, cat.abs(record_path(kind, name, shard_id)), rec, final)


def put_record(cat: Catalog, path: str, rec: ShardRecord, final: str) -> ShardRecord:
    """Put a record in place over the one this writer read (on S3 only if it is still that
    one: created only if the shard has none, If-None-Match, else If-Match its ETag).

    On S3, of two writers of one shard exactly one record wins: the other finds the condition
    failed, deletes its own data (no record names it) and returns the winner's record, so
    readers only ever see one whole shard. On a file system the last rename wins, whole. The
    data of a record that was replaced is deleted once its successor is in place."""
    got = cat.backend.read_raw(path)
    old = None
    if got is not None:
        try:
            old = cat.parse_record(path, rec.kind, rec.name, got[0])
        except StoreError:
            old = None  # an unsound record names nothing we may delete; it is replaced
    placed, stamp = cat.backend.put_record(path, rec.to_json(), None if got is None else got[1])
    if not placed:  # another writer committed this shard since we looked: it won
        cat.backend.delete(final)
        winner = cat.record(rec.kind, rec.name, rec.shard_id)
        if winner is None:
            raise StoreError(
                f"{rec.kind} {rec.name}/{rec.shard_id}: another writer committed and "
                "withdrew this shard while this one committed it; rerun to write it"
            )
        return winner
    if stamp is not None:  # the stamp a listing will show: no reread of our own record
        cat.record_cache[path] = (stamp, rec)
    if old is not None and old.path != rec.path:
        cat.backend.delete(cat.abs(old.path))
    return rec


def table_content(spec: TableSpec, table: pa.Table) -> str:
    """sha256 of a table shard's rows without its measured (wall-clock) columns."""
    keep = [c.name for c in spec.columns if not c.measured]
    rows = table.select(keep).to_pylist()
    text = json.dumps(rows, sort_keys=True, separators=(",", ":"))
    return "sha256:" + sfs.sha256_hex(text.encode())


def arrays_content(arrays: dict[str, np.ndarray]) -> str:
    """sha256 of an array shard's arrays: names, dtypes, shapes and values."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}\t{a.dtype.str}\t{a.shape}\n".encode())
        h.update(a.tobytes())
    return "sha256:" + h.hexdigest()
