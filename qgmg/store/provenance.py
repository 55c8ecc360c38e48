"""What a run was made with, and whether a restarted job computes the same: run.json's facts.

``run.json`` holds the resolved config, the seed, the schema version and digest, the versions
of the packages that compute a run and the git state of the qgmg source. A job that opens an
existing run with another seed or config is refused (how to compute, the ``ray`` section, may
differ: it changes no result).
"""

from __future__ import annotations

import datetime as _dt
import json
import platform
import subprocess
import warnings
from importlib import metadata
from pathlib import Path
from typing import Any

from qgmg.config import RenamedKeyWarning
from qgmg.config.migrate import migrate
from qgmg.store.errors import StoreError

_VERSIONED = ("qgmg", "numpy", "pyarrow", "zarr", "torch", "taichi", "ray", "cma", "duckdb")
# Config sections that say how to compute, not what: a run may resume with other values.
_RESUME_FREE = ("ray",)


def now() -> str:
    """This instant as UTC ISO-8601 with milliseconds (commit and creation times)."""
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


def run_meta(schema: Any, config_json: dict[str, Any], seed: int, version: int) -> dict[str, Any]:
    """The content of a new run's run.json (``config_json`` already plain JSON data)."""
    return {
        "schema_version": version,
        "schema_digest": schema.digest,
        "seed": seed,
        "config": config_json,
        "dims": schema.resolve_dims(config_json),
        "versions": versions(),
        "git": git_state(),
        "created": now(),
    }


def parse_run_json(path: str, raw: bytes, readable: tuple[int, ...]) -> dict[str, Any]:
    """The content of a run.json read from ``path``, checked to be a run of a schema version
    this qgmg reads (one of ``readable``); StoreError naming what is wrong."""
    try:
        meta = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise StoreError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(meta, dict) or "config" not in meta or "seed" not in meta:
        raise StoreError(f"{path}: not a qgmg run.json (needs config and seed)")
    if not isinstance(meta["config"], dict):
        raise StoreError(f"{path}: config must be an object")
    version = meta.get("schema_version")
    if version not in readable:
        raise StoreError(
            f"{path}: schema_version {version!r}, this qgmg reads {', '.join(map(str, readable))}"
        )
    return meta


def check_same(uri: str, run: Any, config: dict[str, Any], seed: int) -> None:
    """A restarted job must compute what the run holds: same seed, same config."""
    if run.seed != seed:
        raise StoreError(f"{uri}: existing run has seed {run.seed}, not {seed}; use a new output")
    mine = json.loads(json.dumps(config))
    # A run written before a key was renamed or moved still resumes: compare in today's keys.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RenamedKeyWarning)
        stored = migrate(run.config)
    diff = [k for k in diff_keys(stored, mine) if k.split(".")[0] not in _RESUME_FREE]
    if diff:
        diff = sorted(diff)
        raise StoreError(
            f"{uri}: existing run has another config (differs at {', '.join(diff[:5])}); "
            "use a new output"
        )


def diff_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    """The dotted keys at which two nested dicts differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in set(a) | set(b):
            out += diff_keys(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]


def versions() -> dict[str, str]:
    """Python's version and those of the installed packages that compute a run."""
    out = {"python": platform.python_version()}
    for pkg in _VERSIONED:
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            continue
    return out


def git_state() -> dict[str, Any] | None:
    """The commit (and whether the tree was dirty) of the qgmg source, if it is a git checkout."""
    repo = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, timeout=5
        )
        if commit.returncode != 0:
            return None
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=repo,
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit.stdout.strip(), "dirty": bool(status.stdout.strip())}
