"""Exact, mergeable per-feature statistics of a run, written once as ``stats.json``.

Per feature (a coordinate of the interaction states, displacements, accelerations, effector
positions and actions; the stage-2 and query costs): count, mean, std (population, ddof 0), min,
max and the quantiles ``QUANTILES``, numpy's default ("linear") definition.

How shards merge. Each shard (any chunk of a column) gives a ``Partial``: its count, mean and
sum of squared deviations (merged by Chan et al.'s pairwise update, exact up to float64
rounding), its min and max, and a histogram of the top 16 bits of each value's order-preserving
integer key (the IEEE-754 bits, sign-folded, so keys sort as the values do). Partials merge by
adding counts and histograms, which is exact. A quantile is an order statistic (two, linearly
interpolated), and the merged histogram says which top-16-bit bin holds the rank and the rank
within that bin; a further pass over the shards histograms the next 16 bits of only the values in
that bin, and so on until every bit of the key is known (2 passes for float32 data, 4 for
float64). The result is exactly the value ``np.quantile`` gives on the whole column (as float64:
the two order statistics are exact, their interpolation is done in float64), with memory
of 65,536 counts per open bin, whatever the run's size. A weighted mean of per-shard quantiles
would be wrong: the median of a merged column is not the mean of the shards' medians.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow.compute as pc

from qgmg.store import Run

STATS_FILE = "stats.json"
STATS_FORMAT = 1
# The quantiles the file holds (a definition of the file, not a tuning setting).
QUANTILES = (0.001, 0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99, 0.999)
DIGIT = 16  # bits resolved per pass
_BINS = 1 << DIGIT
AXES = "xyz"

Chunk = dict[str, np.ndarray]  # feature -> 1-D values of one shard (or part of one)


def to_key(values: np.ndarray) -> np.ndarray:
    """Order-preserving unsigned keys of float32 or float64 values (uint32 / uint64)."""
    v = np.ascontiguousarray(values)
    kind = {4: np.uint32, 8: np.uint64}[v.dtype.itemsize]
    bits = v.view(kind)
    top = kind(1) << kind(8 * v.dtype.itemsize - 1)
    return np.where(bits & top, ~bits, bits | top)


def from_key(key: int, dtype: np.dtype) -> float:
    """The value of one key of ``to_key``."""
    dtype = np.dtype(dtype)
    kind = {4: np.uint32, 8: np.uint64}[dtype.itemsize]
    k = kind(key)
    top = kind(1) << kind(8 * dtype.itemsize - 1)
    bits = k & ~top if k & top else ~k
    return float(np.array([bits], kind).view(dtype)[0])


@dataclass
class Partial:
    """The mergeable summary of part of one column (see the module docstring)."""

    dtype: str
    count: int = 0
    mean: float = 0.0
    m2: float = 0.0
    min: float = float("inf")
    max: float = float("-inf")
    nonfinite: int = 0
    hist: np.ndarray = field(default_factory=lambda: np.zeros(_BINS, np.int64))

    @classmethod
    def of(cls, values: np.ndarray) -> Partial:
        """The summary of ``values`` (non-finite ones counted apart, left out of the rest)."""
        v = np.asarray(values).ravel()
        if v.dtype not in (np.float32, np.float64):
            v = v.astype(np.float64)
        ok = np.isfinite(v)
        p = cls(dtype=v.dtype.str, nonfinite=int((~ok).sum()))
        v = v[ok]
        if len(v):
            x = v.astype(np.float64)
            p.count, p.mean = len(v), float(x.mean())
            p.m2 = float(((x - p.mean) ** 2).sum())
            p.min, p.max = float(x.min()), float(x.max())
            key = to_key(v)
            top = key >> key.dtype.type(8 * v.dtype.itemsize - DIGIT)
            p.hist = np.bincount(top.astype(np.int64), minlength=_BINS).astype(np.int64)
        return p

    def merge(self, other: Partial) -> Partial:
        """The summary of both parts (exact for counts, min, max and the histogram)."""
        if self.dtype != other.dtype:
            raise ValueError(f"cannot merge a {self.dtype} column with a {other.dtype} one")
        n = self.count + other.count
        out = Partial(dtype=self.dtype, count=n, nonfinite=self.nonfinite + other.nonfinite)
        if n:
            delta = other.mean - self.mean
            out.mean = self.mean + delta * other.count / n
            out.m2 = self.m2 + other.m2 + delta * delta * self.count * other.count / n
        out.min, out.max = min(self.min, other.min), max(self.max, other.max)
        out.hist = self.hist + other.hist
        return out


def _ranks(n: int, quantiles: Iterable[float]) -> dict[float, tuple[int, int, float]]:
    """Per quantile: the two order statistics numpy's linear method interpolates, and the
    weight of the second."""
    out = {}
    for q in quantiles:
        virtual = q * (n - 1)
        lo = int(np.floor(virtual))
        out[q] = (lo, min(lo + 1, n - 1), virtual - lo)
    return out


def _lerp(a: float, b: float, t: float) -> float:
    """numpy's interpolation between order statistics (``np.quantile``'s ``_lerp``)."""
    diff = b - a
    return b - diff * (1 - t) if t >= 0.5 else a + diff * t


def exact_stats(
    source: Callable[[], Iterator[Chunk]], quantiles: Iterable[float] = QUANTILES
) -> dict[str, dict[str, Any]]:
    """Statistics of every feature over all chunks ``source()`` yields (called once per pass:
    1 + 1 per further 16 bits of the widest feature's key). Per feature: count, mean, std, min,
    max, nonfinite and ``quantiles`` {q: value}, each quantile equal to ``np.quantile`` of the
    whole column."""
    quantiles = tuple(quantiles)
    parts: dict[str, Partial] = {}
    for chunk in source():
        for name, values in chunk.items():
            p = Partial.of(values)
            parts[name] = parts[name].merge(p) if name in parts else p
    # Each rank's search: (feature, rank) -> [known prefix, bits known, rank within the prefix].
    search: dict[tuple[str, int], list[int]] = {}
    for name, p in parts.items():
        if p.count == 0:
            continue
        cum = np.cumsum(p.hist)
        for lo, hi, _t in _ranks(p.count, quantiles).values():
            for r in (lo, hi):
                b = int(np.searchsorted(cum, r, side="right"))
                search[(name, r)] = [b, DIGIT, r - (int(cum[b - 1]) if b else 0)]
    width = {name: 8 * np.dtype(p.dtype).itemsize for name, p in parts.items()}
    while any(s[1] < width[name] for (name, _r), s in search.items()):
        open_ = {}  # (feature, prefix, bits) -> histogram of the next digit
        for (name, _r), (prefix, bits, _rank) in search.items():
            if bits < width[name]:
                open_[(name, prefix, bits)] = np.zeros(_BINS, np.int64)
        for chunk in source():
            for (name, prefix, bits), hist in open_.items():
                values = np.asarray(chunk.get(name, np.empty(0))).ravel()
                values = values[np.isfinite(values)]
                if not len(values):
                    continue
                key = to_key(values.astype(np.dtype(parts[name].dtype)))
                kt = key.dtype.type
                w = width[name]
                mine = key[(key >> kt(w - bits)) == kt(prefix)]
                digit = (mine >> kt(w - bits - DIGIT)) & kt(_BINS - 1)
                hist += np.bincount(digit.astype(np.int64), minlength=_BINS)
        for (name, _r), s in search.items():
            prefix, bits, rank = s
            if bits >= width[name]:
                continue
            cum = np.cumsum(open_[(name, prefix, bits)])
            d = int(np.searchsorted(cum, rank, side="right"))
            s[:] = [(prefix << DIGIT) | d, bits + DIGIT, rank - (int(cum[d - 1]) if d else 0)]
    out = {}
    for name, p in parts.items():
        qs = {}
        if p.count:
            for q, (lo, hi, t) in _ranks(p.count, quantiles).items():
                a = from_key(search[(name, lo)][0], np.dtype(p.dtype))
                b = from_key(search[(name, hi)][0], np.dtype(p.dtype))
                qs[f"{q:g}"] = _lerp(a, b, t)
        out[name] = {
            "count": p.count,
            "nonfinite": p.nonfinite,
            "mean": p.mean if p.count else None,
            "std": float(np.sqrt(p.m2 / p.count)) if p.count else None,
            "min": p.min if p.count else None,
            "max": p.max if p.count else None,
            "quantiles": qs,
        }
    return out


# --------------------------------------------------------------------------------------------
# a run's features
# --------------------------------------------------------------------------------------------

# Feature -> unit; each interaction feature has an x, y and z column.
INTERACTION_FEATURES = {
    "pos": "m",  # stored particle positions, every step
    "displacement": "m/step",  # per-step particle displacement (velocity x sim.dt)
    "accel": "m/step^2",  # change of displacement per step (the dynamics target)
    "ee_pos": "m",  # end-effector position, every step
    "action": "m",  # end-effector displacement per step, as applied
}
TABLE_FEATURES = {  # (table, column, unit); stage-2 costs of the feasible labels only
    "stage2.c_star": ("stage2", "c_star", "m"),
    "stage2.prior_cost": ("stage2", "prior_cost", "m"),
    "stage2.nothing_cost": ("stage2", "nothing_cost", "m"),
    "queries.max_displacement": ("queries", "max_displacement", "m"),
    "queries.moved_fraction": ("queries", "moved_fraction", "1"),
}


def interaction_chunk(arrays: dict[str, np.ndarray]) -> Chunk:
    """The interaction features of one shard, per coordinate."""
    pos = np.asarray(arrays["pos"], np.float32)
    disp = np.diff(pos, axis=1)
    cols = {
        "pos": pos,
        "displacement": disp,
        "accel": np.diff(disp, axis=1),
        "ee_pos": np.asarray(arrays["ee_pos"], np.float32),
        "action": np.asarray(arrays["actions"], np.float32),
    }
    return {
        f"interactions.{name}.{ax}": np.ascontiguousarray(a[..., j]).ravel()
        for name, a in cols.items()
        for j, ax in enumerate(AXES)
    }


def inputs_digest(run: Run) -> dict[str, str]:
    """What the statistics are of: the content digests of the tables and groups they read."""
    return {
        "interactions": run.content_digest("interactions", "arrays"),
        "stage2": run.content_digest("stage2", "table"),
        "queries": run.content_digest("queries", "table"),
    }


def compute_stats(run: Run) -> dict[str, Any]:
    """The run's statistics (see the module docstring), shards read one at a time."""
    from qgmg.data.datasets import InteractionDataset

    features: dict[str, Any] = {}
    units: dict[str, str] = {}
    if run.shards("interactions", "arrays"):
        ds = InteractionDataset(run, cache_shards=1)

        def source() -> Iterator[Chunk]:
            for arrays in ds.shard_arrays():
                yield interaction_chunk(arrays)

        features.update(exact_stats(source))
        units.update(
            {f"interactions.{n}.{ax}": u for n, u in INTERACTION_FEATURES.items() for ax in AXES}
        )
    tables: dict[str, Any] = {}
    for name, (table, col, unit) in TABLE_FEATURES.items():
        spec = run.schema.table(table)
        if col not in spec.column_names or run.rows(table) == 0:
            continue
        if table not in tables:
            feasible = table == "stage2" and "feasible" in spec.column_names
            flt = pc.field("feasible") if feasible else None
            tables[table] = run.read_table(table, filters=flt)
        values = tables[table].column(col).to_numpy(zero_copy_only=False).astype(np.float64)
        features.update(exact_stats(lambda v=values, n=name: iter([{n: v}])))
        units[name] = unit
    for name, unit in units.items():
        features[name]["unit"] = unit
    return {
        "format": STATS_FORMAT,
        "quantiles": [f"{q:g}" for q in QUANTILES],
        "std": "population (ddof 0)",
        "inputs": inputs_digest(run),
        "features": features,
    }


def read_stats(run: Run) -> dict[str, Any] | None:
    """The run's ``stats.json``, or None if it has none."""
    return run.read_json(STATS_FILE) if run.exists(STATS_FILE) else None


def write_stats(run: Run, normaliser: dict[str, Any] | None = None) -> dict[str, Any]:
    """(Re)write ``stats.json`` unless it is already of what the run holds now; returns it.

    ``normaliser``: {model: entry} that a trainer's normaliser reads (``qgmg.trainers``), each
    entry's ``inputs.data`` the {"kind:name": content digest} of what it was computed on; given
    entries replace the file's, the file's others are kept while that data is what the run holds."""
    old = read_stats(run) or {}
    fresh = old.get("inputs") == inputs_digest(run)
    kept = {k: v for k, v in old.get("normaliser", {}).items() if _still_of(run, v)}
    kept |= normaliser or {}
    if fresh and kept == old.get("normaliser", {}):
        return old
    stats = {k: v for k, v in (old if fresh else compute_stats(run)).items() if k != "normaliser"}
    if kept:
        stats["normaliser"] = kept
    run.write_json(STATS_FILE, stats)
    return stats


def _still_of(run: Run, entry: Any) -> bool:
    """Whether a normaliser entry's data digests are those of what the run holds now."""
    data = entry.get("inputs", {}).get("data") if isinstance(entry, dict) else None
    if not isinstance(data, dict) or not data:
        return False
    for key, digest in data.items():
        kind, _, name = str(key).partition(":")
        names = {"table": run.schema.tables, "arrays": run.schema.groups}.get(kind, ())
        if name not in names:
            return False
        if run.content_digest(name, kind) != digest:
            return False
    return True


def normaliser_of(run: Run, model: str) -> dict[str, Any] | None:
    """The normaliser stats ``stats.json`` holds for ``model`` (with their ``inputs``), or None."""
    stats = read_stats(run)
    entry = (stats or {}).get("normaliser", {}).get(model)
    return entry if isinstance(entry, dict) else None
