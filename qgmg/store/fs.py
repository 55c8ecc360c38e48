"""File systems for runs: a local path by default, any pyarrow or fsspec URI otherwise.

Everything the store writes goes through a ``pyarrow.fs.FileSystem`` so a cluster can put a run
on shared or object storage. Paths inside a run are '/'-separated and relative to its root.
"""

from __future__ import annotations

import hashlib
import json
import os
import posixpath
import uuid
from typing import Any

import pyarrow as pa
import pyarrow.fs as pafs

from qgmg.store.errors import StoreError


def resolve(uri: str) -> tuple[pafs.FileSystem, str]:
    """The file system and root path of a run URI (plain paths are local, made absolute)."""
    if not isinstance(uri, str) or not uri:
        raise StoreError(f"run URI must be a non-empty string, got {uri!r}")
    if "://" not in uri:
        return pafs.LocalFileSystem(), os.path.abspath(uri).replace(os.sep, "/")
    try:
        fs, path = pafs.FileSystem.from_uri(uri)
        return fs, path.rstrip("/")
    except pa.ArrowInvalid as e:
        if "Unrecognized filesystem" not in str(e):
            raise StoreError(f"run URI {uri!r}: {e}") from None
    # pyarrow does not know the scheme: let fsspec (memory://, gcsfs, adlfs, ...) handle it.
    import fsspec

    try:
        fs, path = fsspec.core.url_to_fs(uri)
    except (ImportError, ValueError) as e:
        raise StoreError(f"run URI {uri!r}: no pyarrow or fsspec file system ({e})") from None
    return pafs.PyFileSystem(pafs.FSSpecHandler(fs)), path.rstrip("/")


def join(*parts: str) -> str:
    """Join '/'-separated path parts."""
    return posixpath.join(*parts)


def sha256_hex(data: bytes | pa.Buffer | memoryview) -> str:
    """The sha256 hex digest of a buffer."""
    return hashlib.sha256(data).hexdigest()


def json_bytes(obj: Any) -> bytes:
    """``obj`` as the store writes every JSON file: indented, keys sorted, no NaN."""
    return (json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n").encode()


def write_file(fs: pafs.FileSystem, path: str, data: bytes | pa.Buffer) -> None:
    """Write ``data`` to ``path`` (not atomic on its own; callers rename a temp file)."""
    make_dirs(fs, posixpath.dirname(path))
    with fs.open_output_stream(path) as out:
        out.write(data)


def read_file(fs: pafs.FileSystem, path: str) -> bytes:
    """The bytes of the file at ``path``; FileNotFoundError naming it if absent."""
    try:
        with fs.open_input_stream(path) as f:
            return f.read()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such file") from None
    except OSError as e:
        if "not found" in str(e).lower() or "no such file" in str(e).lower():
            raise FileNotFoundError(f"{path}: no such file") from None
        raise


def temp_name(path: str) -> str:
    """A unique hidden sibling of ``path`` for writing before an atomic rename."""
    head, tail = posixpath.split(path)
    return join(head, f".tmp-{tail}-{os.getpid()}-{uuid.uuid4().hex[:8]}")


def write_atomic(fs: pafs.FileSystem, path: str, data: bytes | pa.Buffer) -> None:
    """Write a single file so readers see either the old content or the new, never a part.

    Locally: written aside, then renamed over the old. An object store's single put already is
    all or nothing (and its rename is a copy), so there it is written in place."""
    if not is_local(fs):
        write_file(fs, path, data)
        return
    tmp = temp_name(path)
    write_file(fs, tmp, data)
    fs.move(tmp, path)


def make_dirs(fs: pafs.FileSystem, path: str) -> None:
    """Create folder ``path`` and its parents, where folders exist (an object store has none:
    there pyarrow would put a marker object per level on every write)."""
    if not is_object_store(fs):
        fs.create_dir(path, recursive=True)


def is_object_store(fs: pafs.FileSystem) -> bool:
    """Whether ``fs`` is an object store (S3, GCS): no folders, no renames, one put per file."""
    kinds = tuple(getattr(pafs, n) for n in ("S3FileSystem", "GcsFileSystem") if hasattr(pafs, n))
    return isinstance(fs, kinds)


def is_local(fs: pafs.FileSystem) -> bool:
    """Whether ``fs`` is this machine's file system (atomic renames, hard links, flock)."""
    return isinstance(fs, pafs.LocalFileSystem)


def create_exclusive(fs: pafs.FileSystem, path: str, data: bytes, objects: Any = None) -> bool:
    """Create ``path`` holding ``data`` unless it exists; True if this call created it.

    Locally the file appears whole or not at all (written aside, then hard-linked into place,
    which fails if the name is taken), and on S3 (``objects``, a ``qgmg.store.objects``
    ObjectStore) the put is conditional (If-None-Match), so of two racing writers exactly one
    wins. Other file systems check and then write, which two writers can both pass.
    """
    if objects is not None:
        return objects.create(path, data) is not None
    if is_local(fs):
        tmp = temp_name(path)
        write_file(fs, tmp, data)
        try:
            os.link(tmp, path)
            return True
        except FileExistsError:
            return False
        finally:
            os.unlink(tmp)
    if is_file(file_info(fs, [path])[0]):
        return False
    write_file(fs, path, data)
    return True


def delete(fs: pafs.FileSystem, path: str) -> bool:
    """Delete the file or folder at ``path`` if there is one; True if this call deleted it.

    Another process deleting the same entry at the same time is not an error (two writers of a
    shard both withdraw the data their records replaced)."""
    for _ in range(3):
        info = file_info(fs, [path])[0]
        try:
            if is_dir(info):
                fs.delete_dir(path)
            elif is_file(info):
                fs.delete_file(path)
            else:
                return False
            return True
        except FileNotFoundError:
            continue  # part of it went under our feet: look again
    return False


def file_info(fs: pafs.FileSystem, paths: list[str]) -> list[pafs.FileInfo]:
    """One batched stat of many paths."""
    return fs.get_file_info(paths) if paths else []


def list_dir(fs: pafs.FileSystem, path: str, recursive: bool = False) -> list[pafs.FileInfo]:
    """The entries under ``path`` (none if it does not exist)."""
    return fs.get_file_info(pafs.FileSelector(path, allow_not_found=True, recursive=recursive))


def is_file(info: pafs.FileInfo) -> bool:
    return info.type == pafs.FileType.File


def is_dir(info: pafs.FileInfo) -> bool:
    return info.type == pafs.FileType.Directory
