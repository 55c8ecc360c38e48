"""Datasets people can use: map-style torch datasets over a run, and its exact statistics.

``InteractionDataset`` (dynamics samples), ``LabelDataset`` (s1, sG, ω*, class, costs) and
``QueryDataset`` (planning queries) read shards lazily (local or ``s3://``) and work under a
``DataLoader`` with workers; ``qgmg.data.stats`` computes and writes ``stats.json``.
"""

from qgmg.data.cache import DatasetError
from qgmg.data.datasets import (
    InteractionDataset,
    InteractionGraphs,
    LabelDataset,
    QueryDataset,
    ShardSampler,
    table_files,
)

__all__ = [
    "DatasetError",
    "InteractionDataset",
    "InteractionGraphs",
    "LabelDataset",
    "QueryDataset",
    "ShardSampler",
    "table_files",
]
