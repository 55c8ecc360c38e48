"""Manifest records: the commit point of a shard, and untrusted input when read back.

A shard's data is written under a key of its own (``<name>/<shard_id>.<commit>.parquet`` or a
``.zarr`` folder, ``commit`` fresh for every write), then its record (one small JSON file under
``manifest/``) is put in place in one atomic step: a rename on a disk, a conditional put on S3
(created only if absent, or put over the very record the writer read), so there no rename is
needed and of two writers of one shard exactly one record wins. So a reader sees a shard only
once all of its data is there, a rewrite replaces a shard in one step (its old data is deleted
only after the new record is in place), and two writers of one shard never touch the same data.

A run folder may come from someone else, so every record read back is checked before anything
uses it: it must name exactly the data path its kind, name, shard id and commit imply, and every
file it lists must be a plain relative path inside that shard. Nothing read from a record can make
the store read or delete outside the run.
"""

from __future__ import annotations

import json
import re
import uuid
from dataclasses import asdict, dataclass
from typing import Any

from qgmg.store.errors import StoreError
from qgmg.store.fs import sha256_hex
from qgmg.store.schema import READABLE_VERSIONS, SCHEMA_VERSION

KINDS = ("table", "arrays")
_KIND_DIR = {"table": "tables", "arrays": "arrays"}
_SHARD_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.=-]{0,199}$")
_COMMIT = re.compile(r"^[0-9a-f]{16}$")
_DIGEST = re.compile(r"^sha256:[0-9a-f]{64}$")
_HEX = re.compile(r"^[0-9a-f]{64}$")
_WRITER = re.compile(r"^[A-Za-z0-9_.:@-]{1,200}$")
# One path segment of a file inside a Zarr store (zarr.json, array names, chunk keys "c", "0").
_SEGMENT = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,99}$")


class RecordError(StoreError):
    """A manifest record is corrupt or names something it may not; the message names it."""


