"""The dataset store: declared schemas, atomic Parquet/Zarr shards, manifest, resume, reading.

``Run.create(uri, config, seed)`` / ``Run.open(uri)`` are the other stages' only way to write and
read data; ``data_schema/`` declares every table and array group.
"""

from qgmg.store.errors import StoreError
from qgmg.store.integrity import Problem, VerifyReport
from qgmg.store.manifest import ShardRecord
from qgmg.store.run import Run
from qgmg.store.schema import SCHEMA_VERSION, SchemaError, load_schema

__all__ = [
    "SCHEMA_VERSION",
    "Problem",
    "Run",
    "SchemaError",
    "ShardRecord",
    "StoreError",
    "VerifyReport",
    "load_schema",
]
