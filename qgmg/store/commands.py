"""``qgmg info RUN`` and ``qgmg query RUN ...``: what a run holds, and questions about it."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from qgmg.errors import UsageError

DEFAULT_LIMIT = 50  # rows printed by `qgmg query` unless --limit says otherwise


def register(sub: Any) -> None:
    """Add the ``info`` and ``query`` subcommands."""
    p = sub.add_parser("info", help="what a run holds: rows per table, schema, config, sizes")
    p.add_argument("run", help="run directory or URI")
    p.add_argument("--verify", action="store_true", help="also recompute every shard checksum")
    p.add_argument("--json", action="store_true", help="print the dataset card's facts as JSON")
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

    v = sub.add_parser(
        "view",
        help="a Rerun recording (.rrd) and/or GIF of a stored query or evaluation episode",
        description=(
            "Draw a stored evaluation episode (--method M: the executed states, the capsule, the "
            "goal and the MPPI plan at each replan) or, without --method, a stored query (its "
            "actions replayed from s1 in the simulator). Open the .rrd with `rerun FILE.rrd`."
        ),
    )
    v.add_argument("run", help="run directory or URI")
    v.add_argument("query_id", help="the query, e.g. test-3-17")
    v.add_argument("--method", default=None, help="the evaluation episode of this method")
    v.add_argument("--out", default=None, help="recording to write (default: <episode>.rrd)")
    v.add_argument("--gif", default=None, help="also (or with --out omitted: only) write a GIF")
    v.add_argument(
        "--search",
        default=None,
        help="also (or alone) a PNG of the query's stage-2 search, each candidate's episodes",
    )
    v.add_argument(
        "--threads", type=int, default=None, help="CPU threads to replay a query (sim.threads)"
    )
    v.set_defaults(func=view_command)


def info_command(args: argparse.Namespace) -> int:
    """Print a run's summary; with --verify exit 1 if any shard fails its checksum."""
    from qgmg.store.run import Run

    if args.repair and not args.verify:
        raise UsageError("--repair needs --verify")
    if args.json and args.verify:
        raise UsageError("--json prints the card's facts; run --verify on its own")
    run = Run.open(args.run)
    if not args.verify:
        if args.json:
            from qgmg import card

            print(json.dumps(card.gather(run), indent=2, sort_keys=True))
        else:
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
    """The text of ``qgmg info`` for an open run (``skip``: tables not to read for counts):
    the dataset card's facts (``qgmg.card``), which ``RUN/README.md`` also renders."""
    from qgmg import card

    return card.text(card.gather(run, skip))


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


def view_command(args: argparse.Namespace) -> int:
    """Write the recording (and GIF) of one stored query or evaluation episode."""
    from qgmg import config
    from qgmg.store.run import Run
    from qgmg.viewer import episode_name, view

    if args.threads is not None and args.threads < 1:
        raise UsageError(f"--threads must be >= 1, got {args.threads}")
    for flag, path, ext in (
        ("--out", args.out, ".rrd"),
        ("--gif", args.gif, ".gif"),
        ("--search", args.search, ".png"),
    ):
        if path is not None and not path.endswith(ext):
            raise UsageError(f"{flag} {path!r}: expected a file name ending in {ext}")
    run = Run.open(args.run)
    if args.search is not None:
        print(f"wrote search: {search_picture(run, args.query_id, args.search)}")
        if args.out is None and args.gif is None:
            return 0
    out = args.out
    if out is None and args.gif is None:
        out = episode_name(args.query_id, args.method) + ".rrd"
    threads = args.threads or config.section("sim", run.config.get("sim", {})).threads
    written = view(run, args.query_id, args.method, out=out, gif=args.gif, threads=threads)
    for kind, path in written.items():
        print(f"wrote {kind}: {path}")
    if "rrd" in written:
        print(f"open it with: rerun {written['rrd']}")
    return 0


def search_picture(run: Any, query_id: str, path: str) -> Path:
    """Draw ``query_id``'s stage-2 search (``qgmg.search_view``) from the run's ``stage2`` and
    ``stage2_episodes`` rows."""
    import pyarrow.compute as pc

    from qgmg import config
    from qgmg.search_view import search_figure

    where = pc.field("query_id") == query_id
    rows = run.read_table("stage2", filters=where).to_pylist()
    if not rows:
        raise UsageError(f"{query_id!r}: no stage-2 label in this run (a training query?)")
    episodes = []
    if "stage2_episodes" in run.tables():
        episodes = run.read_table("stage2_episodes", filters=where).to_pylist()
    episodes.sort(key=lambda e: e["episode"])
    eps_tol = config.section("stage2", run.config.get("stage2", {}), source=run.uri).eps_tol
    return search_figure(rows[0], episodes, eps_tol, path)
