"""Where a run's files live: a file system (local disk, a shared mount, fsspec) or S3.

The rest of the store reads and writes through one interface, ``Backend``: a put, an atomic put,
the put of a manifest record (the commit point), a delete, a read of a small file with its stamp,
a listing with stamps, and the placing of a shard's data so that it appears whole. A file system
makes a write atomic by a rename and its records win last-writer-wins; S3 has no rename, so
there a single put is atomic and a record is put under a condition (``qgmg.store.objects``).
Every backend reads data through the run's pyarrow file system (S3's too).
"""

from __future__ import annotations

import os
import tempfile
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pyarrow as pa

from qgmg.faults import crash_point
from qgmg.store import fs as sfs
from qgmg.store.objects import ObjectStore

Data = bytes | pa.Buffer


class Backend(ABC):
    """A run's file system, for what every backend does alike (reads, listings, local copies)."""

    # The object store behind an S3 run (conditional puts, ETags); None on a file system.
    objects: ObjectStore | None = None
    # Whether a compacted index of each records folder pays (one read instead of one per record).
    indexed = False

    def __init__(self, fs: Any):
        self.fs = fs

    @property
    def is_local(self) -> bool:
        """Whether the files are on this machine's disk (plain paths, atomic renames)."""
        return sfs.is_local(self.fs)

    def read(self, path: str) -> bytes:
        """The bytes of a file; FileNotFoundError naming it if absent."""
        return sfs.read_file(self.fs, path)

    # ---------------------------------------------------------------- what each backend does

    @abstractmethod
    def put(self, path: str, data: Data) -> None:
        """Write one file of the run (not atomic on its own)."""

    @abstractmethod
    def put_atomic(self, path: str, data: Data) -> None:
        """Write one file so readers see the old content or the new, never a part."""

    @abstractmethod
    def put_record(self, path: str, data: bytes, etag: str | None) -> tuple[bool, str | None]:
        """Put a manifest record in place of the one read with stamp ``etag`` (None: there was
        none): (whether it is in place, its new stamp where the backend tells one)."""

    @abstractmethod
    def create_exclusive(self, path: str, data: bytes) -> bool:
        """Create ``path`` unless it exists; True if this call created it."""

    @abstractmethod
    def delete(self, path: str) -> bool:
        """Delete a file or folder of the run if it is there; True if this call deleted it."""

    @abstractmethod
    def withdraw(self, path: str, etag: str | None) -> None:
        """Delete a record, where the backend can tell only if it is still what was read."""

    @abstractmethod
    def read_raw(self, path: str) -> tuple[bytes, str | None] | None:
        """A small file's bytes and (on S3) the ETag they had, or None if it is absent."""

    @abstractmethod
    def list_stamped(self, folder: str) -> list[tuple[str, Any]]:
        """(path, stamp) of each file in ``folder``: its ETag on S3, else (mtime, size)."""

    @abstractmethod
    def stamp(self, path: str) -> str | None:
        """A stamp of a file that changes whenever it is rewritten, or None if it is absent."""

    @abstractmethod
    def place(self, final: str, write: Callable[[str], None]) -> None:
        """Write a shard's data (``write(path)``) so that ``final`` appears only when whole."""

    # ---------------------------------------------------------------- local copies

    @contextmanager
    def local_file(self, path: str) -> Iterator[Path]:
        """A path on this machine holding the file ``path`` for the block (the file itself on
        a local disk, else a temporary copy); FileNotFoundError if there is none."""
        if self.is_local:
            if not sfs.is_file(sfs.file_info(self.fs, [path])[0]):
                raise FileNotFoundError(f"{path}: no such file")
            yield Path(path)
            return
        with tempfile.TemporaryDirectory(prefix="qgmg-file-") as tmp:
            local = Path(tmp) / path.rsplit("/", 1)[-1]
            local.write_bytes(sfs.read_file(self.fs, path))
            yield local

    @contextmanager
    def local_dir(self, base: str, write_back: Callable[[str, bytes], None]) -> Iterator[Path]:
        """A folder on this machine standing for the folder ``base``; off a local disk a
        temporary copy whose new or changed files go to ``write_back(sub, data)`` at the end
        (see ``Run.local_dir``)."""
        if self.is_local:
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
                        write_back(sub, data)


