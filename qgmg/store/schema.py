"""The dataset schema: ``data_schema/v<SCHEMA_VERSION>/*.json`` loaded into typed specs.

Nothing in qgmg infers a schema: every Parquet table and Zarr array group is declared in those
files (a person can read them; ``data_schema/README.md`` explains every column in words), and this
module turns them into pyarrow schemas and array specs. Types are written as small strings
(``int8``, ``list<float64>``, ``list<struct<omega: omega, cost: float64>>``) where an alias such as
``omega`` stands for a declared type plus its value checks (length K, values in {0, 1}).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa

from qgmg.store.errors import StoreError

SCHEMA_VERSION = 4  # what this qgmg writes
# Versions this qgmg reads: a run of an older one (v1, v2, v3) opens read-only (see
# data_schema/README.md, "Versions", for what changed and how a reader fills in the difference).
READABLE_VERSIONS = (1, 2, 3, 4)

# Metadata keys written into every Parquet file and Zarr group.
META_VERSION = "qgmg.schema_version"
META_NAME = "qgmg.name"
META_SHARD = "qgmg.shard_id"

_PRIMITIVES: dict[str, pa.DataType] = {
    "bool": pa.bool_(),
    "int8": pa.int8(),
    "int16": pa.int16(),
    "int32": pa.int32(),
    "int64": pa.int64(),
    "uint8": pa.uint8(),
    "float32": pa.float32(),
    "float64": pa.float64(),
    "string": pa.string(),
}
_NUMPY_DTYPES = ("bool", "int8", "int16", "int32", "int64", "uint8", "float32", "float64")
_NAME = re.compile(r"^[a-z][a-z0-9_]*$")


class SchemaError(StoreError):
    """A schema file is malformed, or data does not match its declared schema."""


@dataclass(frozen=True)
class Check:
    """A value check on the leaves reached by ``path`` from a column.

    ``path`` steps are ``"[]"`` (into list elements) or a struct field name; the check applies to
    the list at the end of the path (``length``) or to its elements (``allowed``, ``below``).
    """

    path: tuple[str, ...]
    length: str | None = None  # a dim name: every list has exactly that many elements
    allowed: tuple[Any, ...] | None = None  # every element is one of these
    below: str | None = None  # a dim name: every element is in [0, dim)


@dataclass(frozen=True)
class ColumnSpec:
    """One declared Parquet column."""

    name: str
    type_text: str
    arrow_type: pa.DataType
    nullable: bool
    unit: str | None
    description: str
    checks: tuple[Check, ...]
    measured: bool = False  # a wall-clock measurement: left out of the shard's content digest


@dataclass(frozen=True)
class TableSpec:
    """One declared Parquet table."""

    name: str
    description: str
    key: tuple[str, ...]
    columns: tuple[ColumnSpec, ...]
    version: int = SCHEMA_VERSION  # the schema version it belongs to

    @property
    def column_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.columns)

    def column(self, name: str) -> ColumnSpec:
        """The column called ``name``; SchemaError naming the table's columns if unknown."""
        for c in self.columns:
            if c.name == name:
                return c
        raise SchemaError(
            f"table {self.name!r} has no column {name!r}; columns are: "
            + ", ".join(self.column_names)
        )

    def arrow_schema(self) -> pa.Schema:
        """The pyarrow schema every file of this table is written and read with."""
        fields = [
            pa.field(
                c.name,
                c.arrow_type,
                nullable=c.nullable,
                metadata={"unit": c.unit} if c.unit else None,
            )
            for c in self.columns
        ]
        return pa.schema(fields, metadata={META_VERSION: str(self.version), META_NAME: self.name})


@dataclass(frozen=True)
class ArraySpec:
    """One declared Zarr array of a group; ``shape`` holds ints, dim names or ``"T+1"``."""

    name: str
    dtype: str
    shape: tuple[int | str, ...]
    unit: str | None
    description: str
    optional: bool
    allowed: tuple[int, ...] | None


