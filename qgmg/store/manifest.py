"""Manifest records: the commit point of a shard.

A shard is visible only once its record (one small JSON file) sits under ``manifest/`` and the
data it names is present. Records are written atomically after the data's rename, so the manifest
never names data that is not there.
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass
from typing import Any

from qgmg.store.schema import SCHEMA_VERSION

KINDS = ("table", "arrays")
_KIND_DIR = {"table": "tables", "arrays": "arrays"}
_SHARD_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.=-]{0,199}$")


@dataclass(frozen=True)
class ShardRecord:
    """What the manifest says about one committed shard."""

    kind: str  # "table" (one Parquet file) or "arrays" (one Zarr store)
    name: str  # table or array group
    shard_id: str
    rows: int  # table rows, or samples (N) of an array shard
    path: str  # data path relative to the run root
    checksum: str  # "sha256:<hex>" of the file, or of the store's sorted (file, sha256) list
    bytes: int  # bytes on disk
    time: str  # UTC ISO-8601 commit time
    files: dict[str, str] | None = None  # arrays: sha256 of each file inside the store
    schema_version: int = SCHEMA_VERSION

    def to_json(self) -> bytes:
        return (json.dumps(asdict(self), indent=1, sort_keys=True) + "\n").encode()

    @staticmethod
    def from_json(data: bytes, where: str) -> ShardRecord:
        """Parse a record; ValueError naming ``where`` if it is not one of ours."""
        try:
            obj: dict[str, Any] = json.loads(data)
            rec = ShardRecord(**obj)
        except (json.JSONDecodeError, TypeError, UnicodeDecodeError) as e:
            raise ValueError(f"manifest record {where} is corrupt ({e})") from None
        if rec.schema_version != SCHEMA_VERSION:
            raise ValueError(
                f"manifest record {where}: schema_version {rec.schema_version!r}, "
                f"this qgmg reads {SCHEMA_VERSION}"
            )
        if rec.kind not in KINDS:
            raise ValueError(f"manifest record {where}: unknown kind {rec.kind!r}")
        return rec


def check_shard_id(shard_id: str) -> str:
    """Return ``shard_id`` if it is a safe file name, else ValueError saying what is allowed."""
    if not isinstance(shard_id, str) or not _SHARD_ID.match(shard_id):
        raise ValueError(
            f"bad shard id {shard_id!r}: expected 1-200 characters of letters, digits, '_', "
            "'-', '.', '=', starting with a letter or digit"
        )
    return shard_id


def record_dir(kind: str, name: str) -> str:
    """Directory (relative to the run root) holding the records of one table or group."""
    return f"manifest/{_KIND_DIR[kind]}/{name}"


def record_path(kind: str, name: str, shard_id: str) -> str:
    """Relative path of one shard's record."""
    return f"{record_dir(kind, name)}/{shard_id}.json"


def data_path(kind: str, name: str, shard_id: str) -> str:
    """The deterministic data path of a shard, relative to the run root."""
    return f"{name}/{shard_id}.parquet" if kind == "table" else f"{name}/{shard_id}.zarr"


def store_checksum(files: dict[str, str]) -> str:
    """One checksum for a directory store from the sha256 of each file in it."""
    from qgmg.store.fs import sha256_hex

    listing = "".join(f"{rel}\t{files[rel]}\n" for rel in sorted(files))
    return "sha256:" + sha256_hex(listing.encode())