class FileBackend(Backend):
    """A pyarrow file system: this machine's disk, a shared mount, or an fsspec one."""

    def put(self, path: str, data: Data) -> None:
        sfs.write_file(self.fs, path, data)

    def put_atomic(self, path: str, data: Data) -> None:
        sfs.write_atomic(self.fs, path, data)

    def put_record(self, path: str, data: bytes, etag: str | None) -> tuple[bool, str | None]:
        # A rename has no condition: of two writers of a shard the last record wins, whole.
        sfs.write_atomic(self.fs, path, data)
        return True, None

    def create_exclusive(self, path: str, data: bytes) -> bool:
        return sfs.create_exclusive(self.fs, path, data)

    def delete(self, path: str) -> bool:
        return sfs.delete(self.fs, path)

    def withdraw(self, path: str, etag: str | None) -> None:
        self.delete(path)

    def read_raw(self, path: str) -> tuple[bytes, str | None] | None:
        try:
            return sfs.read_file(self.fs, path), None
        except FileNotFoundError:
            return None

    def list_stamped(self, folder: str) -> list[tuple[str, Any]]:
        return [
            (i.path, (i.mtime_ns, i.size)) for i in sfs.list_dir(self.fs, folder) if sfs.is_file(i)
        ]

    def stamp(self, path: str) -> str | None:
        info = sfs.file_info(self.fs, [path])[0]
        return f"{info.mtime_ns}:{info.size}" if sfs.is_file(info) else None

    def place(self, final: str, write: Callable[[str], None]) -> None:
        if self.is_local:  # invisible to anyone listing the folder until whole
            tmp = sfs.temp_name(final)
            write(tmp)
            crash_point("before_rename")  # tests: a writer killed here
            self.fs.move(tmp, final)
        else:  # object stores cannot rename a folder; the key is this write's own anyway
            write(final)


class S3Backend(Backend):
    """S3 (or an S3-compatible store): single puts, conditional records, listings with ETags."""

    indexed = True

    def __init__(self, fs: Any, objects: ObjectStore):
        super().__init__(fs)
        self.objects = objects

    def put(self, path: str, data: Data) -> None:
        self.objects.put(path, data)

    def put_atomic(self, path: str, data: Data) -> None:
        self.objects.put(path, data)  # a single put is all or nothing

    def put_record(self, path: str, data: bytes, etag: str | None) -> tuple[bool, str | None]:
        # Created only if the shard has none (If-None-Match), or put over the very record this
        # writer read (If-Match its ETag): of two writers exactly one wins.
        if etag is None:
            new = self.objects.create(path, data)
        else:
            new = self.objects.replace(path, data, etag)
        return new is not None, new

    def create_exclusive(self, path: str, data: bytes) -> bool:
        return sfs.create_exclusive(self.fs, path, data, self.objects)

    def delete(self, path: str) -> bool:
        return self.objects.delete_all(path)

    def withdraw(self, path: str, etag: str | None) -> None:
        self.objects.delete(path, etag)

    def read_raw(self, path: str) -> tuple[bytes, str | None] | None:
        return self.objects.get(path)

    def list_stamped(self, folder: str) -> list[tuple[str, Any]]:
        return [(path, etag) for path, etag, _size in self.objects.list(folder)]

    def stamp(self, path: str) -> str | None:
        return self.objects.head(path)

    def place(self, final: str, write: Callable[[str], None]) -> None:
        write(final)  # no folder renames on S3; the key is this write's own anyway


def backend_for(uri: str, fs: Any) -> Backend:
    """The backend of a run at ``uri`` on the file system ``fs``."""
    objects = ObjectStore.for_uri(uri, fs)
    return FileBackend(fs) if objects is None else S3Backend(fs, objects)
