"""Keys of earlier layouts: where each went, and how a file or override naming one is read.

Three kinds. A *renamed* key is the same setting under a new name: a config file, a checkpoint's
config or an override that names it still works, read as the new key, with a warning that says
where it went. A *moved* key went to another place (sometimes two, or scaled): a file is read in
the new keys, an override is told what to set instead. A *gone* key has no new place: a file is
read without it, an override is told why.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable
from typing import Any

from qgmg.config.fields import ConfigError
from qgmg.config.schema import QueriesConfig


class RenamedKeyWarning(UserWarning):
    """A config file or override named a key by its earlier name; it was read as the new one."""


# Renamed keys: old key -> new key. The value is the same setting; only its name changed.
RENAMED: dict[str, str] = {
    # One word for "planned alone" in code and config (the stored column is `alone`).
    "eval.n_timed": "eval.n_alone",
    # R, the episodes per candidate, is no seed: `seeds` read like the module of that name.
    "stage2.seeds": "stage2.repeats",
}

# Keys that moved to the one push section: old key -> (new key, scale) pairs. A config file or
# checkpoint written before is read in the new keys (``migrate``); an override that names an
# old key is told where it went (``gone_reason``).
MOVED: dict[str, tuple[tuple[str, float | None], ...]] = {
    **{
        f"interactions.{old}": ((f"push.interactions.{new}", None),)
        for old, new in (
            ("start_gap_min", "gap_min"),
            ("start_gap_max", "gap_max"),
            ("start_clearance", "clearance"),
            ("max_start_tries", "max_tries"),
            ("approach_speed", "approach_speed"),
            ("push_speed_min", "speed_min"),
            ("push_speed_max", "speed_max"),
            ("push_turn_deg", "turn_deg"),
            ("release_prob", "release_prob"),
            ("release_after_min", "release_after_min"),
            ("action_noise", "noise"),
        )
    },
    **{
        f"queries.{old}": ((f"push.queries.{new}", None),)
        for old, new in (
            ("start_clearance_max", "gap_max"),
            ("approach_speed", "approach_speed"),
            ("push_distance_min", "depth_min"),
            ("push_distance_max", "depth_max"),
            ("push_turn_deg", "turn_deg"),
            ("max_start_tries", "max_tries"),
        )
    },
    # The queries' clear-start margin was half their smallest gap.
    "queries.start_clearance_min": (
        ("push.queries.gap_min", None),
        ("push.queries.clearance", 0.5),
    ),
    "plan.demo_clearance": (("push.demo.gap_min", None), ("push.demo.gap_max", None)),
    "plan.demo_push_speed": (("push.demo.speed_min", None), ("push.demo.speed_max", None)),
    # The graph's features are the state's velocity history: the sim's key is the one.
    "graph.velocity_history": (("sim.velocity_history", None),),
}

# Keys that are gone without a new place: old key -> why. A config file or checkpoint that
# holds one is read without it (``migrate``); an override that names one is told why.
GONE: dict[str, str] = {
    "generator.keep_contact": "the evaluation runs the paper's `generator` and the hybrid "
    "`generator+contact` (the sample plus the segment nearest the capsule) side by side",
}

# The one-range split of old runs: their counts are kept as the streams' (queries.test_frac held
# out the last ceil(test_frac * n) of queries.n_trajectories).
SPLIT_KEYS = ("queries.n_trajectories", "queries.test_frac")


def gone_reason(key: str) -> str | None:
    """Why ``key`` (no key of today's layout) is no longer there; None if it never was a key."""
    if key in MOVED:
        parts = []
        for new, scale in MOVED[key]:
            parts.append(new if scale is None else f"{new} (it was {scale} times {key})")
        return f"set {' and '.join(parts)} instead"
    if key in GONE:
        return GONE[key]
    if key in SPLIT_KEYS:
        return (
            "queries come from three seed streams, each with its own count: set "
            "queries.n_train_trajectories, queries.n_val_trajectories and "
            "queries.n_test_trajectories instead"
        )
    return None


# The renamed keys of stored configs already warned of in this process, by (source, old key):
# a run's config is read again at every access (the viewer, each model it loads), and its reader
# needs telling once, not at every read.
_TOLD: set[tuple[str, str]] = set()


def _warn_renamed(old: str, value: Any, source: str | None = None) -> None:
    """Warn that ``old`` was read as its new key; once per ``source`` and key when given."""
    if source is not None:
        if (source, old) in _TOLD:
            return
        _TOLD.add((source, old))
    new = RENAMED[old]
    where = "" if source is None else f"{source}: "
    warnings.warn(
        f"{where}config key {old!r} is now {new!r}: read as {new}={value!r} (write {new})",
        RenamedKeyWarning,
        stacklevel=4,
    )


def rename_pairs(pairs: Iterable[tuple[str, Any]], source: str | None = None) -> dict[str, Any]:
    """Dotted (key, value) pairs as a dict in today's keys: a renamed key is read as its new
    one, with a warning (once per process for a stored config named by ``source``, such as a
    run's URI); an old and a new name of one key with different values disagree."""
    out: dict[str, Any] = {}
    spelled: dict[str, str] = {}  # the name each key of ``out`` was given by
    for key, value in pairs:
        new = RENAMED.get(key, key)
        if new != key:
            _warn_renamed(key, value, source)
        if new in out and spelled[new] != key and out[new] != value:
            given = {key: value, spelled[new]: out[new]}  # the old name and the new one
            old = next(k for k in given if k != new)
            raise ConfigError(
                f"{old}={given[old]!r} (an earlier name of {new}) and {new}={given[new]!r} disagree"
            )
        out[new] = value
        spelled[new] = key
    return out


def rename_section(name: str, values: dict[str, Any], source: str | None = None) -> dict[str, Any]:
    """The {key: value} dict of section ``name`` with its renamed keys read as the new ones
    (``source`` as in ``rename_pairs``)."""
    pairs = rename_pairs(((f"{name}.{k}", v) for k, v in values.items()), source)
    return {k[len(name) + 1 :]: v for k, v in pairs.items()}


def migrate(data: dict[str, Any], source: str | None = None) -> dict[str, Any]:
    """``from_dict`` data with every renamed or moved key in its new place and every gone key
    dropped (a copy; the rest untouched; ``source`` as in ``rename_pairs``). An old key given
    beside its new one with another value is a ConfigError."""
    out = dict(data)
    for old in GONE:
        sec, key = old.split(".")
        if isinstance(out.get(sec), dict) and key in out[sec]:
            out[sec] = {k: v for k, v in out[sec].items() if k != key}
    out = _migrate_split(out)
    for old in RENAMED:
        sec, key = old.split(".")
        if isinstance(out.get(sec), dict) and key in out[sec]:
            out[sec] = rename_section(sec, out[sec], source)
    for old, targets in MOVED.items():
        sec, key = old.split(".")
        if not isinstance(out.get(sec), dict) or key not in out[sec]:
            continue
        out[sec] = {k: v for k, v in out[sec].items() if k != key}
        value = data[sec][key]
        for new, scale in targets:
            moved = value if scale is None or isinstance(value, bool) else scale * value
            _put(out, new, moved, f"{old}={value!r}")
    return out


def _migrate_split(data: dict[str, Any]) -> dict[str, Any]:
    """Old ``queries.n_trajectories``/``test_frac`` as the training and test streams' counts."""
    q = data.get("queries")
    if not isinstance(q, dict) or not ({"n_trajectories", "test_frac"} & set(q)):
        return data
    n = q.get("n_trajectories", QueriesConfig.n_train_trajectories)
    frac = q.get("test_frac", 0.1)
    if not isinstance(n, int) or isinstance(frac, bool) or not isinstance(frac, (int, float)):
        raise ConfigError(
            f"queries.n_trajectories={n!r}, queries.test_frac={frac!r}: expected an integer and "
            "a number (set queries.n_train_trajectories and n_test_trajectories instead)"
        )
    n_test = min(max(n - 1, 1), max(1, math.ceil(frac * n)))
    rest = {k: v for k, v in q.items() if k not in ("n_trajectories", "test_frac")}
    return {
        **data,
        "queries": {
            "n_train_trajectories": max(1, n - n_test),
            "n_test_trajectories": n_test,
            **rest,
        },
    }


def _put(data: dict[str, Any], key: str, value: Any, was: str) -> None:
    """Set dotted ``key`` in nested ``data``, copying the objects on the way."""
    *path, name = key.split(".")
    node = data
    for part in path:
        child = node.get(part, {})
        if not isinstance(child, dict):
            return  # a section that is not an object: from_dict names it
        node[part] = node = dict(child)
    if name in node and node[name] != value:
        raise ConfigError(f"{was} (an earlier name of {key}) and {key}={node[name]!r} disagree")
    node[name] = value
