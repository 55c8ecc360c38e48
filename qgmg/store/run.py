"""A run: one output URI holding run.json, committed Parquet and Zarr shards, and their manifest.

Writers put each shard at a temporary name, rename it to a name derived from its ids, then commit
a manifest record; readers see only shards whose record exists and whose data is present, so a
killed writer leaves nothing visible and a restarted job skips exactly what ``committed`` lists.
Nothing here knows about Ray or trees: the schema says what a table or array group holds.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import subprocess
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
from qgmg.store import fs as sfs
from qgmg.store import zarr_io
from qgmg.store.errors import StoreError
from qgmg.store.manifest import (
    ShardRecord,
    check_shard_id,
    data_path,
    record_dir,
    record_path,
    store_checksum,
)
from qgmg.store.schema import (
    META_NAME,
    META_SHARD,
    META_VERSION,
    SCHEMA_VERSION,
    Schema,
    SchemaError,
    load_schema,
    types_match,
)
from qgmg.store.validate import conform_arrays, conform_rows
from qgmg.store.where import parse_where

RUN_FILE = "run.json"
# Test hook: a writer process exits abruptly at this point ("before_rename" | "before_manifest"),
# so tests can show that a killed writer leaves nothing visible.
CRASH_ENV = "QGMG_STORE_CRASH"
_CRASH_EXIT = 86
_VERSIONED = ("qgmg", "numpy", "pyarrow", "zarr", "torch", "taichi", "ray", "cma", "duckdb")
_RESERVED = ("manifest", RUN_FILE)
# Config sections that say how to compute, not what: a run may resume with other values.
_RESUME_FREE = ("ray",)


@dataclass(frozen=True)
class Problem:
    """One shard that failed verification."""

    kind: str
    name: str
    shard_id: str
    path: str
    reason: str


@dataclass
class VerifyReport:
    """What ``Run.verify`` found: shards checked, problems, unreferenced data entries."""

    checked: int = 0
    problems: list[Problem] = field(default_factory=list)
    orphans: list[str] = field(default_factory=list)  # temp or replaced data no record names
    uncommitted: list[str] = field(default_factory=list)  # records removed by repair=True

    @property
    def ok(self) -> bool:
        return not self.problems


class Run:
    """One run directory (or object-store prefix); see the module docstring for the protocol."""

    def __init__(self, uri: str, fs: Any, root: str, meta: dict[str, Any], schema: Schema):
        """Use ``Run.create`` or ``Run.open``; this only holds what they read."""
        self.uri = uri
        self.fs, self.root = fs, root
        self.meta = meta
        self.schema = schema
        self.config: dict[str, Any] = meta["config"]
        self.seed: int = meta["seed"]
        self.dims: dict[str, int] = schema.resolve_dims(self.config)
        self.store_config = _store_config(self.config)

    # ---------------------------------------------------------------- create / open

    @classmethod
    def create(
        cls, uri: str, config_dict: dict[str, Any], seed: int, *, exist_ok: bool = True
    ) -> Run:
        """Create a run at ``uri`` (or open it if it exists with the same config and seed)."""
        if not isinstance(config_dict, dict):
            raise StoreError(f"config_dict must be a dict, got {type(config_dict).__name__}")
        if not isinstance(seed, int) or isinstance(seed, bool):
            raise StoreError(f"seed must be an integer, got {seed!r}")
        schema = load_schema()
        schema.resolve_dims(config_dict)
        _store_config(config_dict)
        fs, root = sfs.resolve(uri)
        if sfs.is_file(sfs.file_info(fs, [sfs.join(root, RUN_FILE)])[0]):
            if not exist_ok:
                raise StoreError(f"{uri}: a run already exists here (exist_ok=False)")
            run = cls.open(uri)
            _check_same(uri, run, config_dict, seed)
            return run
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
        sfs.write_atomic(fs, sfs.join(root, RUN_FILE), _json_bytes(meta))
        return cls(uri, fs, root, meta, schema)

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
        if meta.get("schema_version") != SCHEMA_VERSION:
            raise StoreError(
                f"{path}: schema_version {meta.get('schema_version')!r}, "
                f"this qgmg reads {SCHEMA_VERSION}"
            )
        return cls(uri, fs, root, meta, load_schema())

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
        pq.write_table(data, sink, compression=compression, compression_level=level)
        buf = sink.getvalue()
        rel = data_path("table", table, shard_id)
        rec = ShardRecord(
            kind="table",
            name=table,
            shard_id=shard_id,
            rows=data.num_rows,
            path=rel,
            checksum="sha256:" + sfs.sha256_hex(buf),
            bytes=buf.size,
            time=_now(),
        )
        final = self._abs(rel)
        tmp = sfs.temp_name(final)
        sfs.write_file(self.fs, tmp, buf)
        self._commit(rec, tmp, final, is_dir=False)
        return rec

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
        rel = data_path("arrays", group, shard_id)
        rec = ShardRecord(
            kind="arrays",
            name=group,
            shard_id=shard_id,
            rows=n,
            path=rel,
            checksum=store_checksum(sums),
            bytes=sum(len(b) for b in files.values()),
            time=_now(),
            files=sums,
        )
        final = self._abs(rel)
        tmp = sfs.temp_name(final)
        for name, data in files.items():
            sfs.write_file(self.fs, sfs.join(tmp, name), data)
        self._commit(rec, tmp, final, is_dir=True)
        return rec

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

    def write_bytes(self, name: str, data: bytes) -> str:
        """Atomically write a file (e.g. a model checkpoint) at ``name``; returns its path."""
        path = self._abs(self._user_path(name))
        sfs.write_atomic(self.fs, path, data)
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
            self.fs.create_dir(path.rsplit("/", 1)[0], recursive=True)
        return path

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
        """The visible shards of a table or array group: recorded and present, by shard id."""
        if kind == "table":
            self._table_spec(name)
        elif kind == "arrays":
            self._group_spec(name)
        else:
            raise StoreError(f"unknown kind {kind!r}; expected 'table' or 'arrays'")
        records = self._records(kind, name)
        probe = [
            self._abs(r.path) if kind == "table" else self._abs(r.path + "/zarr.json")
            for r in records
        ]
        infos = sfs.file_info(self.fs, probe)
        return [r for r, info in zip(records, infos, strict=True) if sfs.is_file(info)]

    def committed(self, name: str, kind: str | None = None) -> set[str]:
        """Shard ids committed for a table or array group (for resume).

        A name that is both a table and an array group (``queries``, ``interactions``) with
        ``kind=None`` counts a shard only when both its rows and its arrays are committed.
        """
        kinds = self._kinds(name, kind)
        sets = [{r.shard_id for r in self.shards(name, k)} for k in kinds]
        return set.intersection(*sets)

    def rows(self, name: str) -> int:
        """Rows committed in a table."""
        return sum(r.rows for r in self.shards(name, "table"))

    # ---------------------------------------------------------------- reading

    def dataset(self, name: str) -> ds.Dataset:
        """A pyarrow dataset over a table's visible shards, read with the declared schema.

        Every file's footer is checked first: its schema_version and column types must match.
        """
        spec = self._table_spec(name)
        schema = spec.arrow_schema()
        records = self.shards(name, "table")
        paths = [self._abs(r.path) for r in records]
        for rec, info in zip(records, sfs.file_info(self.fs, paths), strict=True):
            if info.size != rec.bytes:
                raise StoreError(
                    f"{info.path}: {info.size} bytes, the manifest recorded {rec.bytes}: the "
                    "shard is truncated or was replaced outside the store (run verify)"
                )
        dataset = ds.dataset(paths, schema=schema, format="parquet", filesystem=self.fs)
        for fragment in dataset.get_fragments():
            try:
                physical = fragment.physical_schema
            except (pa.ArrowInvalid, OSError) as e:
                raise StoreError(f"{fragment.path}: not a readable Parquet file ({e})") from None
            _check_file_schema(fragment.path, physical, schema)
        return dataset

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
        """The arrays (all, or ``names``) of one committed shard, each file's checksum checked."""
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
                raise StoreError(f"{where}: missing from committed shard {shard_id!r}") from None
            if verify and sfs.sha256_hex(data) != digest:
                raise StoreError(f"{where}: checksum mismatch, the shard is corrupt")
            files[rel] = data
        try:
            attrs, arrays = zarr_io.decode(files)
        except Exception as e:  # zarr raises many types on garbage; all mean one thing here
            raise StoreError(f"{base}: not a readable Zarr store ({e})") from None
        if attrs.get(META_VERSION) != SCHEMA_VERSION:
            raise StoreError(
                f"{base}: schema_version {attrs.get(META_VERSION)!r}, this qgmg reads "
                f"{SCHEMA_VERSION}"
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

    def training_view(self) -> pa.Table:
        """Queries joined with stage 2 on query_id: every queries column plus omega_star, c_star."""
        queries = self.read_table("queries")
        stage2 = self.read_table("stage2", columns=["query_id", "omega_star", "c_star"])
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
        for col in ("omega_star", "c_star"):
            view = view.append_column(stage2.schema.field(col), stage2.column(col).take(take))
        return view

    # ---------------------------------------------------------------- checks

    def verify(self, repair: bool = False) -> VerifyReport:
        """Recompute every committed shard's checksum; with ``repair`` drop the bad records.

        Dropping a record makes a restarted job redo that shard instead of skipping it.
        """
        report = VerifyReport()
        for kind, names in (("table", self.schema.tables), ("arrays", self.schema.groups)):
            for name in names:
                for rec in self._records(kind, name):
                    report.checked += 1
                    reason = self._verify_one(rec)
                    if reason:
                        report.problems.append(
                            Problem(kind, name, rec.shard_id, self._abs(rec.path), reason)
                        )
                        if repair:
                            self.fs.delete_file(self._abs(record_path(kind, name, rec.shard_id)))
                            report.uncommitted.append(f"{kind}:{name}/{rec.shard_id}")
        report.orphans = self._orphans()
        return report

    def remove(self, name: str) -> bool:
        """Delete the file or folder ``name`` (relative to the run) if it exists; True if it did.

        For free-form files (stage markers, model folders); shards go through ``clear``.
        """
        path = self._abs(self._user_path(name))
        info = sfs.file_info(self.fs, [path])[0]
        if sfs.is_dir(info):
            self.fs.delete_dir(path)
        elif sfs.is_file(info):
            self.fs.delete_file(path)
        else:
            return False
        return True

    def clear(self, name: str, kind: str | None = None) -> int:
        """Withdraw every committed shard of a table and/or array group (records first, so no
        instant has a record naming missing data); returns how many were withdrawn.

        A stage redone on new inputs clears its old outputs instead of resuming over them.
        """
        n = 0
        for k in self._kinds(name, kind):
            for rec in self._records(k, name):
                self.fs.delete_file(self._abs(record_path(k, name, rec.shard_id)))
                data = self._abs(rec.path)
                info = sfs.file_info(self.fs, [data])[0]
                if sfs.is_dir(info):
                    self.fs.delete_dir(data)
                elif sfs.is_file(info):
                    self.fs.delete_file(data)
                n += 1
        return n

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

    def _table_spec(self, name: str):
        try:
            return self.schema.table(name)
        except SchemaError as e:
            raise StoreError(str(e)) from None

    def _group_spec(self, name: str):
        try:
            return self.schema.group(name)
        except SchemaError as e:
            raise StoreError(str(e)) from None

    def _record(self, kind: str, name: str, shard_id: str) -> ShardRecord | None:
        path = self._abs(record_path(kind, name, shard_id))
        try:
            return ShardRecord.from_json(sfs.read_file(self.fs, path), path)
        except FileNotFoundError:
            return None
        except ValueError as e:
            raise StoreError(str(e)) from None

    def _records(self, kind: str, name: str) -> list[ShardRecord]:
        entries = sfs.list_dir(self.fs, self._abs(record_dir(kind, name)))
        out = []
        for info in entries:
            base = info.base_name
            if not sfs.is_file(info) or base.startswith(".") or not base.endswith(".json"):
                continue
            try:
                rec = ShardRecord.from_json(sfs.read_file(self.fs, info.path), info.path)
            except FileNotFoundError:  # removed by a concurrent rerun of that shard
                continue
            except ValueError as e:
                raise StoreError(str(e)) from None
            out.append(rec)
        return sorted(out, key=lambda r: r.shard_id)

    def _commit(self, rec: ShardRecord, tmp: str, final: str, *, is_dir: bool) -> None:
        """Rename the written temp data into place and record it; see the module docstring."""
        _crash_point("before_rename")
        rec_path = self._abs(record_path(rec.kind, rec.name, rec.shard_id))
        # A rerun first withdraws the old record, so no instant has a record naming other data.
        if sfs.is_file(sfs.file_info(self.fs, [rec_path])[0]):
            self.fs.delete_file(rec_path)
        if is_dir and sfs.is_dir(sfs.file_info(self.fs, [final])[0]):
            self.fs.delete_dir(final)  # a directory cannot be renamed over another
        self.fs.move(tmp, final)
        _crash_point("before_manifest")
        sfs.write_atomic(self.fs, rec_path, rec.to_json())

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
        names = set(self.schema.tables) | set(self.schema.groups)
        expected = set()
        for kind, group in (("table", self.schema.tables), ("arrays", self.schema.groups)):
            for name in group:
                expected |= {self._abs(r.path) for r in self._records(kind, name)}
        out = []
        for name in sorted(names):
            for info in sfs.list_dir(self.fs, self._abs(name)):
                base = info.base_name
                is_data = base.endswith((".parquet", ".zarr")) or base.startswith(".tmp-")
                if is_data and info.path not in expected:
                    out.append(info.path)
        return out


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def _crash_point(name: str) -> None:
    if os.environ.get(CRASH_ENV) == name:
        os._exit(_CRASH_EXIT)


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


def _json_bytes(obj: Any) -> bytes:
    return (json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n").encode()


def _store_config(config: dict[str, Any]) -> StoreConfig:
    """The run's store settings, checked like any config section (defaults if absent)."""
    section = config.get("store", {})
    if not isinstance(section, dict):
        raise StoreError(f"config section 'store' must be an object, got {section!r}")
    try:
        return C.override(C.Config(), {f"store.{k}": v for k, v in section.items()}).store
    except C.ConfigError as e:
        raise StoreError(f"config section 'store' is invalid: {e}") from None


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
    if version != str(SCHEMA_VERSION):
        raise StoreError(f"{path}: schema_version {version!r}, this qgmg reads {SCHEMA_VERSION}")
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
