"""Zarr v3 stores as a set of files: encoded in memory, written and read by the run's file system.

Going through bytes keeps one code path for local disks and object storage, and lets the writer
checksum every file before it is renamed into place.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from typing import Any

import numpy as np
import zarr
from zarr.codecs import ZstdCodec
from zarr.core.buffer import default_buffer_prototype
from zarr.storage import MemoryStore


def chunk_shape(shape: tuple[int, ...], itemsize: int, chunk_bytes: int) -> tuple[int, ...]:
    """Chunks that split only the sample axis, each near ``chunk_bytes`` uncompressed."""
    row_bytes = itemsize * int(np.prod(shape[1:], dtype=np.int64))
    rows = max(1, min(max(shape[0], 1), chunk_bytes // max(row_bytes, 1)))
    return (rows,) + tuple(max(d, 1) for d in shape[1:])


def encode(
    arrays: dict[str, np.ndarray],
    attrs: dict[str, Any],
    units: dict[str, str | None],
    level: int,
    chunk_bytes: int,
) -> dict[str, bytes]:
    """The files of a Zarr v3 group holding ``arrays`` (zstd-compressed), keyed by relative path."""
    files: dict[str, Any] = {}  # the store keeps its keys in this dict
    store = MemoryStore(files)
    group = zarr.open_group(store=store, mode="w", zarr_format=3, attributes=attrs)
    for name, arr in arrays.items():
        z = group.create_array(
            name,
            shape=arr.shape,
            dtype=arr.dtype,
            chunks=chunk_shape(arr.shape, arr.dtype.itemsize, chunk_bytes),
            compressors=ZstdCodec(level=level),
            attributes={"unit": units.get(name)} if units.get(name) else None,
        )
        if arr.size:
            z[...] = arr
    return {key: buf.to_bytes() for key, buf in files.items()}


def decode(
    files: dict[str, bytes], row: int | None = None
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The group attributes and every array of a Zarr v3 group given as its files, or with
    ``row`` sample ``row`` of each array (then only that sample's chunks need be given)."""
    proto = default_buffer_prototype()
    store = MemoryStore({k: proto.buffer.from_bytes(v) for k, v in files.items()}, read_only=True)
    group = zarr.open_group(store=store, mode="r", zarr_format=3)
    names = sorted(group.array_keys())
    if row is None:
        arrays = {name: np.asarray(group[name][...]) for name in names}
    else:  # a slice, not an index: the same numpy type as indexing the whole array
        arrays = {name: np.asarray(group[name][row : row + 1])[0] for name in names}
    return dict(group.attrs), arrays


def is_metadata(key: str) -> bool:
    """Whether a file of a Zarr v3 group is metadata (the group's or an array's zarr.json)."""
    return key == "zarr.json" or key.endswith("/zarr.json")


def samples(meta: dict[str, bytes], name: str) -> int:
    """The length of array ``name``'s sample axis, from the group's metadata files."""
    return int(json.loads(meta[f"{name}/zarr.json"])["shape"][0])


def row_keys(meta: dict[str, bytes], keys: Iterable[str], row: int) -> list[str]:
    """Of a group's file ``keys``, the chunk files that hold sample ``row`` of some array: one
    chunk per array where chunks split only the sample axis (``encode``). An array whose chunk
    keys are not the default ``c/i/j`` keeps all of its chunks."""
    keys = list(keys)
    out = []
    for key, raw in meta.items():
        if key == "zarr.json":
            continue
        name = key.removesuffix("/zarr.json")
        info = json.loads(raw)
        rows = int(info["chunk_grid"]["configuration"]["chunk_shape"][0])
        encoding = info.get("chunk_key_encoding") or {}
        sep = (encoding.get("configuration") or {}).get("separator", "/")
        if encoding.get("name") == "default" and sep == "/":
            prefix = f"{name}/c/{row // rows}"
            out += [k for k in keys if k == prefix or k.startswith(prefix + "/")]
        else:
            out += [k for k in keys if k.startswith(name + "/") and not is_metadata(k)]
    return out
