"""Printing and exporting query results: aligned text tables, CSV and Parquet files."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from qgmg.errors import UsageError

_MAX_CELL = 60


def format_table(table: pa.Table, limit: int | None = None) -> str:
    """``table`` as aligned text: a header, a rule, one line per row (the first ``limit``)."""
    shown = table if limit is None else table.slice(0, limit)
    names = table.column_names
    cells = [[_cell(v) for v in shown.column(n).to_pylist()] for n in names]
    numeric = [_is_numeric(table.schema.field(n).type) for n in names]
    widths = [max([len(n)] + [len(c) for c in col]) for n, col in zip(names, cells, strict=True)]

    def line(values: list[str]) -> str:
        parts = [
            v.rjust(w) if num else v.ljust(w)
            for v, w, num in zip(values, widths, numeric, strict=True)
        ]
        return "  ".join(parts).rstrip()

    out = [line(names), line(["-" * w for w in widths])]
    out += [line([col[i] for col in cells]) for i in range(shown.num_rows)]
    footer = f"({table.num_rows} row{'s' if table.num_rows != 1 else ''}"
    if shown.num_rows < table.num_rows:
        footer += f", first {shown.num_rows} shown"
    out.append(footer + ")")
    return "\n".join(out)


def write_output(table: pa.Table, path: str | Path) -> None:
    """Write ``table`` to a ``.csv`` (nested values as JSON text) or ``.parquet`` file."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".parquet":
        pq.write_table(table, path)
    elif suffix == ".csv":
        pacsv.write_csv(_flatten_nested(table), path)
    else:
        raise UsageError(f"--out {path}: expected a .csv or .parquet file name")


def _flatten_nested(table: pa.Table) -> pa.Table:
    """CSV cannot hold lists or structs: turn those columns into JSON strings."""
    cols = []
    for name in table.column_names:
        col = table.column(name)
        if pa.types.is_nested(col.type):
            text = [None if v is None else json.dumps(v) for v in col.to_pylist()]
            col = pa.chunked_array([pa.array(text, pa.string())])
        cols.append(col)
    return pa.table(cols, names=table.column_names)


def _is_numeric(t: pa.DataType) -> bool:
    return pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_decimal(t)


def _cell(v: Any) -> str:
    text = _value(v)
    return text if len(text) <= _MAX_CELL else text[: _MAX_CELL - 3] + "..."


def _value(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.6g}"
    if isinstance(v, list):
        return "[" + ",".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ",".join(f"{k}:{_value(x)}" for k, x in v.items()) + "}"
    return str(v)