@dataclass(frozen=True)
class GroupSpec:
    """One declared Zarr array group (one small store per shard)."""

    name: str
    description: str
    arrays: tuple[ArraySpec, ...]

    def array(self, name: str) -> ArraySpec:
        """The array called ``name``; SchemaError naming the group's arrays if unknown."""
        for a in self.arrays:
            if a.name == name:
                return a
        names = ", ".join(a.name for a in self.arrays)
        raise SchemaError(f"array group {self.name!r} has no array {name!r}; arrays are: {names}")


@dataclass(frozen=True)
class DimSpec:
    """A named dimension whose size comes from the run's config (e.g. K = tree.n_segments)."""

    name: str
    config_key: str
    description: str


@dataclass(frozen=True)
class Schema:
    """The whole dataset schema of one version."""

    version: int
    directory: Path
    digest: str  # sha256 over the schema files, recorded in run.json
    dims: tuple[DimSpec, ...]
    tables: dict[str, TableSpec]
    groups: dict[str, GroupSpec]

    def table(self, name: str) -> TableSpec:
        """The table spec called ``name``; SchemaError listing the tables if unknown."""
        if name not in self.tables:
            raise SchemaError(f"unknown table {name!r}; tables are: {', '.join(self.tables)}")
        return self.tables[name]

    def group(self, name: str) -> GroupSpec:
        """The array group spec called ``name``; SchemaError listing the groups if unknown."""
        if name not in self.groups:
            raise SchemaError(f"unknown array group {name!r}; groups are: {', '.join(self.groups)}")
        return self.groups[name]

    def resolve_dims(self, config: dict[str, Any]) -> dict[str, int]:
        """The sizes of the config-bound dims (K, H, ...) for a run with this resolved config."""
        out: dict[str, int] = {}
        for d in self.dims:
            node: Any = config
            for part in d.config_key.split("."):
                if not isinstance(node, dict) or part not in node:
                    raise SchemaError(
                        f"config has no {d.config_key!r}, needed for dim {d.name} ({d.description})"
                    )
                node = node[part]
            if not isinstance(node, int) or isinstance(node, bool) or node < 1:
                raise SchemaError(
                    f"config {d.config_key}={node!r}: dim {d.name} needs a positive integer"
                )
            out[d.name] = node
        return out


def schema_dir(version: int = SCHEMA_VERSION) -> Path:
    """Where the schema files of ``version`` live (``$QGMG_SCHEMA_DIR`` overrides the repo copy)."""
    root = os.environ.get("QGMG_SCHEMA_DIR")
    base = Path(root) if root else Path(__file__).resolve().parents[2] / "data_schema"
    return base / f"v{version}"


@functools.lru_cache(maxsize=4)
def load_schema(directory: str | Path | None = None, version: int = SCHEMA_VERSION) -> Schema:
    """Load and check the schema files of ``version`` (from ``directory``, by default the repo's
    ``data_schema/v<version>``)."""
    if version not in READABLE_VERSIONS:
        raise SchemaError(
            f"schema_version {version!r}: this qgmg reads {', '.join(map(str, READABLE_VERSIONS))}"
        )
    d = Path(directory) if directory is not None else schema_dir(version)
    index_path = d / "index.json"
    index = _read_json(index_path)
    if index.get("schema_version") != version:
        raise SchemaError(
            f"{index_path}: schema_version {index.get('schema_version')!r}, expected {version}"
        )
    dims = tuple(
        DimSpec(name, _req(spec, "config", index_path), spec.get("description", ""))
        for name, spec in _req(index, "dims", index_path).items()
    )
    aliases = _req(index, "aliases", index_path)
    digest = hashlib.sha256()
    digest.update(index_path.read_bytes())
    tables: dict[str, TableSpec] = {}
    for name in _req(index, "tables", index_path):
        path = d / "tables" / f"{name}.json"
        digest.update(path.read_bytes())
        tables[name] = _table_spec(_read_json(path), name, path, aliases, version)
    groups: dict[str, GroupSpec] = {}
    for name in _req(index, "arrays", index_path):
        path = d / "arrays" / f"{name}.json"
        digest.update(path.read_bytes())
        groups[name] = _group_spec(_read_json(path), name, path, version)
    return Schema(version, d, "sha256:" + digest.hexdigest(), dims, tables, groups)


