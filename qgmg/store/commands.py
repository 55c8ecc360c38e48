"""``qgmg info RUN`` and ``qgmg query RUN ...``: what a run holds, and questions about it."""

from __future__ import annotations

import argparse
from typing import Any

from qgmg.errors import UsageError
from qgmg.store.errors import StoreError

DEFAULT_LIMIT = 50  # rows printed by `qgmg query` unless --limit says otherwise


def register(sub: Any) -> None:
    """Add the ``info`` and ``query`` subcommands."""
    p = sub.add_parser("info", help="what a run holds: rows per table, schema, config, sizes")
    p.add_argument("run", help="run directory or URI")
    p.add_argument("--verify", action="store_true", help="also recompute every shard checksum")
    p.add_argument(
        "--repair",
        action="store_true",
        help="with --verify: withdraw the records of bad shards so a restarted job redoes them",
    )
    p.set_defaults(func=info_command)

    q = sub.add_parser(
        "query",
        help="SQL over a run's tables (DuckDB) or a filter over one table (--table)",
        description=(
            "Either SQL over the tables by name, e.g. "
            '"SELECT method, avg(final_cost) FROM eval GROUP BY method" (needs DuckDB, the '
            "[query] extra), or --table T [--where EXPR] [--columns a,b] without DuckDB."
        ),
    )
    q.add_argument("run", help="run directory or URI")
    q.add_argument("sql", nargs="?", default=None, help="SQL; tables are views by name")
    q.add_argument("--table", default=None, help="read this table through pyarrow.dataset")
    q.add_argument(
        "--where", default=None, help="filter, e.g. \"split = 'test' and t_window > 30\""
    )
    q.add_argument("--columns", default=None, help="comma-separated columns to keep")
    q.add_argument("--out", default=None, help="write all rows to FILE.csv or FILE.parquet")
    q.add_argument("--limit", type=int, default=DEFAULT_LIMIT, help="rows to print (0 = all)")
    q.set_defaults(func=query_command)


def info_command(args: argparse.Namespace) -> int:
    """Print a run's summary; with --verify exit 1 if any shard fails its checksum."""
    from qgmg.store.run import Run

    run = Run.open(args.run)
    if not args.verify:
        if args.repair:
            raise UsageError("--repair needs --verify")
        print(info_text(run))
        return 0
    # Verify first: the summary then leaves out (and so never reads) the tables it found bad.
    report = run.verify(repair=args.repair)
    print(info_text(run, skip={p.name for p in report.problems}))
    print(f"\nverify: {report.checked} shards checked, {len(report.problems)} bad")
    for p in report.problems:
        print(f"  BAD {p.kind} {p.name}/{p.shard_id}: {p.reason} ({p.path})")
    for path in report.uncommitted:
        print(f"  withdrawn: {path} (a restarted job will redo it)")
    if report.orphans:
        print(f"  {len(report.orphans)} unreferenced data entries (killed writers or replaced):")
        for path in report.orphans:
            print(f"    {path}")
    return 0 if report.ok else 1


def info_text(run: Any, skip: set[str] = frozenset()) -> str:
    """The text of ``qgmg info`` for an open run (``skip``: tables not to read for counts)."""
    meta = run.meta
    git = meta.get("git") or {}
    commit = git.get("commit", "unknown")[:12] + (" (dirty)" if git.get("dirty") else "")
    versions = ", ".join(f"{k} {v}" for k, v in sorted(meta.get("versions", {}).items()))
    dims = ", ".join(f"{d.name}={run.dims[d.name]} ({d.config_key})" for d in run.schema.dims)
    lines = [
        f"run       {run.uri}",
        f"schema    v{meta['schema_version']} ({meta.get('schema_digest', '?')[:19]})",
        f"created   {meta.get('created', '?')}  git {commit}",
        f"config    preset={run.config.get('preset', '?')}  seed={run.seed}  {dims}",
        f"sections  {', '.join(k for k, v in run.config.items() if isinstance(v, dict))}",
        f"versions  {versions}",
        f"disk      {_size(run.disk_usage())}",
        "",
    ]
    unreadable: list[str] = []

    def line(name: str, kind: str) -> tuple:
        try:
            shards = run.shards(name, kind)
        except StoreError as e:  # a corrupt record: say so, and show the rest
            unreadable.append(str(e))
            return (name, "?", "?", "?")
        return (name, len(shards), sum(s.rows for s in shards), _size(sum(s.bytes for s in shards)))

    rows = [("table", "shards", "rows", "bytes")]
    rows += [line(name, "table") for name in run.tables()]
    rows.append(("", "", "", ""))
    rows.append(("array group", "shards", "samples", "bytes"))
    rows += [line(name, "arrays") for name in run.groups()]
    widths = [max(len(str(r[i])) for r in rows) for i in range(4)]
    for r in rows:
        cells = [str(r[0]).ljust(widths[0])] + [
            str(c).rjust(w) for c, w in zip(r[1:], widths[1:], strict=True)
        ]
        lines.append("  ".join(cells).rstrip())
    lines += [f"unreadable: {msg}" for msg in unreadable]
    flags, kinds = _column_counts(run, skip) if not unreadable else ([], [])
    if flags or kinds:
        lines.append("")
    if flags:
        lines.append("flags     " + "; ".join(flags))
    lines += kinds
    return "\n".join(lines)


