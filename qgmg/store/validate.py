"""Conform rows and arrays to their declared schema, or say exactly what is wrong.

Writers hand over lists of dicts, pyarrow tables or numpy arrays; what reaches storage always has
the declared types. Conversions that keep every value are allowed (int64 -> int8 when the values
fit, int -> float, float64 -> float32 arrays); anything else (float -> int, str -> number, a
missing or unknown column, an omega of the wrong length) raises a SchemaError naming the column.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from qgmg.store.schema import Check, ColumnSpec, GroupSpec, SchemaError, TableSpec


def conform_rows(
    spec: TableSpec, rows: list[dict[str, Any]] | pa.Table, dims: dict[str, int]
) -> pa.Table:
    """The rows as a table with exactly the declared schema, after every value check."""
    schema = spec.arrow_schema()
    if isinstance(rows, pa.RecordBatch):
        rows = pa.Table.from_batches([rows])
    if isinstance(rows, pa.Table):
        names = list(rows.column_names)
        _check_names(spec, names)
        columns = [rows.column(c.name).combine_chunks() for c in spec.columns]
        columns = [
            _conform_array(spec, c, arr) for c, arr in zip(spec.columns, columns, strict=True)
        ]
    elif isinstance(rows, list):
        for i, row in enumerate(rows):
            if not isinstance(row, dict):
                what = type(row).__name__
                raise SchemaError(f"table {spec.name!r}: row {i} is a {what}, not a dict")
            _check_names(spec, list(row), row_index=i)
        columns = []
        for c in spec.columns:
            values = [row[c.name] for row in rows]
            try:
                inferred = pa.array(values, from_pandas=False)
            except (pa.ArrowInvalid, pa.ArrowTypeError) as e:
                raise SchemaError(
                    f"table {spec.name!r}, column {c.name!r}: values are not of one type "
                    f"{c.type_text} ({e})"
                ) from None
            columns.append(_conform_array(spec, c, inferred))
    else:
        raise SchemaError(
            f"table {spec.name!r}: rows must be a list of dicts or a pyarrow Table, "
            f"got {type(rows).__name__}"
        )
    table = pa.Table.from_arrays(columns, schema=schema)
    for c, arr in zip(spec.columns, columns, strict=True):
        if not c.nullable and arr.null_count:
            first = arr.is_null().to_pylist().index(True)
            raise SchemaError(
                f"table {spec.name!r}, column {c.name!r}: null at row {first}, "
                "but the column is not nullable"
            )
        for check in c.checks:
            _run_check(spec.name, c.name, arr, check, dims)
    return table


def conform_arrays(
    spec: GroupSpec, arrays: dict[str, Any], dims: dict[str, int]
) -> tuple[dict[str, np.ndarray], int]:
    """The arrays with the declared dtypes and consistent shapes, and N (samples in the shard)."""
    if not isinstance(arrays, dict):
        raise SchemaError(f"array group {spec.name!r}: expected a dict of arrays")
    declared = {a.name for a in spec.arrays}
    unknown = sorted(set(arrays) - declared)
    if unknown:
        raise SchemaError(
            f"array group {spec.name!r}: unknown arrays {unknown}; declared: {sorted(declared)}"
        )
    sizes: dict[str, int] = dict(dims)
    out: dict[str, np.ndarray] = {}
    for a in spec.arrays:
        if a.name not in arrays:
            if a.optional:
                continue
            raise SchemaError(f"array group {spec.name!r}: missing array {a.name!r}")
        where = f"array group {spec.name!r}, array {a.name!r}"
        arr = _conform_dtype(where, np.asarray(arrays[a.name]), np.dtype(a.dtype))
        if arr.ndim != len(a.shape):
            raise SchemaError(
                f"{where}: shape {arr.shape} has {arr.ndim} dims, expected {len(a.shape)} "
                f"({_shape_text(a.shape)})"
            )
        for axis, (dim, size) in enumerate(zip(a.shape, arr.shape, strict=True)):
            _bind_dim(where, axis, dim, size, sizes, a.shape)
        if a.allowed is not None and arr.size and not np.isin(arr, a.allowed).all():
            bad = arr[~np.isin(arr, a.allowed)].flat[0].item()
            raise SchemaError(f"{where}: value {bad!r} not in {list(a.allowed)}")
        out[a.name] = np.ascontiguousarray(arr)
    return out, sizes.get("N", 0)


# --------------------------------------------------------------------------------------------
# internals
# --------------------------------------------------------------------------------------------


def _check_names(spec: TableSpec, names: list[str], row_index: int | None = None) -> None:
    where = f"table {spec.name!r}" + (f", row {row_index}" if row_index is not None else "")
    declared = spec.column_names
    missing = [n for n in declared if n not in names]
    if missing:
        raise SchemaError(f"{where}: missing columns {missing}")
    unknown = [n for n in names if n not in declared]
    if unknown:
        raise SchemaError(f"{where}: unknown columns {unknown}; declared: {list(declared)}")


def _conform_array(spec: TableSpec, col: ColumnSpec, arr: pa.Array) -> pa.Array:
    reason = _mismatch(arr.type, col.arrow_type, col.name)
    if reason:
        raise SchemaError(f"table {spec.name!r}: {reason}")
    if arr.type.equals(col.arrow_type):
        return arr
    try:
        return arr.cast(col.arrow_type, safe=True)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as e:
        raise SchemaError(
            f"table {spec.name!r}, column {col.name!r}: cannot store as {col.type_text} ({e})"
        ) from None


def _mismatch(actual: pa.DataType, expected: pa.DataType, where: str) -> str | None:
    """Why values of ``actual`` cannot be stored as ``expected`` without changing them, or None."""
    if pa.types.is_null(actual):
        return None
    if pa.types.is_list(expected):
        if not (pa.types.is_list(actual) or pa.types.is_large_list(actual)):
            return f"column {where!r}: expected a list, got {actual}"
        return _mismatch(actual.value_type, expected.value_type, where + "[]")
    if pa.types.is_struct(expected):
        if not pa.types.is_struct(actual):
            return f"column {where!r}: expected a struct, got {actual}"
        want = [f.name for f in expected]
        have = [f.name for f in actual]
        if sorted(want) != sorted(have):
            return f"column {where!r}: struct fields {have}, expected {want}"
        for f in expected:
            reason = _mismatch(actual.field(f.name).type, f.type, f"{where}.{f.name}")
            if reason:
                return reason
        return None
    ok = (
        (pa.types.is_boolean(expected) and pa.types.is_boolean(actual))
        or (pa.types.is_integer(expected) and pa.types.is_integer(actual))
        or (
            pa.types.is_floating(expected)
            and (pa.types.is_floating(actual) or pa.types.is_integer(actual))
        )
        or (
            pa.types.is_string(expected)
            and (pa.types.is_string(actual) or pa.types.is_large_string(actual))
        )
    )
    return None if ok else f"column {where!r}: expected {expected}, got {actual}"


def _at_path(arr: pa.Array, path: tuple[str, ...]) -> pa.Array:
    for step in path:
        arr = arr.flatten() if step == "[]" else pc.struct_field(arr, [step])
    return arr


def _run_check(table: str, column: str, arr: pa.Array, check: Check, dims: dict[str, int]) -> None:
    where = f"table {table!r}, column {column!r}" + (
        f" ({column}{''.join('.' + s if s != '[]' else s for s in check.path)})"
        if check.path
        else ""
    )
    target = _at_path(arr, check.path)
    if check.length is not None:
        k = dims[check.length]
        lengths = pc.list_value_length(target)
        bad = pc.and_kleene(pc.is_valid(lengths), pc.not_equal(lengths, k))
        if pc.any(bad).as_py():
            i = bad.to_pylist().index(True)
            row = f"row {i}" if not check.path else f"entry {i}"
            raise SchemaError(
                f"{where}: {row} has {lengths[i].as_py()} values, expected {check.length}={k}"
            )
    values = target.flatten() if pa.types.is_list(target.type) else target
    values = values.drop_null()
    if check.allowed is not None and len(values):
        ok = pc.is_in(values, value_set=pa.array(check.allowed).cast(values.type))
        if not pc.all(ok).as_py():
            bad = values.filter(pc.invert(ok))[0].as_py()
            raise SchemaError(f"{where}: value {bad!r} not in {list(check.allowed)}")
    if check.below is not None and len(values):
        k = dims[check.below]
        ok = pc.and_(pc.greater_equal(values, 0), pc.less(values, k))
        if not pc.all(ok).as_py():
            bad = values.filter(pc.invert(ok))[0].as_py()
            raise SchemaError(f"{where}: value {bad!r} not in [0, {check.below}={k})")


def _conform_dtype(where: str, arr: np.ndarray, want: np.dtype) -> np.ndarray:
    if arr.dtype == want:
        return arr
    kind = arr.dtype.kind
    if want.kind == "f" and kind in "fiu":
        return arr.astype(want)
    if want.kind in "iu" and kind in "iub":
        info = np.iinfo(want)
        if arr.size and (arr.min() < info.min or arr.max() > info.max):
            raise SchemaError(
                f"{where}: values in [{arr.min()}, {arr.max()}] do not fit dtype {want}"
            )
        return arr.astype(want)
    if want.kind == "b" and kind == "b":
        return arr
    raise SchemaError(f"{where}: dtype {arr.dtype}, expected {want}")


def _bind_dim(
    where: str, axis: int, dim: int | str, size: int, sizes: dict[str, int], shape: tuple
) -> None:
    if isinstance(dim, int):
        if size != dim:
            raise SchemaError(f"{where}: axis {axis} has size {size}, expected {dim}")
        return
    name, _, plus = dim.partition("+")
    offset = int(plus) if plus else 0
    if name not in sizes:  # a free dim (N, P, T): the first array that has it sets its size
        if size < offset:
            raise SchemaError(f"{where}: axis {axis} has size {size}, expected {dim} >= {offset}")
        sizes[name] = size - offset
    elif sizes[name] + offset != size:
        raise SchemaError(
            f"{where}: axis {axis} has size {size}, expected {dim} = {sizes[name] + offset} "
            f"(shape {_shape_text(shape)}, {name}={sizes[name]})"
        )


def _shape_text(shape: tuple) -> str:
    return "(" + ", ".join(str(d) for d in shape) + ")"
