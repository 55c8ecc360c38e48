"""A run: one output URI holding run.json, committed Parquet and Zarr shards, and their manifest.

Writers put each write of a shard under a key of its own, then commit it by putting its manifest
record in place (``qgmg.store.manifest``); readers see only shards whose record is sound and whose
data is there, so a killed writer leaves nothing visible and a restarted job skips exactly what
``committed`` lists. What is read is checked: every file's sha256 against its record (and Parquet
page checksums), so a corrupt shard is caught on read, set aside (its record moved to
``quarantine/``) and redone by the next run. One driver writes a run at a time (``lock``).
On S3 (``qgmg.store.objects``) records are put with conditions instead of renames, folders are
listed with ETags, and a compacted index per records folder spares a reader one request per
record.
Nothing here knows about Ray or trees: the schema says what a table or array group holds.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import platform
import subprocess
import tempfile
import warnings
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from qgmg import config as C
from qgmg.config import StoreConfig
from qgmg.faults import crash_point
from qgmg.store import fs as sfs
from qgmg.store import zarr_io
from qgmg.store.errors import StoreError
from qgmg.store.lock import LOCK_FILE, RunLock, ensure_held
from qgmg.store.manifest import (
    INDEX_FILE,
    RecordError,
    ShardRecord,
    check_shard_id,
    check_writer,
    data_path,
    index_bytes,
    new_commit,
    parse_index,
    record_dir,
    record_path,
    store_checksum,
)
from qgmg.store.objects import ObjectStore
from qgmg.store.schema import (
    META_NAME,
    META_SHARD,
    META_VERSION,
    READABLE_VERSIONS,
    SCHEMA_VERSION,
    Schema,
    SchemaError,
    TableSpec,
    load_schema,
    types_match,
)
from qgmg.store.validate import conform_arrays, conform_rows
from qgmg.store.where import parse_where

RUN_FILE = "run.json"
QUARANTINE = "quarantine"  # records set aside (corrupt, or naming corrupt data), for inspection
_VERSIONED = ("qgmg", "numpy", "pyarrow", "zarr", "torch", "taichi", "ray", "cma", "duckdb")
_RESERVED = ("manifest", RUN_FILE, LOCK_FILE, QUARANTINE)
# Config sections that say how to compute, not what: a run may resume with other values.
_RESUME_FREE = ("ray",)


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


class Run:
    """One run directory (or object-store prefix); see the module docstring for the protocol."""

    def __init__(
        self,
        uri: str,
        fs: Any,
        root: str,
        meta: dict[str, Any],
        schema: Schema,
        objects: ObjectStore | None = None,
    ):
        """Use ``Run.create`` or ``Run.open``; this only holds what they read."""
        self.uri = uri
        self.fs, self.root = fs, root
        # On S3: conditional puts for records, run.json and the lock, and listings with ETags.
        self.objects = objects
        self._writer: str | None = None
        self.meta = meta
        self.schema = schema
        # A run of an older schema version is read (its own schema declares its tables) and
        # never written: its shards would mix two versions.
        self.version: int = schema.version
        self.read_only = self.version != SCHEMA_VERSION
        self.config: dict[str, Any] = meta["config"]
        self.seed: int = meta["seed"]
        self.dims: dict[str, int] = schema.resolve_dims(self.config)
        self.store_config = _store_config(self.config)
        # Parsed records by (path, mtime, size) and verified tables by their records: a worker
        # that loads one query after another reads each record and shard once.
        self._record_cache: dict[str, tuple[Any, ShardRecord]] = {}
        self._table_cache: dict[str, tuple[tuple, pa.Table]] = {}
        self._index_cache: dict[str, tuple[Any, dict[str, tuple[str, Any]]]] = {}

    @property
    def writer(self) -> str | None:
        """Who this process is, written into every record it commits (None: not said)."""
        return self._writer

    @writer.setter
    def writer(self, value: str | None) -> None:
        try:
            self._writer = check_writer(value)
        except ValueError as e:
            raise StoreError(str(e)) from None

    # ---------------------------------------------------------------- create / open

    @classmethod
    def create(
        cls, uri: str, config_dict: dict[str, Any], seed: int, *, exist_ok: bool = True
    ) -> Run:
        """Create a run at ``uri`` (or open it if it exists with the same config and seed).

        Of several processes creating one run at once exactly one writes run.json; the others
        open it, and fail if it holds another config or seed.
        """
        if not isinstance(config_dict, dict):
            raise StoreError(f"config_dict must be a dict, got {type(config_dict).__name__}")
        if not isinstance(seed, int) or isinstance(seed, bool):
            raise StoreError(f"seed must be an integer, got {seed!r}")
        schema = load_schema()
        schema.resolve_dims(config_dict)
        _store_config(config_dict)
        fs, root = sfs.resolve(uri)
        objects = ObjectStore.for_uri(uri, fs)
        path = sfs.join(root, RUN_FILE)
        if not sfs.is_file(sfs.file_info(fs, [path])[0]):
            try:
                config_json = json.loads(json.dumps(config_dict, allow_nan=False))
            except (TypeError, ValueError) as e:
                raise StoreError(f"config_dict is not plain JSON data ({e})") from None
            meta = {
                "schema_version": SCHEMA_VERSION,
                "schema_digest": schema.digest,
                "seed": seed,
                "config": config_json,
                "dims": schema.resolve_dims(config_json),
                "versions": _versions(),
                "git": _git_state(),
                "created": _now(),
            }
            sfs.make_dirs(fs, root)
            if sfs.create_exclusive(fs, path, _json_bytes(meta), objects):
                return cls(uri, fs, root, meta, schema, objects)
        if not exist_ok:
            raise StoreError(f"{uri}: a run already exists here (exist_ok=False)")
        run = cls.open(uri)
        run._writable()  # resuming a run needs it to be of the version this qgmg writes
        _check_same(uri, run, config_dict, seed)
        return run

    @classmethod
    def open(cls, uri: str) -> Run:
        """Open an existing run; errors name run.json if it is missing or of another version."""
        fs, root = sfs.resolve(uri)
        path = sfs.join(root, RUN_FILE)
        try:
            raw = sfs.read_file(fs, path)
        except FileNotFoundError:
            raise FileNotFoundError(f"{uri}: no {RUN_FILE}; not a qgmg run") from None
        try:
            meta = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise StoreError(f"{path}: not valid JSON ({e})") from None
        if not isinstance(meta, dict) or "config" not in meta or "seed" not in meta:
            raise StoreError(f"{path}: not a qgmg run.json (needs config and seed)")
        if not isinstance(meta["config"], dict):
            raise StoreError(f"{path}: config must be an object")
        version = meta.get("schema_version")
        if version not in READABLE_VERSIONS:
            raise StoreError(
                f"{path}: schema_version {version!r}, this qgmg reads "
                f"{', '.join(map(str, READABLE_VERSIONS))}"
            )
        try:
            schema = load_schema(version=version)
            return cls(uri, fs, root, meta, schema, ObjectStore.for_uri(uri, fs))
        except SchemaError as e:
            raise StoreError(f"{path}: {e}") from None

    def lock(self) -> RunLock:
        """The run's writer lock: ``with run.lock(): ...`` (a second driver is refused, naming
        the holder; a lock whose holder is gone is taken over)."""
        sc = self.store_config
        return RunLock(
            self.fs,
            self.root,
            self.uri,
            heartbeat_s=sc.lock_heartbeat_s,
            stale_s=sc.lock_stale_s,
            objects=self.objects,
            on_release=self._compact_quietly,
        )

    # ---------------------------------------------------------------- writing

    def write_rows(
        self, table: str, shard_id: str, rows: list[dict[str, Any]] | pa.Table
    ) -> ShardRecord:
        """Validate ``rows`` against the table's schema and commit them as one Parquet shard."""
        spec = self._table_spec(table)
        check_shard_id(shard_id)
        data = conform_rows(spec, rows, self.dims)
        data = data.replace_schema_metadata(
            {**data.schema.metadata, META_SHARD.encode(): shard_id.encode()}
        )
        sink = pa.BufferOutputStream()
        sc = self.store_config
        compression = sc.parquet_compression
        level = sc.parquet_level if compression in ("zstd", "gzip") else None
        pq.write_table(
            data, sink, compression=compression, compression_level=level, write_page_checksum=True
        )
        buf = sink.getvalue()

        def write(path: str) -> None:
            self._put(path, buf)

        return self._commit(
            "table",
            table,
            shard_id,
            write,
            rows=data.num_rows,
            checksum="sha256:" + sfs.sha256_hex(buf),
            nbytes=buf.size,
            content=_table_content(spec, data),
        )

    def write_arrays(self, group: str, shard_id: str, arrays: dict[str, np.ndarray]) -> ShardRecord:
        """Validate ``arrays`` against the group's schema and commit them as one Zarr v3 store."""
        spec = self._group_spec(group)
        check_shard_id(shard_id)
        arrays, n = conform_arrays(spec, arrays, self.dims)
        attrs = {
            META_VERSION: SCHEMA_VERSION,
            META_NAME: group,
            META_SHARD: shard_id,
        }
        units = {a.name: a.unit for a in spec.arrays}
        sc = self.store_config
        files = zarr_io.encode(arrays, attrs, units, sc.zarr_level, sc.chunk_bytes)
        sums = {rel: sfs.sha256_hex(data) for rel, data in files.items()}

        def write(path: str) -> None:
            for name, data in files.items():
                self._put(sfs.join(path, name), data)

        return self._commit(
            "arrays",
            group,
            shard_id,
            write,
            rows=n,
            checksum=store_checksum(sums),
            nbytes=sum(len(b) for b in files.values()),
            content=_arrays_content(arrays),
            files=sums,
        )

    def write_json(self, name: str, obj: Any) -> str:
        """Atomically write ``obj`` as JSON at ``name`` (relative to the run); returns its path."""
        try:
            data = _json_bytes(obj)
        except (TypeError, ValueError) as e:
            raise StoreError(f"{name}: cannot write as JSON ({e})") from None
        return self.write_bytes(name, data)

    def read_json(self, name: str) -> Any:
        """Read a JSON file written by ``write_json``."""
        try:
            return json.loads(self.read_bytes(name))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise StoreError(f"{self._abs(name)}: not valid JSON ({e})") from None

    def _writable(self) -> None:
        """StoreError unless this run may be written (it is of the current schema version, and
        a driver that held its lock still does)."""
        ensure_held(self.root)  # a driver stalled past its lock's stale time stops writing
        if self.read_only:
            raise StoreError(
                f"{self.uri}: a run of schema v{self.version}, which this qgmg reads but does not "
                f"write (it writes v{SCHEMA_VERSION}); start a new run"
            )

    def write_bytes(self, name: str, data: bytes) -> str:
        """Atomically write a file (e.g. a model checkpoint) at ``name``; returns its path."""
        self._writable()
        path = self._abs(self._user_path(name))
        self._put_atomic(path, data)
        return path

    def read_bytes(self, name: str) -> bytes:
        """The bytes of a file written with ``write_bytes``."""
        return sfs.read_file(self.fs, self._abs(self._user_path(name, write=False)))

    def path(self, name: str, *, mkdir: bool = True) -> str:
        """The full path of ``name`` in the run's file system (parents created by default).

        For a local run it is a plain local path, e.g. for ``run.path("models/dynamics.pt")``.
        """
        path = self._abs(self._user_path(name, write=False))
        if mkdir:
            sfs.make_dirs(self.fs, path.rsplit("/", 1)[0])
        return path

    def stamp(self, name: str) -> str | None:
        """A stamp of the file ``name`` that changes whenever it is rewritten (its ETag on S3,
        else its mtime and size), or None if there is no such file: a cache's key."""
        path = self._abs(self._user_path(name, write=False))
        if self.objects is not None:
            return self.objects.head(path)
        info = sfs.file_info(self.fs, [path])[0]
        return f"{info.mtime_ns}:{info.size}" if sfs.is_file(info) else None

    @contextmanager
    def local_file(self, name: str) -> Iterator[Path]:
        """A path on this machine holding the file ``name`` for the block (the file itself in
        a local run, else a temporary copy); FileNotFoundError if there is none."""
        path = self._abs(self._user_path(name, write=False))
        if sfs.is_local(self.fs):
            if not sfs.is_file(sfs.file_info(self.fs, [path])[0]):
                raise FileNotFoundError(f"{path}: no such file")
            yield Path(path)
            return
        with tempfile.TemporaryDirectory(prefix="qgmg-file-") as tmp:
            local = Path(tmp) / path.rsplit("/", 1)[-1]
            local.write_bytes(sfs.read_file(self.fs, path))
            yield local

    @contextmanager
    def local_dir(self, name: str) -> Iterator[Path]:
        """A folder on this machine standing for the run's folder ``name`` during the block,
        for code that writes files by path (trainers' checkpoints, plots).

        In a local run it is the folder itself. Elsewhere it is a temporary folder that starts
        with a copy of what the run holds there (so a trainer resumes) and whose new or changed
        files are written back into the run when the block ends, also when it raises (so a
        failed trainer's last checkpoint is kept); a process killed inside the block loses what
        it wrote there since it began.
        """
        rel = self._user_path(name)
        base = self._abs(rel)
        if sfs.is_local(self.fs):
            os.makedirs(base, exist_ok=True)
            yield Path(base)
            return
        with tempfile.TemporaryDirectory(prefix="qgmg-dir-") as tmp:
            before: dict[str, str] = {}
            for info in sfs.list_dir(self.fs, base, recursive=True):
                if sfs.is_file(info):
                    sub = info.path[len(base) + 1 :]
                    data = sfs.read_file(self.fs, info.path)
                    (Path(tmp) / sub).parent.mkdir(parents=True, exist_ok=True)
                    (Path(tmp) / sub).write_bytes(data)
                    before[sub] = sfs.sha256_hex(data)
            try:
                yield Path(tmp)
            finally:
                for local in sorted(Path(tmp).rglob("*")):
                    sub = local.relative_to(tmp).as_posix()
                    if not local.is_file() or local.name.endswith(".tmp") or ".tmp-" in sub:
                        continue  # a writer's temp file, not a result
                    data = local.read_bytes()
                    if before.get(sub) != sfs.sha256_hex(data):
                        self.write_bytes(f"{rel}/{sub}", data)

    def exists(self, name: str) -> bool:
        """Whether a file or directory ``name`` exists in the run."""
        info = sfs.file_info(self.fs, [self._abs(self._user_path(name, write=False))])[0]
        return sfs.is_file(info) or sfs.is_dir(info)

    # ---------------------------------------------------------------- what is committed

    def tables(self) -> list[str]:
        """Every declared table name, in schema order (a table with no shards reads as empty)."""
        return list(self.schema.tables)

    def groups(self) -> list[str]:
        """Every declared array group name, in schema order."""
        return list(self.schema.groups)

    def shards(self, name: str, kind: str = "table") -> list[ShardRecord]:
        """The visible shards of a table or array group: a sound record and its data present
        (a table shard of its recorded size), by shard id. One listing per folder, not one
        request per shard."""
        if kind == "table":
            self._table_spec(name)
        elif kind == "arrays":
            self._group_spec(name)
        else:
            raise StoreError(f"unknown kind {kind!r}; expected 'table' or 'arrays'")
        return [rec for rec, _stamp in self._present(kind, name)[0]]

    def committed(self, name: str, kind: str | None = None) -> set[str]:
        """Shard ids committed for a table or array group (for resume).

        A name that is both a table and an array group (``queries``, ``interactions``) with
        ``kind=None`` counts a shard only when both its rows and its arrays are committed. A
        shard whose data is missing or of another size than recorded does not count, so a rerun
        redoes it.
        """
        kinds = self._kinds(name, kind)
        sets = [{r.shard_id for r in self.shards(name, k)} for k in kinds]
        return set.intersection(*sets)

    def rows(self, name: str) -> int:
        """Rows committed in a table."""
        return sum(r.rows for r in self.shards(name, "table"))

    def content_digest(self, name: str, kind: str | None = None, *, exact: bool = False) -> str:
        """One digest of what a table and/or array group holds: its shard ids and their content
        (measured times left out, so a deterministic rewrite of a shard keeps it), or with
        ``exact`` their bytes, times and all."""
        h = hashlib.sha256()
        for k in self._kinds(name, kind):
            for rec in self.shards(name, k):
                digest = rec.checksum if exact else rec.content_digest
                h.update(f"{k}\t{name}\t{rec.shard_id}\t{digest}\n".encode())
        return "sha256:" + h.hexdigest()

    # ---------------------------------------------------------------- reading

    def dataset(self, name: str) -> ds.Dataset:
        """A pyarrow dataset over a table's visible shards, read with the declared schema.

        Every shard is checked as it is read: its size, sha256 and Parquet page checksums, its
        footer's schema_version and column types. A shard that fails is set aside (a rerun of
        the stage that writes it redoes it) and a StoreError names it.
        """
        spec = self._table_spec(name)
        present = self._visible(name)
        # Reread when a record or a file changed (a file rewritten behind the store's back too).
        key = tuple((r.shard_id, r.commit, r.checksum, stamp) for r, stamp in present)
        cached = self._table_cache.get(name)
        if cached is None or cached[0] != key:
            schema = spec.arrow_schema()
            parts = [self._read_table_shard(spec, rec) for rec, _stamp in present]
            table = pa.concat_tables(parts) if parts else schema.empty_table()
            self._table_cache[name] = cached = (key, table)
        return ds.dataset(cached[1])

    def read_table(
        self,
        name: str,
        filters: pc.Expression | str | list | None = None,
        columns: list[str] | None = None,
    ) -> pa.Table:
        """A table's committed rows, optionally filtered and with only some columns.

        ``filters`` is a pyarrow Expression, a WHERE string (``"split = 'test'"``, see
        ``qgmg.store.where``) or a list of (column, op, value) tuples as in pyarrow.parquet.
        """
        spec = self._table_spec(name)
        for c in columns or ():
            spec.column(c)
        expr = _filter_expression(filters, spec.column_names)
        dataset = self.dataset(name)
        try:
            return dataset.to_table(columns=columns, filter=expr)
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError, OSError) as e:
            raise StoreError(f"reading table {name!r} failed: {e}") from None

    def read_arrays(
        self,
        group: str,
        shard_id: str,
        names: list[str] | None = None,
        *,
        verify: bool = True,
    ) -> dict[str, np.ndarray]:
        """The arrays (all, or ``names``) of one committed shard, each file's checksum checked
        (a corrupt shard is set aside and named in the StoreError)."""
        spec = self._group_spec(group)
        for n in names or ():
            try:
                spec.array(n)
            except SchemaError as e:
                raise StoreError(str(e)) from None
        check_shard_id(shard_id)
        rec = self._record("arrays", group, shard_id)
        if rec is None or not sfs.is_file(
            sfs.file_info(self.fs, [self._abs(rec.path + "/zarr.json")])[0]
        ):
            raise StoreError(f"array group {group!r} has no committed shard {shard_id!r}")
        base = self._abs(rec.path)
        files: dict[str, bytes] = {}
        for rel, digest in (rec.files or {}).items():
            if names is not None and rel != "zarr.json" and rel.split("/", 1)[0] not in names:
                continue
            where = sfs.join(base, rel)
            try:
                data = sfs.read_file(self.fs, where)
            except FileNotFoundError:
                raise self._bad_shard(rec, f"{where}: missing from committed shard") from None
            if verify and sfs.sha256_hex(data) != digest:
                raise self._bad_shard(rec, f"{where}: checksum mismatch, the shard is corrupt")
            files[rel] = data
        try:
            attrs, arrays = zarr_io.decode(files)
        except Exception as e:  # zarr raises many types on garbage; all mean one thing here
            raise self._bad_shard(rec, f"{base}: not a readable Zarr store ({e})") from None
        if attrs.get(META_VERSION) != self.version:
            raise StoreError(
                f"{base}: schema_version {attrs.get(META_VERSION)!r}, the run's is {self.version}"
            )
        return arrays

    def load_query(self, query_id: str) -> dict[str, Any]:
        """One query: its ``queries`` row plus its arrays (actions cut to their valid length)."""
        table = self.read_table("queries", filters=pc.field("query_id") == query_id)
        if table.num_rows != 1:
            what = "no" if table.num_rows == 0 else f"{table.num_rows}"
            raise StoreError(f"queries table has {what} rows with query_id {query_id!r}")
        row = table.to_pylist()[0]
        arrays = self.read_arrays("queries", row["array_shard"])
        i = row["array_index"]
        n = len(arrays["action_len"])
        if not 0 <= i < n:
            raise StoreError(
                f"query {query_id!r}: array_index {i} outside shard {row['array_shard']!r} (N={n})"
            )
        out = dict(row)
        for name, arr in arrays.items():
            out[name] = arr[i]
        out["actions"] = out["actions"][: int(out["action_len"])]
        return out

    def training_view(self, feasible_only: bool = True, extra: tuple[str, ...] = ()) -> pa.Table:
        """The labels: queries joined with stage 2 on query_id, every queries column plus
        omega_star and c_star, for the feasible queries only (an infeasible one has a stage-2
        row but no label; schema v1 knew no such thing, so all of a v1 run's rows are labels).

        Only table rows are read, never arrays (``qgmg.data.LabelDataset`` reads those lazily
        over this view). ``feasible_only`` False keeps the infeasible queries too; ``extra``
        appends those stage-2 columns the run's schema has (e.g. ``prior_cost``)."""
        queries = self.read_table("queries")
        spec = self._table_spec("stage2")
        feasible = "feasible" in spec.column_names
        more = [c for c in extra if c in spec.column_names and c not in ("omega_star", "c_star")]
        stage2 = self.read_table(
            "stage2",
            columns=["query_id", "omega_star", "c_star", *more],
            filters=pc.field("feasible") if feasible and feasible_only else None,
        )
        keys = stage2.column("query_id")
        if pc.count_distinct(keys).as_py() != len(keys):
            counts = pc.value_counts(keys).to_pylist()
            dup = next(c["values"] for c in counts if c["counts"] > 1)
            raise StoreError(f"stage2 has more than one row for query_id {dup!r}")
        # An index join: Arrow's hash join cannot carry list columns such as omega_star.
        idx = pc.index_in(queries.column("query_id"), value_set=keys)
        keep = pc.is_valid(idx)
        view = queries.filter(keep)
        take = idx.filter(keep)
        for col in ("omega_star", "c_star", *more):
            view = view.append_column(stage2.schema.field(col), stage2.column(col).take(take))
        return view

    # ---------------------------------------------------------------- checks

    def verify(self, repair: bool = False) -> VerifyReport:
        """Check every manifest record and recompute every committed shard's checksum.

        ``repair`` (holding the run's lock, so no driver is writing) sets aside each unsound
        record and each record of a corrupt shard (moved to ``quarantine/``, kept for
        inspection: a restarted job redoes those shards) and removes the orphans: data no record
        names and leftover ``.tmp-*`` files.
        """
        report = VerifyReport()
        with self.lock() if repair else nullcontext():
            for kind, names in (("table", self.schema.tables), ("arrays", self.schema.groups)):
                for name in names:
                    records, unsound = self._scan(kind, name)
                    for path, reason in unsound:
                        stem = path.rsplit("/", 1)[-1].removesuffix(".json")
                        report.problems.append(Problem(kind, name, stem, path, reason))
                        if repair:
                            self._quarantine(path, reason)
                            report.uncommitted.append(f"{kind}:{name}/{stem}")
                    for rec in records:
                        report.checked += 1
                        reason = self._verify_one(rec)
                        if reason:
                            report.problems.append(
                                Problem(kind, name, rec.shard_id, self._abs(rec.path), reason)
                            )
                            if repair and self._set_aside(rec, reason):
                                report.uncommitted.append(f"{kind}:{name}/{rec.shard_id}")
            report.orphans = self._orphans()
            if repair:
                for path in report.orphans:
                    if self._delete(path):
                        report.removed.append(path)
        return report

    def remove(self, name: str) -> bool:
        """Delete the file or folder ``name`` (relative to the run) if it exists; True if it did.

        For free-form files (stage markers, model folders); shards go through ``clear``.
        """
        self._writable()
        return self._delete(self._abs(self._user_path(name)))

    def clear(self, name: str, kind: str | None = None) -> int:
        """Withdraw every committed shard of a table and/or array group (records first, so no
        instant has a record naming missing data); returns how many were withdrawn.

        Every record is checked before anything is deleted: an unsound one is a StoreError
        naming it, and nothing is deleted. A stage redone on new inputs clears its old outputs
        instead of resuming over them.
        """
        self._writable()
        records = [(k, rec) for k in self._kinds(name, kind) for rec in self._records(k, name)]
        for k, rec in records:
            self._delete(self._abs(record_path(k, name, rec.shard_id)))
            self._delete(self._abs(rec.path))
        self._table_cache.pop(name, None)
        return len(records)

    def disk_usage(self) -> int:
        """Bytes of every file under the run root."""
        return sum(i.size or 0 for i in sfs.list_dir(self.fs, self.root, True) if sfs.is_file(i))

    # ---------------------------------------------------------------- internals

    def _kinds(self, name: str, kind: str | None) -> list[str]:
        """``[kind]``, or every kind ``name`` is (a table, an array group, or both)."""
        if kind:
            return [kind]
        kinds = [
            k
            for k, names in (("table", self.schema.tables), ("arrays", self.schema.groups))
            if name in names
        ]
        if not kinds:
            raise StoreError(
                f"unknown table or array group {name!r}; tables: {', '.join(self.schema.tables)}"
                f"; groups: {', '.join(self.schema.groups)}"
            )
        return kinds

    def _abs(self, rel: str) -> str:
        return sfs.join(self.root, rel)

    def _user_path(self, name: str, *, write: bool = True) -> str:
        """``name`` if it is a relative path in the run (one a user may write, if ``write``)."""
        parts = name.replace("\\", "/").split("/") if isinstance(name, str) else [""]
        if not name or name.startswith("/") or any(p in ("", ".", "..") for p in parts):
            raise StoreError(f"bad run path {name!r}: expected a relative path like 'models/x.pt'")
        if not write:
            return name
        if parts[0] in _RESERVED:
            raise StoreError(f"bad run path {name!r}: {parts[0]} is written only by the store")
        if len(parts) == 2 and (name.endswith(".parquet") or name.endswith(".zarr")):
            if parts[0] in self.schema.tables or parts[0] in self.schema.groups:
                raise StoreError(f"bad run path {name!r}: shard files are written by write_rows")
        return name

    def _table_spec(self, name: str) -> TableSpec:
        try:
            return self.schema.table(name)
        except SchemaError as e:
            raise StoreError(str(e)) from None

    def _group_spec(self, name: str):
        try:
            return self.schema.group(name)
        except SchemaError as e:
            raise StoreError(str(e)) from None

    def _put(self, path: str, data: bytes | pa.Buffer) -> None:
        """Write one file of the run (one request on S3)."""
        if self.objects is not None:
            self.objects.put(path, data)
        else:
            sfs.write_file(self.fs, path, data)

    def _put_atomic(self, path: str, data: bytes | pa.Buffer) -> None:
        """Write one file so readers see the old content or the new, never a part."""
        if self.objects is not None:
            self.objects.put(path, data)  # a single put is all or nothing
        else:
            sfs.write_atomic(self.fs, path, data)

    def _delete(self, path: str) -> bool:
        """Delete a file or folder of the run if it is there; True if this call deleted it."""
        if self.objects is not None:
            return self.objects.delete_all(path)
        return sfs.delete(self.fs, path)

    def _read_raw(self, path: str) -> tuple[bytes, str | None] | None:
        """A small file's bytes and (on S3) the ETag they had, or None if it is absent."""
        if self.objects is not None:
            return self.objects.get(path)
        try:
            return sfs.read_file(self.fs, path), None
        except FileNotFoundError:
            return None

    def _list_stamped(self, folder: str) -> list[tuple[str, Any]]:
        """(path, stamp) of each file in ``folder``: its ETag on S3, else (mtime, size)."""
        if self.objects is not None:
            return [(path, etag) for path, etag, _size in self.objects.list(folder)]
        return [
            (i.path, (i.mtime_ns, i.size)) for i in sfs.list_dir(self.fs, folder) if sfs.is_file(i)
        ]

    def _index(self, folder: str, listing: list[tuple[str, Any]]) -> dict[str, tuple[str, Any]]:
        """The compacted index of a records folder as the listing shows it ({} if none)."""
        path = sfs.join(folder, INDEX_FILE)
        stamp = next((st for p, st in listing if p == path), None)
        if stamp is None:
            return {}
        cached = self._index_cache.get(folder)
        if cached is not None and cached[0] == stamp:
            return cached[1]
        got = self._read_raw(path)
        if got is None:
            return {}
        index = parse_index(got[0])
        self._index_cache[folder] = (got[1] or stamp, index)
        return index

    def compact(self) -> int:
        """Write each table's and group's manifest index where its records changed since the
        last one (S3 only: there it spares a reader one request per record); returns how many
        were written. The driver holding the run's lock does it when a stage ends and when it
        lets go of the lock."""
        if self.objects is None or self.read_only:
            return 0
        written = 0
        for kind, names in (("table", self.schema.tables), ("arrays", self.schema.groups)):
            for name in names:
                folder = self._abs(record_dir(kind, name))
                listing = self._list_stamped(folder)
                good = {id(r) for r in self._scan(kind, name, listing)[0]}
                entries = {}
                for path, _stamp in listing:
                    cached = self._record_cache.get(path)
                    if cached is not None and id(cached[1]) in good:  # sound, as read now
                        entries[path.rsplit("/", 1)[-1]] = cached
                current = self._index(folder, listing)
                if {b: st for b, (st, _r) in entries.items()} == {
                    b: st for b, (st, _r) in current.items()
                }:
                    continue
                if not entries and not current:
                    continue
                self.objects.put(sfs.join(folder, INDEX_FILE), index_bytes(entries))
                written += 1
        return written

    def _compact_quietly(self) -> None:
        """``compact`` when a driver lets go of its lock: the index only saves requests, so a
        failure to write it is a warning, not an error."""
        try:
            self.compact()
        except (OSError, StoreError) as e:
            warnings.warn(f"{self.uri}: manifest index not written ({e})", stacklevel=2)

    def _parse_record(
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

    def _record(self, kind: str, name: str, shard_id: str) -> ShardRecord | None:
        """One shard's record, or None; StoreError if it is unsound."""
        path = self._abs(record_path(kind, name, shard_id))
        got = self._read_raw(path)
        return None if got is None else self._parse_record(path, kind, name, got[0])

    def _scan(
        self, kind: str, name: str, listing: list[tuple[str, Any]] | None = None
    ) -> tuple[list[ShardRecord], list[tuple[str, str]]]:
        """The sound records of a table or group (by shard id), and (path, reason) of each
        unsound one, from one listing of its folder. Records unchanged since this process read
        them, or since the folder's index was compacted, are not read again."""
        good, bad = [], []
        folder = self._abs(record_dir(kind, name))
        if listing is None:
            listing = self._list_stamped(folder)
        index = self._index(folder, listing)
        for path, stamp in listing:
            base = path.rsplit("/", 1)[-1]
            if base.startswith(".") or not base.endswith(".json"):
                continue
            cached = self._record_cache.get(path)
            if cached is not None and cached[0] == stamp:
                good.append(cached[1])
                continue
            try:
                hit = index.get(base)
                if hit is not None and hit[0] == stamp:
                    rec = self._parse_record(path, kind, name, hit[1])
                else:
                    got = self._read_raw(path)
                    if got is None:  # removed by a concurrent rerun of that shard
                        continue
                    # The stamp of what was read (a rewrite may have come after the listing).
                    stamp = got[1] or stamp
                    rec = self._parse_record(path, kind, name, got[0])
            except RecordError as e:
                bad.append((path, str(e)))
                continue
            self._record_cache[path] = (stamp, rec)
            good.append(rec)
        return sorted(good, key=lambda r: r.shard_id), bad

    def _records(self, kind: str, name: str) -> list[ShardRecord]:
        """The records of a table or group; StoreError naming the first unsound one."""
        good, bad = self._scan(kind, name)
        if bad:
            raise StoreError(f"{bad[0][1]}; `qgmg info {self.uri} --verify --repair` sets it aside")
        return good

    def _present(
        self, kind: str, name: str
    ) -> tuple[list[tuple[ShardRecord, tuple]], list[tuple[ShardRecord, str]]]:
        """(record, (mtime, size) of its data) of each shard whose data is present (a table
        file of its recorded size), and (record, reason) of the others, from one listing of
        the data folder."""
        records = self._records(kind, name)
        entries = {i.base_name: i for i in sfs.list_dir(self.fs, self._abs(name))}
        ok, bad = [], []
        for rec in records:
            info = entries.get(rec.path.rsplit("/", 1)[-1])
            if info is None or not (sfs.is_file(info) if kind == "table" else sfs.is_dir(info)):
                bad.append((rec, f"{self._abs(rec.path)}: missing"))
            elif kind == "table" and info.size != rec.bytes:
                bad.append(
                    (
                        rec,
                        f"{self._abs(rec.path)}: {info.size} bytes, the manifest recorded "
                        f"{rec.bytes}: the shard is truncated or was replaced outside the store",
                    )
                )
            else:
                ok.append((rec, (info.mtime_ns, info.size)))
        return ok, bad

    def _visible(self, name: str) -> list[tuple[ShardRecord, tuple]]:
        """A table's readable shards; a shard whose data is missing or of the wrong size is
        set aside and named in a StoreError, so no read silently leaves rows out."""
        ok, bad = self._present("table", name)
        if bad:
            for rec, reason in bad:
                self._set_aside(rec, reason)
            raise StoreError(
                f"table {name!r}: {len(bad)} bad shard(s) set aside ({bad[0][1]}); rerun the "
                f"stage that writes {name!r} to redo them"
            )
        return ok

    def _read_table_shard(self, spec: TableSpec, rec: ShardRecord) -> pa.Table:
        """One Parquet shard, checked against its record and the declared schema."""
        path = self._abs(rec.path)
        try:
            data = sfs.read_file(self.fs, path)
        except FileNotFoundError:
            raise self._bad_shard(rec, f"{path}: missing") from None
        if "sha256:" + sfs.sha256_hex(data) != rec.checksum:
            raise self._bad_shard(rec, f"{path}: checksum mismatch, the shard is corrupt")
        declared = spec.arrow_schema()
        try:
            pf = pq.ParquetFile(pa.BufferReader(data), page_checksum_verification=True)
            _check_file_schema(path, pf.schema_arrow, declared)
            table = pf.read(columns=list(declared.names))
        except (pa.ArrowInvalid, OSError) as e:
            raise self._bad_shard(rec, f"{path}: not a readable Parquet file ({e})") from None
        return table.cast(declared)

    def _bad_shard(self, rec: ShardRecord, reason: str) -> StoreError:
        """Set a shard that failed a read aside and say so (to be raised)."""
        moved = self._set_aside(rec, reason)
        what = "set aside; a rerun of the stage that writes it redoes it" if moved else "reread"
        return StoreError(f"{reason} ({rec.kind} {rec.name}/{rec.shard_id} {what})")

    def _set_aside(self, rec: ShardRecord, reason: str) -> bool:
        """Move a bad shard's record to quarantine/ if it is still the current one (a rewrite
        in between may have replaced it); True if it was moved."""
        path = self._abs(record_path(rec.kind, rec.name, rec.shard_id))
        got = self._read_raw(path)
        if got is None:
            return False
        try:
            current = self._parse_record(path, rec.kind, rec.name, got[0])
        except StoreError:
            current = rec  # the record went bad itself: set it aside all the same
        if (current.commit, current.checksum) != (rec.commit, rec.checksum):
            return False
        self._quarantine(path, reason, got)
        self._table_cache.pop(rec.name, None)
        return True

    def _quarantine(
        self, record: str, reason: str, got: tuple[bytes, str | None] | None = None
    ) -> None:
        """Keep a record (and why) under quarantine/, then withdraw it from the manifest (on
        S3 only if it is still what was read: a rewrite in between is not withdrawn)."""
        rel = record[len(self.root) + 1 :]
        got = got or self._read_raw(record)
        if got is None:
            return
        raw = got[0].decode("utf-8", "replace")
        note = {"record": rel, "reason": reason, "time": _now(), "content": raw}
        stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S%f")
        self._put_atomic(self._abs(f"{QUARANTINE}/{rel}.{stamp}.json"), _json_bytes(note))
        if self.objects is not None:
            self.objects.delete(record, got[1])
        else:
            self._delete(record)

    def _commit(
        self,
        kind: str,
        name: str,
        shard_id: str,
        write: Any,
        *,
        rows: int,
        checksum: str,
        nbytes: int,
        content: str,
        files: dict[str, str] | None = None,
    ) -> ShardRecord:
        """Write a shard's data under a fresh key (``write(path)``), then put its record in
        place; the data of the record it replaced is deleted only after that."""
        self._writable()
        commit = new_commit()
        rel = data_path(kind, name, shard_id, commit)
        final = self._abs(rel)
        if sfs.is_local(self.fs):  # invisible to anyone listing the folder until whole
            tmp = sfs.temp_name(final)
            write(tmp)
            crash_point("before_rename")  # tests: a writer killed here
            self.fs.move(tmp, final)
        else:  # object stores cannot rename a folder; the key is this write's own anyway
            write(final)
        crash_point("before_record")
        writer = self._writer
        rec = ShardRecord(
            kind=kind,
            name=name,
            shard_id=shard_id,
            rows=rows,
            path=rel,
            checksum=checksum,
            bytes=nbytes,
            time=_now(),
            files=files,
            commit=commit,
            content=content,
            writer=writer,
        )
        path = self._abs(record_path(kind, name, shard_id))
        if self.objects is not None:
            return self._commit_conditional(path, rec, final)
        try:
            old = self._record(kind, name, shard_id)
        except StoreError:
            old = None  # an unsound record names nothing we may delete; it is replaced
        sfs.write_atomic(self.fs, path, rec.to_json())
        if old is not None and old.path != rel:
            self._delete(self._abs(old.path))
        return rec

    def _commit_conditional(self, path: str, rec: ShardRecord, final: str) -> ShardRecord:
        """Put a record in place on S3 with no rename: created only if the shard has none
        (If-None-Match), or put over the very record this writer read (If-Match its ETag).

        Of two writers of one shard exactly one record wins: the other finds the condition
        failed, deletes its own data (no record names it) and returns the winner's record, so
        readers only ever see one whole shard. The data of a record that was replaced is deleted
        once its successor is in place."""
        got = self.objects.get(path)
        old = None
        if got is not None:
            try:
                old = self._parse_record(path, rec.kind, rec.name, got[0])
            except StoreError:
                old = None  # an unsound record names nothing we may delete; it is replaced
        data = rec.to_json()
        if got is None:
            etag = self.objects.create(path, data)
        else:
            etag = self.objects.replace(path, data, got[1])
        if etag is None:  # another writer committed this shard since we looked: it won
            self._delete(final)
            winner = self._record(rec.kind, rec.name, rec.shard_id)
            if winner is None:
                raise StoreError(
                    f"{rec.kind} {rec.name}/{rec.shard_id}: another writer committed and "
                    "withdrew this shard while this one committed it; rerun to write it"
                )
            return winner
        self._record_cache[path] = (etag, rec)
        if old is not None and old.path != rec.path:
            self._delete(self._abs(old.path))
        return rec

    def _verify_one(self, rec: ShardRecord) -> str | None:
        base = self._abs(rec.path)
        try:
            if rec.kind == "table":
                data = sfs.read_file(self.fs, base)
                ok = "sha256:" + sfs.sha256_hex(data) == rec.checksum
                size = f"{len(data)} bytes, {rec.bytes} recorded"
                return None if ok else f"checksum mismatch ({size})"
            for rel, digest in (rec.files or {}).items():
                if sfs.sha256_hex(sfs.read_file(self.fs, sfs.join(base, rel))) != digest:
                    return f"checksum mismatch in {rel}"
            if store_checksum(rec.files or {}) != rec.checksum:
                return "the record's file list does not match its checksum"
        except FileNotFoundError as e:
            return f"missing: {e}"
        return None

    def _orphans(self) -> list[str]:
        """Data entries in the table and group folders that no sound record names, and every
        ``.tmp-*`` file or folder anywhere in the run (writers killed before renaming)."""
        names = set(self.schema.tables) | set(self.schema.groups)
        expected = set()
        for kind, group in (("table", self.schema.tables), ("arrays", self.schema.groups)):
            for name in group:
                expected |= {self._abs(r.path) for r in self._scan(kind, name)[0]}
        out = set()
        for name in sorted(names):
            for info in sfs.list_dir(self.fs, self._abs(name)):
                base = info.base_name
                if base.endswith((".parquet", ".zarr")) and info.path not in expected:
                    out.add(info.path)
        for info in sfs.list_dir(self.fs, self.root, True):
            if info.base_name.startswith(".tmp-"):
                out.add(info.path)
        return sorted(out)


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


def _json_bytes(obj: Any) -> bytes:
    return (json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n").encode()


def _store_config(config: dict[str, Any]) -> StoreConfig:
    """The run's store settings, checked like any config section (defaults if absent)."""
    try:
        return C.section("store", config.get("store", {}))
    except C.ConfigError as e:
        raise StoreError(f"config section 'store' is invalid: {e}") from None


def _table_content(spec: TableSpec, table: pa.Table) -> str:
    """sha256 of a table shard's rows without its measured (wall-clock) columns."""
    keep = [c.name for c in spec.columns if not c.measured]
    rows = table.select(keep).to_pylist()
    text = json.dumps(rows, sort_keys=True, separators=(",", ":"))
    return "sha256:" + sfs.sha256_hex(text.encode())


def _arrays_content(arrays: dict[str, np.ndarray]) -> str:
    """sha256 of an array shard's arrays: names, dtypes, shapes and values."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}\t{a.dtype.str}\t{a.shape}\n".encode())
        h.update(a.tobytes())
    return "sha256:" + h.hexdigest()


def _check_same(uri: str, run: Run, config: dict[str, Any], seed: int) -> None:
    """A restarted job must compute what the run holds: same seed, same config."""
    if run.seed != seed:
        raise StoreError(f"{uri}: existing run has seed {run.seed}, not {seed}; use a new output")
    mine = json.loads(json.dumps(config))
    diff = [k for k in _diff_keys(run.config, mine) if k.split(".")[0] not in _RESUME_FREE]
    if diff:
        diff = sorted(diff)
        raise StoreError(
            f"{uri}: existing run has another config (differs at {', '.join(diff[:5])}); "
            "use a new output"
        )


def _diff_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in set(a) | set(b):
            out += _diff_keys(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in _VERSIONED:
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            continue
    return out


def _git_state() -> dict[str, Any] | None:
    """The commit (and whether the tree was dirty) of the qgmg source, if it is a git checkout."""
    repo = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, timeout=5
        )
        if commit.returncode != 0:
            return None
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=repo,
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit.stdout.strip(), "dirty": bool(status.stdout.strip())}


def _check_file_schema(path: str, physical: pa.Schema, declared: pa.Schema) -> None:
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


def _filter_expression(filters: Any, columns: tuple[str, ...]) -> pc.Expression | None:
    if filters is None or isinstance(filters, pc.Expression):
        return filters
    if isinstance(filters, str):
        return parse_where(filters, columns)
    if isinstance(filters, list):
        for item in filters:
            for term in item if item and isinstance(item[0], (list, tuple)) else [item]:
                if term[0] not in columns:
                    raise StoreError(f"filter on unknown column {term[0]!r}")
        return pq.filters_to_expression(filters)
    raise StoreError(
        f"filters must be an Expression, a WHERE string or a list of tuples, got {type(filters)}"
    )