def parse_type(text: str, aliases: dict[str, Any] | None = None) -> tuple[pa.DataType, list[Check]]:
    """Parse a type string such as ``list<struct<omega: omega, cost: float64>>``.

    Returns the arrow type and the value checks that aliases inside it bring along.
    """
    tokens = _tokens(text)
    parser = _TypeParser(tokens, text, aliases or {})
    typ, checks = parser.parse(())
    if parser.pos != len(tokens):
        raise SchemaError(f"type {text!r}: unexpected {tokens[parser.pos]!r}")
    return typ, checks


def types_match(actual: pa.DataType, expected: pa.DataType) -> bool:
    """Whether two arrow types are the same up to the names of list item fields."""
    return _normalise(actual).equals(_normalise(expected))


# --------------------------------------------------------------------------------------------
# internals
# --------------------------------------------------------------------------------------------


class _TypeParser:
    def __init__(self, tokens: list[str], text: str, aliases: dict[str, Any]):
        self.tokens, self.text, self.aliases, self.pos = tokens, text, aliases, 0

    def _next(self) -> str:
        if self.pos >= len(self.tokens):
            raise SchemaError(f"type {self.text!r}: ended early")
        tok = self.tokens[self.pos]
        self.pos += 1
        return tok

    def _expect(self, tok: str) -> None:
        got = self._next()
        if got != tok:
            raise SchemaError(f"type {self.text!r}: expected {tok!r}, got {got!r}")

    def parse(self, path: tuple[str, ...]) -> tuple[pa.DataType, list[Check]]:
        name = self._next()
        if name in _PRIMITIVES:
            return _PRIMITIVES[name], []
        if name == "list":
            self._expect("<")
            item, checks = self.parse(path + ("[]",))
            self._expect(">")
            return pa.list_(item), checks
        if name == "struct":
            self._expect("<")
            fields, checks = [], []
            while True:
                fname = self._next()
                if not _NAME.match(fname):
                    raise SchemaError(f"type {self.text!r}: bad struct field name {fname!r}")
                self._expect(":")
                ftype, fchecks = self.parse(path + (fname,))
                fields.append(pa.field(fname, ftype))
                checks += fchecks
                sep = self._next()
                if sep == ">":
                    return pa.struct(fields), checks
                if sep != ",":
                    raise SchemaError(f"type {self.text!r}: expected ',' or '>', got {sep!r}")
        if name in self.aliases:
            alias = self.aliases[name]
            typ, checks = _TypeParser(_tokens(alias["type"]), alias["type"], {}).parse(path)
            allowed = alias.get("allowed")
            if alias.get("length") or allowed is not None or alias.get("below"):
                checks.append(
                    Check(
                        path,
                        length=alias.get("length"),
                        allowed=tuple(allowed) if allowed is not None else None,
                        below=alias.get("below"),
                    )
                )
            return typ, checks
        known = ", ".join(list(_PRIMITIVES) + ["list<...>", "struct<...>"] + list(self.aliases))
        raise SchemaError(f"type {self.text!r}: unknown type {name!r}; known: {known}")


