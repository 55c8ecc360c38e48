"""Dynamics-model checkpoints: weights, config JSON, normalisation stats, data-schema version.

A checkpoint is a plain dict of tensors, numbers and strings written by ``torch.save`` and read with
``torch.load(..., weights_only=True)``: loading never unpickles code. The normalisation stats are
buffers of the model, so they travel in its state dict.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch

from qgmg import config as C
from qgmg.models.dynamics import DynamicsModel

FORMAT = "qgmg.dynamics"
FORMAT_VERSION = 1
# Version of the interaction-data layout the model was trained on (qgmg.interactions).
DATA_SCHEMA_VERSION = 1


def save_checkpoint(
    path: str | Path,
    model: DynamicsModel,
    cfg: C.Config,
    meta: dict[str, Any] | None = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write a checkpoint atomically (temp file + rename); ``extra`` holds e.g. optimizer state."""
    if cfg.model != model.model_cfg or cfg.graph != model.graph_cfg:
        raise ValueError("cfg.model / cfg.graph differ from the model's own config sections")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "data_schema_version": DATA_SCHEMA_VERSION,
        "config": C.dumps(cfg),
        "n_segments": model.n_segments,
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "meta": json.dumps(meta or {}),
        "extra": extra or {},
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, path)
    return path


def load_weights_only(path: str | Path, what: str = "checkpoint") -> Any:
    """``torch.load`` that never unpickles code; clear errors for a missing or unreadable file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no {what} at {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a truncated or foreign file: say which
        raise ValueError(f"{path}: not a readable checkpoint ({e})") from e


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The raw checkpoint dict (weights only, no code); ValueError if it is not ours."""
    path = Path(path)
    blob = load_weights_only(path)
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} checkpoint")
    if blob.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{path}: checkpoint format version {blob.get('format_version')}, "
            f"this code reads {FORMAT_VERSION}"
        )
    if blob.get("data_schema_version") != DATA_SCHEMA_VERSION:
        raise ValueError(
            f"{path}: trained on data schema {blob.get('data_schema_version')}, "
            f"this code uses {DATA_SCHEMA_VERSION}"
        )
    return blob


def load_checkpoint(path: str | Path) -> tuple[DynamicsModel, C.Config, dict[str, Any]]:
    """(model in eval mode, its full config, meta) from a checkpoint written by save_checkpoint."""
    blob = read_checkpoint(path)
    cfg = C.from_dict(json.loads(blob["config"]))
    model = DynamicsModel(cfg.model, cfg.graph, int(blob["n_segments"]))
    model.load_state_dict(blob["state_dict"])
    return model.eval(), cfg, json.loads(blob["meta"])
