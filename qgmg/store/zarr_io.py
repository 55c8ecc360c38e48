"""Zarr v3 stores as a set of files: encoded in memory, written and read by the run's file system.

Going through bytes keeps one code path for local disks and object storage, and lets the writer
checksum every file before it is renamed into place.
"""

from __future__ import annotations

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


def decode(files: dict[str, bytes]) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The group attributes and every array of a Zarr v3 group given as its files."""
    proto = default_buffer_prototype()
    store = MemoryStore({k: proto.buffer.from_bytes(v) for k, v in files.items()}, read_only=True)
    group = zarr.open_group(store=store, mode="r", zarr_format=3)
    arrays = {name: np.asarray(group[name][...]) for name in sorted(group.array_keys())}
    return dict(group.attrs), arrays