@dataclass(frozen=True)
class ShardRecord:
    """What the manifest says about one committed shard."""

    kind: str  # "table" (one Parquet file) or "arrays" (one Zarr store)
    name: str  # table or array group
    shard_id: str
    rows: int  # table rows, or samples (N) of an array shard
    path: str  # data path relative to the run root: always data_path(kind, name, id, commit)
    checksum: str  # "sha256:<hex>" of the file, or of the store's sorted (file, sha256) list
    bytes: int  # bytes on disk
    time: str  # UTC ISO-8601 commit time
    files: dict[str, str] | None = None  # arrays: sha256 of each file inside the store
    schema_version: int = SCHEMA_VERSION
    commit: str | None = None  # this write's key; None in runs written before it existed
    # sha256 of what the shard holds, leaving out measured wall-clock times: a deterministic
    # recomputation of the shard (a healed one) has the same content, whatever its timings.
    content: str | None = None
    # Who wrote it, if the writer said (e.g. the Ray node of the worker): for inspection only.
    writer: str | None = None

    def to_json(self) -> bytes:
        return (json.dumps(asdict(self), indent=1, sort_keys=True) + "\n").encode()

    @property
    def content_digest(self) -> str:
        """``content``, or the file checksum for records written before content existed."""
        return self.content or self.checksum

    def to_obj(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_json(data: bytes, where: str) -> ShardRecord:
        """Parse and check a record; RecordError naming ``where`` if it is not a sound one."""
        try:
            obj: Any = json.loads(data)
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise RecordError(f"manifest record {where} is corrupt ({e})") from None
        return ShardRecord.from_obj(obj, where)

    @staticmethod
    def from_obj(obj: Any, where: str) -> ShardRecord:
        """Check a record given as parsed JSON (e.g. an entry of a manifest index)."""
        if not isinstance(obj, dict):
            raise RecordError(f"manifest record {where} is corrupt (not a JSON object)")
        try:
            rec = ShardRecord(**obj)
        except TypeError as e:
            raise RecordError(f"manifest record {where} is corrupt ({e})") from None
        if rec.schema_version not in READABLE_VERSIONS:
            raise RecordError(
                f"manifest record {where}: schema_version {rec.schema_version!r}, "
                f"this qgmg reads {', '.join(map(str, READABLE_VERSIONS))}"
            )
        rec.check(where)
        return rec

    def check(self, where: str) -> None:
        """RecordError naming ``where`` unless every field is what a writer of ours writes."""

        def bad(what: str) -> RecordError:
            return RecordError(f"manifest record {where}: {what}")

        if self.kind not in KINDS:
            raise bad(f"unknown kind {self.kind!r}; expected one of {KINDS}")
        for field_name in ("name", "shard_id", "path", "checksum", "time"):
            if not isinstance(getattr(self, field_name), str):
                raise bad(f"{field_name} must be a string")
        if not _SHARD_ID.match(self.name) or not _SHARD_ID.match(self.shard_id):
            raise bad(f"bad name or shard id ({self.name!r}, {self.shard_id!r})")
        if self.commit is not None and (
            not isinstance(self.commit, str) or not _COMMIT.match(self.commit)
        ):
            raise bad(f"bad commit {self.commit!r}; expected 16 hex digits")
        expected = data_path(self.kind, self.name, self.shard_id, self.commit)
        if self.path != expected:
            raise bad(f"path {self.path!r} is not this shard's data path {expected!r}")
        for field_name in ("rows", "bytes"):
            value = getattr(self, field_name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise bad(f"{field_name} must be an integer >= 0, got {value!r}")
        if not _DIGEST.match(self.checksum):
            raise bad(f"bad checksum {self.checksum!r}; expected 'sha256:<64 hex>'")
        if self.content is not None and not (
            isinstance(self.content, str) and _DIGEST.match(self.content)
        ):
            raise bad(f"bad content digest {self.content!r}")
        if self.writer is not None and not (
            isinstance(self.writer, str) and _WRITER.match(self.writer)
        ):
            raise bad(f"bad writer {self.writer!r}; expected 1-200 letters, digits or _.:@-")
        if self.kind == "table":
            if self.files is not None:
                raise bad("a table shard lists no files")
            return
        if not isinstance(self.files, dict) or "zarr.json" not in self.files:
            raise bad("an array shard must list its files, zarr.json among them")
        for rel, digest in self.files.items():
            check_file_key(rel, where)
            if not isinstance(digest, str) or not _HEX.match(digest):
                raise bad(f"file {rel!r}: bad sha256 {digest!r}")


def check_file_key(rel: Any, where: str) -> str:
    """``rel`` if it is a plain relative path inside a shard (no '..', no root, no '\\')."""
    parts = rel.split("/") if isinstance(rel, str) else []
    if not parts or not all(_SEGMENT.match(p) for p in parts) or any(p == ".." for p in parts):
        raise RecordError(
            f"manifest record {where}: file key {rel!r} is not a relative path inside the shard"
        )
    return rel


def check_shard_id(shard_id: str) -> str:
    """Return ``shard_id`` if it is a safe file name, else ValueError saying what is allowed."""
    if not isinstance(shard_id, str) or not _SHARD_ID.match(shard_id):
        raise ValueError(
            f"bad shard id {shard_id!r}: expected 1-200 characters of letters, digits, '_', "
            "'-', '.', '=', starting with a letter or digit"
        )
    return shard_id


def new_commit() -> str:
    """A fresh commit key (the data of every write goes under its own)."""
    return uuid.uuid4().hex[:16]


def record_dir(kind: str, name: str) -> str:
    """Directory (relative to the run root) holding the records of one table or group."""
    return f"manifest/{_KIND_DIR[kind]}/{name}"


def record_path(kind: str, name: str, shard_id: str) -> str:
    """Relative path of one shard's record."""
    return f"{record_dir(kind, name)}/{shard_id}.json"


def data_path(kind: str, name: str, shard_id: str, commit: str | None = None) -> str:
    """The data path of one write of a shard, relative to the run root (``commit`` None: the
    fixed path of runs written before per-write keys)."""
    stem = shard_id if commit is None else f"{shard_id}.{commit}"
    return f"{name}/{stem}.parquet" if kind == "table" else f"{name}/{stem}.zarr"


def store_checksum(files: dict[str, str]) -> str:
    """One checksum for a directory store from the sha256 of each file in it."""
    listing = "".join(f"{rel}\t{files[rel]}\n" for rel in sorted(files))
    return "sha256:" + sha256_hex(listing.encode())


def check_writer(writer: Any) -> str | None:
    """``writer`` if it is None or a short name of letters, digits and ``_.:@-``."""
    if writer is not None and not (isinstance(writer, str) and _WRITER.match(writer)):
        raise ValueError(f"bad writer {writer!r}: expected 1-200 letters, digits or _.:@-")
    return writer


# A compacted copy of a records folder, kept in it: each record with the stamp (S3 ETag) its
# object had when it was read. A reader lists the folder once and takes from the index every
# record whose listed stamp is the one the index holds, reading only the others one by one. It is
# a cache and untrusted like any record: each entry is checked as a record read from its file
# would be, and an index that does not parse is ignored.
INDEX_FILE = ".index.json"
INDEX_FORMAT = "qgmg.manifest-index"
INDEX_VERSION = 1


def index_bytes(entries: dict[str, tuple[str, ShardRecord]]) -> bytes:
    """The index of a records folder from {record file name: (stamp, record)}."""
    body = {
        "format": INDEX_FORMAT,
        "version": INDEX_VERSION,
        "records": {base: [stamp, rec.to_obj()] for base, (stamp, rec) in sorted(entries.items())},
    }
    return json.dumps(body, sort_keys=True, separators=(",", ":")).encode()


def parse_index(data: bytes) -> dict[str, tuple[str, Any]]:
    """{record file name: (stamp, record as parsed JSON)} of an index; {} if it is malformed."""
    try:
        obj = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return {}
    if not isinstance(obj, dict) or obj.get("format") != INDEX_FORMAT:
        return {}
    if obj.get("version") != INDEX_VERSION or not isinstance(obj.get("records"), dict):
        return {}
    out = {}
    for base, entry in obj["records"].items():
        if (
            isinstance(base, str)
            and isinstance(entry, list)
            and len(entry) == 2
            and isinstance(entry[0], str)
        ):
            out[base] = (entry[0], entry[1])
    return out
