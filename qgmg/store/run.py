"""A run: one output URI holding run.json, committed Parquet and Zarr shards, and their manifest.

``Run`` is the store's one public face; its parts live beside it. Writers put each write of a
shard under a key of its own, then commit it by putting its manifest record in place
(``qgmg.store.commit``); readers see only shards whose record is sound and whose data is there
(``qgmg.store.catalog``), so a killed writer leaves nothing visible and a restarted job skips
exactly what ``committed`` lists. What is read is checked: every file's sha256 against its record
(and Parquet page checksums), so a corrupt shard is caught on read, set aside (its record moved
to ``quarantine/``, ``qgmg.store.integrity``) and redone by the next run. One driver writes a run
at a time (``lock``). The files live on a file system or on S3 (``qgmg.store.backends``); run.json
says what the run was made with (``qgmg.store.provenance``).
Nothing here knows about Ray or trees: the schema says what a table or array group holds.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds

from qgmg import config
from qgmg.config import StoreConfig
from qgmg.store import fs as sfs
from qgmg.store import integrity, provenance
from qgmg.store.backends import Backend, backend_for
from qgmg.store.catalog import Catalog
from qgmg.store.commit import commit_arrays, commit_rows
from qgmg.store.errors import StoreError
from qgmg.store.integrity import QUARANTINE, VerifyReport
from qgmg.store.lock import LOCK_FILE, RunLock, ensure_held
from qgmg.store.manifest import ShardRecord, check_shard_id, check_writer, record_path
from qgmg.store.schema import (
    READABLE_VERSIONS,
    SCHEMA_VERSION,
    Schema,
    SchemaError,
    TableSpec,
    load_schema,
)
from qgmg.store.validate import conform_arrays, conform_rows
from qgmg.store.where import filter_expression

RUN_FILE = "run.json"
_RESERVED = ("manifest", RUN_FILE, LOCK_FILE, QUARANTINE)


class Run:
    """One run directory (or object-store prefix); see the module docstring for the protocol."""

    def __init__(
        self, uri: str, fs: Any, root: str, meta: dict[str, Any], schema: Schema, backend: Backend
    ):
        """Use ``Run.create`` or ``Run.open``; this only holds what they read."""
        self.uri = uri
        self.fs, self.root = fs, root
        self.backend = backend
        # On S3: conditional puts for records, run.json and the lock, and listings with ETags.
        self.objects = backend.objects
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
        self.catalog = Catalog(backend, uri, root, schema)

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
        backend = backend_for(uri, fs)
        path = sfs.join(root, RUN_FILE)
        if not sfs.is_file(sfs.file_info(fs, [path])[0]):
            try:
                config_json = json.loads(json.dumps(config_dict, allow_nan=False))
            except (TypeError, ValueError) as e:
                raise StoreError(f"config_dict is not plain JSON data ({e})") from None
            meta = provenance.run_meta(schema, config_json, seed, SCHEMA_VERSION)
            sfs.make_dirs(fs, root)
            if backend.create_exclusive(path, sfs.json_bytes(meta)):
                return cls(uri, fs, root, meta, schema, backend)
        if not exist_ok:
            raise StoreError(f"{uri}: a run already exists here (exist_ok=False)")
        run = cls.open(uri)
        run._writable()  # resuming a run needs it to be of the version this qgmg writes
        provenance.check_same(uri, run, config_dict, seed)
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
        meta = provenance.parse_run_json(path, raw, READABLE_VERSIONS)
        try:
            schema = load_schema(version=meta["schema_version"])
            return cls(uri, fs, root, meta, schema, backend_for(uri, fs))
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
        return commit_rows(
            self.catalog, spec, shard_id, data, self.store_config, self._writer, self._writable
        )

    def write_arrays(self, group: str, shard_id: str, arrays: dict[str, np.ndarray]) -> ShardRecord:
        """Validate ``arrays`` against the group's schema and commit them as one Zarr v3 store."""
        spec = self._group_spec(group)
        check_shard_id(shard_id)
        arrays, n = conform_arrays(spec, arrays, self.dims)
        return commit_arrays(
            self.catalog, spec, shard_id, arrays, n, self.store_config, self._writer, self._writable
        )

    def write_json(self, name: str, obj: Any) -> str:
        """Atomically write ``obj`` as JSON at ``name`` (relative to the run); returns its path."""
        try:
            data = sfs.json_bytes(obj)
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
        self.backend.put_atomic(path, data)
        return path

    def read_bytes(self, name: str) -> bytes:
        """The bytes of a file written with ``write_bytes``."""
        return self.backend.read(self._abs(self._user_path(name, write=False)))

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
        return self.backend.stamp(self._abs(self._user_path(name, write=False)))

    @contextmanager
    def local_file(self, name: str) -> Iterator[Path]:
        """A path on this machine holding the file ``name`` for the block (the file itself in
        a local run, else a temporary copy); FileNotFoundError if there is none."""
        with self.backend.local_file(self._abs(self._user_path(name, write=False))) as local:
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

        def write_back(sub: str, data: bytes) -> None:
            self.write_bytes(f"{rel}/{sub}", data)

        with self.backend.local_dir(self._abs(rel), write_back) as local:
            yield local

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
        return [rec for rec, _stamp in self.catalog.present(kind, name)[0]]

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
        """A pyarrow dataset over a table's rows: what ``qgmg query`` registers with DuckDB
        (and ``read_table`` filters). It is an in-memory dataset of the visible shards, all
        read and checked when it is made (not a lazy scan of the files): each shard's size,
        sha256 and Parquet page checksums, its footer's schema_version and column types. A
        shard that fails is set aside (a rerun of the stage that writes it redoes it) and a
        StoreError names it.
        """
        return ds.dataset(self.catalog.table(self._table_spec(name)))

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
        expr = filter_expression(filters, spec.column_names)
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
        rec = self.catalog.array_record(group, shard_id)

        def wanted(rel: str) -> bool:
            return names is None or rel == "zarr.json" or rel.split("/", 1)[0] in names

        files = self.catalog.array_files(rec, wanted, verify)
        return self.catalog.decode(rec, files, self.version)

    def load_query(self, query_id: str) -> dict[str, Any]:
        """One query: its ``queries`` row plus its arrays (actions cut to their valid length).
        Only the chunks holding the query's sample are read, not its whole shard."""
        table = self.read_table("queries", filters=pc.field("query_id") == query_id)
        if table.num_rows != 1:
            what = "no" if table.num_rows == 0 else f"{table.num_rows}"
            raise StoreError(f"queries table has {what} rows with query_id {query_id!r}")
        row = table.to_pylist()[0]
        rec = self.catalog.array_record("queries", row["array_shard"])
        i = row["array_index"]
        n, arrays = self.catalog.read_sample(rec, i, self.version, "action_len")
        if arrays is None:
            raise StoreError(
                f"query {query_id!r}: array_index {i} outside shard {row['array_shard']!r} (N={n})"
            )
        out = {**row, **arrays}
        out["actions"] = out["actions"][: int(out["action_len"])]
        return out

    # ---------------------------------------------------------------- checks

    def verify(self, repair: bool = False) -> VerifyReport:
        """Check every manifest record and recompute every committed shard's checksum.

        ``repair`` (holding the run's lock, so no driver is writing) sets aside each unsound
        record and each record of a corrupt shard (moved to ``quarantine/``, kept for
        inspection: a restarted job redoes those shards) and removes the orphans: data no record
        names and leftover ``.tmp-*`` files.
        """
        return integrity.verify(self.catalog, self.lock() if repair else nullcontext(), repair)

    def remove(self, name: str) -> bool:
        """Delete the file or folder ``name`` (relative to the run) if it exists; True if it did.

        For free-form files (stage markers, model folders); shards go through ``clear``.
        """
        self._writable()
        return self.backend.delete(self._abs(self._user_path(name)))

    def clear(self, name: str, kind: str | None = None) -> int:
        """Withdraw every committed shard of a table and/or array group (records first, so no
        instant has a record naming missing data); returns how many were withdrawn.

        Every record is checked before anything is deleted: an unsound one is a StoreError
        naming it, and nothing is deleted. A stage redone on new inputs clears its old outputs
        instead of resuming over them.
        """
        self._writable()
        cat = self.catalog
        records = [(k, rec) for k in self._kinds(name, kind) for rec in cat.records(k, name)]
        for k, rec in records:
            self.backend.delete(self._abs(record_path(k, name, rec.shard_id)))
            self.backend.delete(self._abs(rec.path))
        cat.table_cache.pop(name, None)
        return len(records)

    def disk_usage(self) -> int:
        """Bytes of every file under the run root."""
        return sum(i.size or 0 for i in sfs.list_dir(self.fs, self.root, True) if sfs.is_file(i))

    def compact(self) -> int:
        """Write each table's and group's manifest index where its records changed since the
        last one (S3 only: there it spares a reader one request per record); returns how many
        were written. The driver holding the run's lock does it when a stage ends and when it
        lets go of the lock."""
        if self.read_only:
            return 0
        return self.catalog.compact()

    def _compact_quietly(self) -> None:
        """``compact`` when a driver lets go of its lock: the index only saves requests, so a
        failure to write it is a warning, not an error."""
        try:
            self.compact()
        except (OSError, StoreError) as e:
            warnings.warn(f"{self.uri}: manifest index not written ({e})", stacklevel=2)

    # ---------------------------------------------------------------- internals

    def _kinds(self, name: str, kind: str | None) -> list[str]:
        """``[kind]``, or every kind ``name`` is (a table, an array group, or both)."""
        if kind:
            return [kind]
        kinds = [k for k, names in self.catalog.kinds() if name in names]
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


def _store_config(run_config: dict[str, Any]) -> StoreConfig:
    """The run's store settings, checked like any config section (defaults if absent)."""
    try:
        return config.section("store", run_config.get("store", {}))
    except config.ConfigError as e:
        raise StoreError(f"config section 'store' is invalid: {e}") from None