def _enumerated(spec: Any) -> dict[str, tuple]:
    """The columns of a table spec whose values come from a declared list, with that list."""
    return {
        c.name: chk.allowed
        for c in spec.columns
        for chk in c.checks
        if chk.allowed and chk.path == () and c.type_text == "string"
    }


def _column_counts(run: Any, skip: set[str]) -> tuple[list[str], list[str]]:
    """Counts of every boolean and every enumerated column with rows, one read per table:
    ``table.column: N true / M false`` (e.g. stage 2's ``feasible``: how many queries are
    labels; the evaluation's ``planned_alone``), and a line per enumerated column in the order
    the schema lists its values, those that occur (``stage2 stop reasons: grace 87, ...``,
    ``queries splits: train 196, test 100``)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    flags, kinds = [], []
    for name in run.tables():
        spec = run.schema.table(name)
        bools = [c.name for c in spec.columns if pa.types.is_boolean(c.arrow_type)]
        enums = _enumerated(spec)
        if not (bools or enums) or not run.rows(name):
            continue
        if name in skip:
            flags.append(f"{name}: not counted (a bad shard)")
            continue
        try:
            table = run.read_table(name, columns=bools + list(enums))
        except StoreError as e:  # a bad shard: verify names it; the counts are left out
            flags.append(f"{name}: not counted ({e})")
            continue
        for c in bools:
            true = int(pc.sum(table.column(c)).as_py() or 0)
            flags.append(f"{name}.{c}: {true} true / {table.num_rows - true} false")
        for c, allowed in enums.items():
            counts = {v["values"]: v["counts"] for v in pc.value_counts(table[c]).to_pylist()}
            listed = ", ".join(f"{v} {counts[v]}" for v in allowed if v in counts)
            kinds.append(f"{name} {c.replace('_', ' ')}s: {listed}")
    return flags, kinds


def query_command(args: argparse.Namespace) -> int:
    """Run SQL (DuckDB) or a --table/--where/--columns read, and print or save the result."""
    from qgmg.store.run import Run
    from qgmg.store.show import format_table, write_output

    if (args.sql is None) == (args.table is None):
        raise UsageError("give either SQL or --table (not both, not neither)")
    if args.sql is not None and (args.where or args.columns):
        raise UsageError("--where and --columns go with --table; put them in the SQL instead")
    if args.limit < 0:
        raise UsageError(f"--limit must be >= 0, got {args.limit}")
    run = Run.open(args.run)
    if args.sql is not None:
        table = sql_query(run, args.sql)
    else:
        columns = (
            [c.strip() for c in args.columns.split(",") if c.strip()] if args.columns else None
        )
        table = run.read_table(args.table, filters=args.where, columns=columns)
    if args.out:
        write_output(table, args.out)
        print(f"wrote {table.num_rows} rows to {args.out}")
    else:
        print(format_table(table, limit=args.limit or None))
    return 0


def sql_query(run: Any, sql: str):
    """The result of ``sql`` over every table of ``run`` (each a DuckDB view by name)."""
    try:
        import duckdb
    except ImportError:
        raise UsageError(
            "SQL queries need DuckDB: pip install 'qgmg[query]' "
            "(or use --table T --where EXPR --columns a,b, which does not)"
        ) from None
    # Registered datasets are scanned in-process; the SQL itself may not touch other files.
    con = duckdb.connect(config={"enable_external_access": False})
    try:
        for name in run.tables():
            con.register(name, run.dataset(name))
        try:
            rel = con.sql(sql)
        except duckdb.Error as e:
            raise UsageError(f"query failed: {e}\n(tables: {', '.join(run.tables())})") from None
        if rel is None:
            raise UsageError("the SQL returned no result; qgmg query answers SELECT statements")
        return rel.to_arrow_table()
    finally:
        con.close()


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"
