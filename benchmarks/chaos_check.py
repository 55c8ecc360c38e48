"""The storms' invariant: a finished run's content digests equal a clean run's, ``verify`` finds
no record naming missing or corrupt data, nothing is left without a record after
``verify --repair``, no query id appears twice in a table, and ``failures/`` is empty."""

from __future__ import annotations


def digests(uri: str) -> dict[str, str]:
    """Content digest of every table and array group of a run (the store's own digest)."""
    from qgmg.store import Run

    run = Run.open(uri)
    out = {f"table:{t}": run.content_digest(t, "table") for t in run.schema.tables}
    out |= {f"arrays:{g}": run.content_digest(g, "arrays") for g in run.schema.groups}
    return out


def check(uri: str, clean: dict[str, str]) -> list[str]:
    """What is wrong with a finished run against a clean run's digests ([] if nothing)."""
    from qgmg.store import Run
    from qgmg.store import fs as sfs

    run = Run.open(uri)
    problems = []
    before = run.verify()
    problems += [f"record without its data: {p}" for p in before.problems]
    run.verify(repair=True)  # a killed writer's data without a record is removed here
    after = run.verify()
    problems += [f"orphan after repair: {p}" for p in after.orphans]
    problems += [f"problem after repair: {p}" for p in after.problems]
    got = digests(uri)
    problems += [
        f"{k}: digest {got.get(k)} != clean {v}" for k, v in clean.items() if got.get(k) != v
    ]
    for table in run.schema.tables:
        spec = run.schema.table(table)
        if "query_id" not in [c.name for c in spec.columns] or not run.shards(table):
            continue
        ids = run.read_table(table, columns=["query_id"]).column("query_id").to_pylist()
        if table != "eval" and len(ids) != len(set(ids)):
            problems.append(f"{table}: a query id appears twice")
    left = [i.path for i in sfs.list_dir(run.fs, sfs.join(run.root, "failures"))]
    problems += [f"failure record left: {p}" for p in left]
    return problems
