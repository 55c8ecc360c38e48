"""Model checkpoints: one file layout for every model, and where a run keeps its trained models.

A checkpoint is a plain dict of tensors, numbers, strings, lists and dicts written by ``torch.save``
and read with ``torch.load(..., weights_only=True)``: loading never unpickles code. Its keys:

- ``format``, ``format_version``: which model and which version of its layout (``Format``);
- ``data_schema_version``: the version of the training data's layout the model was trained on;
- ``config``: the full resolved Config as JSON;
- ``state_dict``: the weights (normalisation statistics that are buffers travel here too);
- ``model``: the plain data that rebuilds the model around its weights (the dynamics' K, the
  generator's query layout and input scales);
- ``meta``: which epoch these weights are from and their score;
- ``resume``: only in a trainer's ``last.pt``: optimiser, loop and trainer state, and the data
  fingerprint (see ``qgmg.models.training``).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from qgmg import config

# Where a run keeps each trained model (paths relative to the run).
DYNAMICS_CKPT = "models/dynamics/best.pt"
GENERATOR_CKPT = "models/generator/best.pt"


@dataclass(frozen=True)
class Format:
    """The identity of one model's checkpoints, and the older versions it can still read.

    ``upgrade`` maps an older version to a function that turns its blob into the current layout
    (for inference; a trainer resumes only from the current version).
    """

    name: str  # e.g. "qgmg.dynamics"
    version: int
    data_schema: int
    upgrade: dict[int, Callable[[dict[str, Any]], dict[str, Any]]] = field(default_factory=dict)


def save_checkpoint(
    path: str | Path,
    fmt: Format,
    cfg: config.Config,
    state_dict: dict[str, torch.Tensor],
    model: dict[str, Any],
    meta: dict[str, Any] | None = None,
    resume: dict[str, Any] | None = None,
) -> Path:
    """Write a checkpoint atomically (temp file + rename); returns its path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {
        "format": fmt.name,
        "format_version": fmt.version,
        "data_schema_version": fmt.data_schema,
        "config": config.dumps(cfg),
        "state_dict": {k: v.detach().cpu() for k, v in state_dict.items()},
        "model": model,
        "meta": dict(meta or {}),
    }
    if resume is not None:
        blob["resume"] = resume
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


def read_checkpoint(path: str | Path, fmt: Format, *, resume: bool = False) -> dict[str, Any]:
    """The checkpoint dict at ``path`` in the current layout; ValueError if it is not ``fmt``.

    An older version listed in ``fmt.upgrade`` is upgraded; with ``resume`` (a trainer picking up
    its ``last.pt``) only the current version is accepted, since trainer state is not upgraded.
    """
    path = Path(path)
    blob = load_weights_only(path, f"{fmt.name} checkpoint")
    if not isinstance(blob, dict) or blob.get("format") != fmt.name:
        raise ValueError(f"{path}: not a {fmt.name} checkpoint")
    version = blob.get("format_version")
    if version != fmt.version and (resume or version not in fmt.upgrade):
        raise ValueError(
            f"{path}: checkpoint format_version {version!r}; this code "
            f"{'writes' if resume else 'reads'} {fmt.version}"
            + (": use a fresh output folder" if resume else "")
        )
    if blob.get("data_schema_version") != fmt.data_schema:
        raise ValueError(
            f"{path}: trained on data schema {blob.get('data_schema_version')!r}, "
            f"this code uses {fmt.data_schema}"
        )
    if version != fmt.version:
        blob = fmt.upgrade[version](blob)
    return blob


def checkpoint_config(blob: dict[str, Any]) -> config.Config:
    """The Config a checkpoint was written with (its renamed keys warned of once per process:
    every worker's every load reads it)."""
    text = blob["config"]
    digest = hashlib.sha256(text.encode()).hexdigest()[:12]
    return config.from_dict(json.loads(text), source=f"a checkpoint's config (sha256:{digest})")
