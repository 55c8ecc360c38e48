"""Shared by the store's tests (and test_s3, test_storm, test_card, benchmarks.chaos): data
that fits the declared schema, generated from it (so every column is covered), and small runs."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import textwrap

import numpy as np
import pyarrow as pa

from qgmg import config
from qgmg.store import Run, load_schema

SCHEMA = load_schema()
FREE_DIMS = {"N": 3, "P": 7, "T": 4, "M": 5, "R": 2, "L": 3}


def tiny_config() -> dict:
    return config.to_dict(config.preset("tiny"))


def new_run(tmp_path) -> Run:
    """A fresh run of the tiny preset under ``tmp_path`` (the ``run`` fixture's body)."""
    return Run.create(str(tmp_path / "run"), tiny_config(), seed=3)


def store_cli(monkeypatch):
    """qgmg.cli.main with only this part's commands (other parts' modules load on their own)."""
    import qgmg.cli

    monkeypatch.setattr(qgmg.cli, "COMMAND_MODULES", ("qgmg.store.commands",))
    return qgmg.cli.main


def _value(t: pa.DataType, path: tuple, checks: list, dims: dict, rng, i: int, name: str):
    here = [c for c in checks if c.path == path]
    if pa.types.is_list(t):
        length = next((dims[c.length] for c in here if c.length), int(rng.integers(0, 4)))
        allowed = next((c.allowed for c in here if c.allowed), None)
        below = next((dims[c.below] for c in here if c.below), None)
        out = []
        for j in range(length):
            if allowed is not None:
                out.append(allowed[int(rng.integers(len(allowed)))])
            elif below is not None:
                out.append(int(rng.integers(below)))
            else:
                out.append(_value(t.value_type, path + ("[]",), checks, dims, rng, j, name))
        return out
    if pa.types.is_struct(t):
        return {f.name: _value(f.type, path + (f.name,), checks, dims, rng, i, name) for f in t}
    allowed = next((c.allowed for c in here if c.allowed), None)
    if allowed is not None:
        return allowed[i % len(allowed)]
    if pa.types.is_string(t):
        return f"{name}-{i}"
    if pa.types.is_boolean(t):
        return bool(rng.integers(2))
    if pa.types.is_integer(t):
        return int(rng.integers(0, 100))
    if pa.types.is_floating(t):
        return float(rng.random())
    raise AssertionError(f"no generator for {t}")


def sample_rows(table: str, n: int, dims: dict, seed: int = 0, prefix: str = "q") -> list[dict]:
    spec = SCHEMA.table(table)
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        row = {}
        for c in spec.columns:
            if c.nullable and i % 3 == 2:
                row[c.name] = None
            else:
                row[c.name] = _value(c.arrow_type, (), list(c.checks), dims, rng, i, c.name)
        row[spec.key[0]] = f"{prefix}{i}"
        rows.append(row)
    return rows


def sample_arrays(group: str, dims: dict, seed: int = 0, n: int | None = None) -> dict:
    sizes = {**FREE_DIMS, **dims}
    if n is not None:
        sizes["N"] = n
    rng = np.random.default_rng(seed)
    out = {}
    for a in SCHEMA.group(group).arrays:
        shape = []
        for d in a.shape:
            if isinstance(d, int):
                shape.append(d)
            else:
                name, _, plus = d.partition("+")
                shape.append(sizes[name] + (int(plus) if plus else 0))
        dtype = np.dtype(a.dtype)
        if a.allowed is not None:
            arr = rng.choice(np.array(a.allowed), size=shape).astype(dtype)
        elif dtype.kind == "f":
            arr = rng.standard_normal(shape).astype(dtype)
        else:
            arr = rng.integers(0, 5, size=shape).astype(dtype)
        out[a.name] = arr
    return out


def stage2_row(k: int, **kw) -> dict:
    row = {
        "query_id": "q0",
        "omega_star": [1] * k,
        "c_star": 0.1,
        "history": [
            {"omega": [1] * k, "cost": 0.1, "accepted": True, "episodes": 2, "upper": None}
        ],
        "feasible": True,
        "reason": None,
        "seeds": 1,
        "prior_cost": 0.1,
        "nothing_cost": 0.2,
        "stop_reason": "grace",
        "n_mpc": 2,
        "wall_s": 1.5,
        "traj_shard": None,
        "traj_index": None,
    }
    row.update(kw)
    return row


def rewrite_record(run, kind, name, shard_id, data_path):
    """Make the manifest agree with a file changed behind the store's back."""
    rec_path = run.path(
        f"manifest/{'tables' if kind == 'table' else 'arrays'}/{name}/{shard_id}.json"
    )
    rec = json.loads(open(rec_path).read())
    data = open(data_path, "rb").read()
    rec["bytes"], rec["checksum"] = len(data), "sha256:" + hashlib.sha256(data).hexdigest()
    open(rec_path, "w").write(json.dumps(rec))


def flip(path: str, where: int) -> None:
    data = bytearray(open(path, "rb").read())
    data[where] ^= 0x01
    open(path, "wb").write(bytes(data))


def record_file(run, kind, name, shard_id) -> str:
    return run.path(f"manifest/{'tables' if kind == 'table' else 'arrays'}/{name}/{shard_id}.json")


def queries_run(run) -> dict:
    """Two query shards with arrays, and stage 2 for some of the queries."""
    arrays = {}
    for s, n in (("t0", 3), ("t1", 2)):
        arrs = sample_arrays("queries", run.dims, seed=n, n=n)
        arrs["action_len"] = np.arange(1, n + 1, dtype=np.int32)
        run.write_arrays("queries", s, arrs)
        rows = sample_rows("queries", n, run.dims, prefix=f"{s}-")
        for i, row in enumerate(rows):
            row.update(array_shard=s, array_index=i, t_window=i + 1)
        run.write_rows("queries", s, rows)
        arrays[s] = arrs
    for qid, k in (("t0-1", 0), ("t1-0", 1)):
        run.write_rows("stage2", qid, [stage2_row(8, query_id=qid, omega_star=[k] * 8)])
    return arrays


def eval_run(run):
    rows = []
    for i, (method, cost) in enumerate([("full", 0.01), ("full", 0.03), ("minimal", 0.2)]):
        rows.append(
            {
                "query_id": f"q{i}",
                "method": method,
                "omega": [1] * 8 if method == "full" else [0] * 8,
                "final_cost": cost,
                "nothing_cost": 0.3,
                "planning_s": 1.0 + i,
                "generator_s": 0.0,
                "episode_s": 2.0 + i,
                "episode": f"q{i}--{method}",
                "planned_alone": True,
                "n_vertices": 48 if method == "full" else 8,
                "traj_shard": None,
                "traj_index": None,
            }
        )
    run.write_rows("eval", "e0", rows[:2])
    run.write_rows("eval", "e1", rows[2:])


CRASH_SCRIPT = textwrap.dedent(
    """
    import sys, numpy as np
    sys.path.insert(0, {tests!r})
    from store_helpers import sample_arrays, sample_rows
    from qgmg.store import Run
    run = Run.open({uri!r})
    if {kind!r} == "table":
        run.write_rows("eval", "e0", sample_rows("eval", 2, run.dims, seed=9))
    else:
        run.write_arrays("trajectories", "t0", sample_arrays("trajectories", run.dims, seed=9))
    """
)


def old_run(tmp_path, name: str) -> Run:
    """A copy of the stored run ``tests/data/<name>`` (written by an earlier qgmg)."""
    src = os.path.join(os.path.dirname(__file__), "data", name)
    return Run.open(str(shutil.copytree(src, tmp_path / name)))