def _tokens(text: str) -> list[str]:
    return re.findall(r"[A-Za-z_][A-Za-z0-9_]*|[<>,:]|\S", text)


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise SchemaError(f"schema file {path} is missing") from None
    except json.JSONDecodeError as e:
        raise SchemaError(f"schema file {path}: not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise SchemaError(f"schema file {path}: expected a JSON object")
    return data


def _req(obj: dict[str, Any], key: str, where: Path) -> Any:
    if key not in obj:
        raise SchemaError(f"schema file {where}: missing key {key!r}")
    return obj[key]


def _check_header(spec: dict[str, Any], name: str, path: Path, version: int) -> None:
    if spec.get("schema_version") != version:
        raise SchemaError(
            f"{path}: schema_version {spec.get('schema_version')!r}, expected {version}"
        )
    if spec.get("name") != name:
        raise SchemaError(f"{path}: name {spec.get('name')!r} does not match the file name")


def _table_spec(
    spec: dict[str, Any], name: str, path: Path, aliases: dict, version: int
) -> TableSpec:
    _check_header(spec, name, path, version)
    cols: list[ColumnSpec] = []
    for c in _req(spec, "columns", path):
        cname = _req(c, "name", path)
        if not _NAME.match(cname) or cname in {x.name for x in cols}:
            raise SchemaError(f"{path}: bad or duplicate column name {cname!r}")
        try:
            typ, checks = parse_type(_req(c, "type", path), aliases)
        except SchemaError as e:
            raise SchemaError(f"{path}: column {cname!r}: {e}") from None
        if c.get("allowed") is not None:
            checks.append(Check((), allowed=tuple(c["allowed"])))
        cols.append(
            ColumnSpec(
                cname,
                c["type"],
                typ,
                bool(_req(c, "nullable", path)),
                c.get("unit"),
                c.get("description", ""),
                tuple(checks),
                bool(c.get("measured", False)),
            )
        )
    key = tuple(spec.get("key", ()))
    for k in key:
        if k not in {x.name for x in cols}:
            raise SchemaError(f"{path}: key column {k!r} is not declared")
    return TableSpec(name, spec.get("description", ""), key, tuple(cols), version)


def _group_spec(spec: dict[str, Any], name: str, path: Path, version: int) -> GroupSpec:
    _check_header(spec, name, path, version)
    arrays: list[ArraySpec] = []
    for a in _req(spec, "arrays", path):
        aname = _req(a, "name", path)
        if not _NAME.match(aname) or aname in {x.name for x in arrays}:
            raise SchemaError(f"{path}: bad or duplicate array name {aname!r}")
        dtype = _req(a, "dtype", path)
        if dtype not in _NUMPY_DTYPES:
            raise SchemaError(f"{path}: array {aname!r}: dtype {dtype!r} not in {_NUMPY_DTYPES}")
        shape = tuple(_req(a, "shape", path))
        # Arrays run along the sample axis N, except ones declared per_shard (one value for the
        # whole shard, e.g. which particles a shard stores).
        if not shape or (shape[0] != "N" and not a.get("per_shard", False)):
            raise SchemaError(
                f"{path}: array {aname!r}: the first dim must be 'N' (samples), "
                "or the array must be declared per_shard"
            )
        for dim in shape:
            if not (isinstance(dim, int) and dim > 0) and not (
                isinstance(dim, str) and re.fullmatch(r"[A-Z][A-Za-z0-9]*(\+[0-9]+)?", dim)
            ):
                raise SchemaError(f"{path}: array {aname!r}: bad dim {dim!r}")
        allowed = a.get("allowed")
        arrays.append(
            ArraySpec(
                aname,
                dtype,
                shape,
                a.get("unit"),
                a.get("description", ""),
                bool(a.get("optional", False)),
                tuple(allowed) if allowed is not None else None,
            )
        )
    return GroupSpec(name, spec.get("description", ""), tuple(arrays))


def _normalise(t: pa.DataType) -> pa.DataType:
    if pa.types.is_list(t):
        return pa.list_(_normalise(t.value_type))
    if pa.types.is_struct(t):
        return pa.struct([pa.field(f.name, _normalise(f.type)) for f in t])
    return t
