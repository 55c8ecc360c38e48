"""The dataset card: what a run holds, where it came from and how to load it.

``gather`` collects the facts from a run (rows per table, labels and stop reasons, schema, preset
and config digest, code version, seeds and streams, time and cores per stage, the columns with
their units); ``markdown`` renders them as the run's ``README.md`` (every finished pipeline stage
rewrites it: ``write_card``) and ``text`` as ``qgmg info``. A run folder may come from someone
else, so every string read from it is cut short and escaped before it is rendered, and the card
is written only to the fixed name ``README.md`` inside the run.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import html
import json
import re
from typing import Any

from qgmg import seeds
from qgmg.store.errors import StoreError

CARD_FILE = "README.md"
TEXT_LIMIT = 160  # characters of any one string from the run that a card prints
_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f\u2028\u2029]")
_MD_SPECIAL = re.compile(r"([\\`*_\[\]#!|~])")
STREAM_KEYS = {
    "train": "n_train_trajectories",
    "validation": "n_val_trajectories",
    "test": "n_test_trajectories",
}


def clean(value: Any, limit: int = TEXT_LIMIT) -> str:
    """``value`` as one line of at most ``limit`` characters, control characters as spaces."""
    text = _CONTROL.sub(" ", str(value))
    return text if len(text) <= limit else text[: limit - 1] + "…"


def md(value: Any, limit: int = TEXT_LIMIT) -> str:
    """``value`` safe to print in Markdown: one line, cut short, HTML and Markdown escaped (so
    a string from the run can make no link, image, heading, table cell or HTML)."""
    return _MD_SPECIAL.sub(r"\\\1", html.escape(clean(value, limit), quote=False))


def config_digest(config: dict[str, Any]) -> str:
    """sha256 of the resolved config as canonical JSON (two runs of one config share it)."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"), default=str)
    return "sha256:" + hashlib.sha256(text.encode()).hexdigest()


# --------------------------------------------------------------------------------------------
# the facts
# --------------------------------------------------------------------------------------------


def gather(run: Any, skip: set[str] = frozenset()) -> dict[str, Any]:
    """Every fact the card and ``qgmg info`` print, as plain JSON data (``skip``: tables not to
    read for counts, e.g. those ``verify`` found bad)."""
    meta = run.meta
    git = meta.get("git") if isinstance(meta.get("git"), dict) else {}
    versions = meta.get("versions") if isinstance(meta.get("versions"), dict) else {}
    facts: dict[str, Any] = {
        "run": run.uri,
        "schema": {"version": run.version, "digest": meta.get("schema_digest")},
        "created": meta.get("created"),
        "git": {"commit": git.get("commit"), "dirty": bool(git.get("dirty"))},
        "code_version": versions.get("qgmg"),
        "versions": dict(sorted(versions.items())),
        "preset": run.config.get("preset"),
        "seed": run.seed,
        "config_digest": config_digest(run.config),
        "dims": [
            {"name": d.name, "size": run.dims[d.name], "config": d.config_key}
            for d in run.schema.dims
        ],
        "sections": sorted(k for k, v in run.config.items() if isinstance(v, dict)),
        "disk_bytes": run.disk_usage(),
    }
    unreadable: list[str] = []
    facts["tables"] = [_shard_line(run, n, "table", unreadable) for n in run.tables()]
    facts["groups"] = [_shard_line(run, n, "arrays", unreadable) for n in run.groups()]
    facts["unreadable"] = unreadable
    flags, counts = _column_counts(run, skip) if not unreadable else ([], [])
    facts["flags"], facts["counts"] = flags, counts
    feasible = next(
        (f for f in flags if f.get("table") == "stage2" and f.get("column") == "feasible"), None
    )
    facts["labels"] = (
        {"feasible": feasible["true"], "infeasible": feasible["false"]} if feasible else None
    )
    facts["streams"] = _streams(run.config, counts)
    facts["stages"] = _stages(run)
    facts["columns"] = _columns(run)
    facts["stats"] = _exists(run, "stats.json")
    return facts


def _exists(run: Any, name: str) -> bool:
    try:
        return run.exists(name)
    except StoreError:
        return False


def _shard_line(run: Any, name: str, kind: str, unreadable: list[str]) -> dict[str, Any]:
    try:
        shards = run.shards(name, kind)
    except StoreError as e:  # a corrupt record: say so, and show the rest
        unreadable.append(str(e))
        return {"name": name, "shards": None, "rows": None, "bytes": None}
    return {
        "name": name,
        "shards": len(shards),
        "rows": sum(s.rows for s in shards),
        "bytes": sum(s.bytes for s in shards),
    }


def _enumerated(spec: Any) -> dict[str, tuple]:
    """The columns of a table spec whose values come from a declared list, with that list."""
    return {
        c.name: chk.allowed
        for c in spec.columns
        for chk in c.checks
        if chk.allowed and chk.path == () and c.type_text == "string"
    }


def _column_counts(run: Any, skip: set[str]) -> tuple[list[dict], list[dict]]:
    """Counts of every boolean and every enumerated column with rows, one read per table:
    true/false per boolean (stage 2's ``feasible``: how many queries are labels) and the count
    of each value an enumerated column takes, in the order the schema lists them (stage 2's
    stop reasons, the queries' splits); a table that cannot be read is noted instead."""
    import pyarrow as pa
    import pyarrow.compute as pc

    flags: list[dict] = []
    counts: list[dict] = []
    for name in run.tables():
        spec = run.schema.table(name)
        bools = [c.name for c in spec.columns if pa.types.is_boolean(c.arrow_type)]
        enums = _enumerated(spec)
        if not (bools or enums) or not run.rows(name):
            continue
        if name in skip:
            flags.append({"table": name, "note": "not counted (a bad shard)"})
            continue
        try:
            table = run.read_table(name, columns=bools + list(enums))
        except StoreError as e:  # a bad shard: verify names it; the counts are left out
            flags.append({"table": name, "note": f"not counted ({e})"})
            continue
        for c in bools:
            true = int(pc.sum(table.column(c)).as_py() or 0)
            flags.append({"table": name, "column": c, "true": true, "false": table.num_rows - true})
        for c, allowed in enums.items():
            seen = {v["values"]: v["counts"] for v in pc.value_counts(table[c]).to_pylist()}
            values = {v: int(seen[v]) for v in allowed if v in seen}
            counts.append({"table": name, "column": c, "values": values})
    return flags, counts


def _streams(config: dict[str, Any], counts: list[dict]) -> list[dict[str, Any]]:
    """Per seed stream: trajectories in the config and queries stored (by ``split``)."""
    q = config.get("queries") if isinstance(config.get("queries"), dict) else {}
    split = next(
        (c["values"] for c in counts if c["table"] == "queries" and c["column"] == "split"), {}
    )
    return [
        {"stream": s, "trajectories": q.get(key), "queries_stored": int(split.get(s, 0))}
        for s, key in STREAM_KEYS.items()
    ]


def _number(value: Any) -> float | None:
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None


_MARK_NUMBERS = ("planned", "committed", "failed", "wall_s", "cores")  # a marker's figures


def _stages(run: Any) -> list[dict[str, Any]]:
    """How each pipeline stage last ended (``stages/<stage>.json``), in pipeline order."""
    from qgmg.resume import STAGES

    out = []
    for stage in STAGES:
        name = f"stages/{stage}.json"
        try:
            mark = run.read_json(name) if run.exists(name) else None
        except StoreError:
            mark = {"unreadable": True}
        if not isinstance(mark, dict):
            continue
        finished = _number(mark.get("finished"))
        out.append(
            {
                "stage": stage,
                "complete": bool(mark.get("complete")),
                **{k: _number(mark.get(k)) for k in _MARK_NUMBERS},
                "finished": _iso(finished) if finished is not None else None,
            }
        )
    return out


def _iso(t: float) -> str | None:
    try:
        return _dt.datetime.fromtimestamp(t, _dt.timezone.utc).isoformat(timespec="seconds")
    except (OverflowError, OSError, ValueError):
        return None


def _columns(run: Any) -> dict[str, Any]:
    """The run's tables' columns and array groups' arrays with types, units and meanings."""
    tables = {
        name: [
            {
                "name": c.name,
                "type": c.type_text,
                "unit": c.unit,
                "nullable": c.nullable,
                "description": c.description,
            }
            for c in run.schema.table(name).columns
        ]
        for name in run.tables()
    }
    groups = {
        name: [
            {
                "name": a.name,
                "dtype": a.dtype,
                "shape": "(" + ", ".join(str(d) for d in a.shape) + ")",
                "unit": a.unit,
                "description": a.description,
            }
            for a in run.schema.group(name).arrays
        ]
        for name in run.groups()
    }
    return {"tables": tables, "arrays": groups}


# --------------------------------------------------------------------------------------------
# rendering
# --------------------------------------------------------------------------------------------


def size_text(n: int | None) -> str:
    """Bytes as ``12 B``, ``3.4 KiB`` ... ``1.2 GiB`` (``?`` if unknown)."""
    if n is None:
        return "?"
    x = float(n)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if x < 1024 or unit == "GiB":
            return f"{int(x)} {unit}" if unit == "B" else f"{x:.1f} {unit}"
        x /= 1024
    return f"{x:.1f} GiB"


def _git_text(facts: dict[str, Any]) -> str:
    commit = clean(facts["git"].get("commit") or "unknown", 40)[:12]
    return commit + (" (dirty)" if facts["git"].get("dirty") else "")


def _flag_text(f: dict[str, Any]) -> str:
    if "note" in f:
        return f"{clean(f['table'])}: {clean(f['note'], 400)}"
    return f"{f['table']}.{f['column']}: {f['true']} true / {f['false']} false"


def _stage_cells(s: dict[str, Any]) -> list[str]:
    def num(v: float | None, fmt: str = "{:.0f}") -> str:
        return "?" if v is None else fmt.format(v)

    return [
        s["stage"],
        "yes" if s["complete"] else "no",
        f"{num(s['committed'])}/{num(s['planned'])}",
        num(s["failed"]),
        num(s["wall_s"], "{:.1f}"),
        num(s["cores"]),
        s["finished"] or "?",
    ]


def text(facts: dict[str, Any]) -> str:
    """The text of ``qgmg info``: the card's facts, one screen (columns are in README.md)."""
    versions = ", ".join(f"{clean(k, 40)} {clean(v, 40)}" for k, v in facts["versions"].items())
    dims = ", ".join(f"{d['name']}={d['size']} ({d['config']})" for d in facts["dims"])
    schema = facts["schema"]
    lines = [
        f"run       {clean(facts['run'], 400)}",
        f"schema    v{schema['version']} ({clean(schema['digest'] or '?')[:19]})",
        f"created   {clean(facts['created'] or '?', 40)}  git {_git_text(facts)}",
        f"config    preset={clean(facts['preset'] or '?', 40)}  seed={facts['seed']}  {dims}",
        f"digest    config {facts['config_digest'][:19]}",
        f"sections  {', '.join(clean(s, 40) for s in facts['sections'])}",
        f"versions  {versions}",
        f"disk      {size_text(facts['disk_bytes'])}",
        "",
    ]
    rows: list[tuple] = [("table", "shards", "rows", "bytes")]
    rows += [_shard_row(t) for t in facts["tables"]]
    rows.append(("", "", "", ""))
    rows.append(("array group", "shards", "samples", "bytes"))
    rows += [_shard_row(g) for g in facts["groups"]]
    lines += _aligned(rows)
    lines += [f"unreadable: {clean(msg, 400)}" for msg in facts["unreadable"]]
    if facts["flags"] or facts["counts"]:
        lines.append("")
    if facts["flags"]:
        lines.append("flags     " + "; ".join(_flag_text(f) for f in facts["flags"]))
    for c in facts["counts"]:
        listed = ", ".join(f"{clean(v, 40)} {n}" for v, n in c["values"].items())
        lines.append(f"{c['table']} {c['column'].replace('_', ' ')}s: {listed}")
    streams = "; ".join(
        f"{s['stream']} {s['trajectories'] if s['trajectories'] is not None else '?'} "
        f"trajectories ({s['queries_stored']} queries stored)"
        for s in facts["streams"]
    )
    lines += ["", f"streams   {streams}"]
    if facts["stages"]:
        lines.append("")
        head = ("stage", "complete", "items", "failed", "wall s", "cores", "finished (UTC)")
        lines += _aligned([head] + [tuple(_stage_cells(s)) for s in facts["stages"]])
    return "\n".join(lines)


def _shard_row(t: dict[str, Any]) -> tuple:
    if t["shards"] is None:
        return (t["name"], "?", "?", "?")
    return (t["name"], t["shards"], t["rows"], size_text(t["bytes"]))


def _aligned(rows: list[tuple]) -> list[str]:
    """Rows as text columns: the first left-aligned, the others right-aligned."""
    widths = [max(len(str(r[i])) for r in rows) for i in range(len(rows[0]))]
    out = []
    for r in rows:
        cells = [str(r[0]).ljust(widths[0])] + [
            str(c).rjust(w) for c, w in zip(r[1:], widths[1:], strict=True)
        ]
        out.append("  ".join(cells).rstrip())
    return out


def _md_table(head: list[str], rows: list[list[Any]]) -> list[str]:
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return lines


def load_snippet(uri: str) -> list[str]:
    """Five lines of Python that load the run's labels for training (the run's URI quoted as
    a Python string, so it can end no code block)."""
    quoted = json.dumps(clean(uri, 400))  # a JSON string is a Python string literal
    return [
        "from torch.utils.data import DataLoader",
        "from qgmg.data import InteractionDataset, LabelDataset, QueryDataset",
        f'labels = LabelDataset({quoted}, split="train", feasible_only=True)  # s1, sG, ω*, costs',
        "batch = next(iter(DataLoader(labels, batch_size=16, shuffle=True)))",
        "print({k: tuple(v.shape) for k, v in batch.items()})  # e.g. omega_star: (16, K)",
    ]


def markdown(facts: dict[str, Any]) -> str:
    """The dataset card, ``RUN/README.md``."""
    schema = facts["schema"]
    rows_of = {t["name"]: t["rows"] for t in facts["tables"]}
    labels = facts["labels"]
    dims = ", ".join(f"{d['name']}={d['size']} ({d['config']})" for d in facts["dims"])
    lines = [
        f"# qgmg dataset — preset {md(facts['preset'] or '?', 40)}, seed {facts['seed']}",
        "",
        "Planning-query-guided model resolutions (qgmg): random push interactions of a "
        "procedural tree for dynamics training, planning queries (s1, sG and the actions "
        "between), and for each training query the most simplified model resolution ω* that "
        "closed-loop MPC still solves it with (stage 2).",
        "",
        f"- **queries:** {rows_of.get('queries') or 0} rows"
        + (
            f"; **labels:** {labels['feasible']} feasible, {labels['infeasible']} infeasible"
            if labels
            else "; no stage-2 labels yet"
        ),
        f"- **evaluation:** {rows_of.get('eval') or 0} rows (one per held-out query and method)",
        f"- **statistics:** {'`stats.json`' if facts['stats'] else 'none yet'} (`qgmg.data.stats`)",
        "",
        "## Load it",
        "",
        "```python",
        *load_snippet(facts["run"]),
        "```",
        "",
        "`InteractionDataset(run, split=...)` gives dynamics samples and `QueryDataset(run, "
        'split=...)` the queries; every table is Parquet (`qgmg query RUN "SQL"`, DuckDB, '
        "polars and Hugging Face `datasets` read it) and every array group Zarr v3.",
        "",
        "## What it holds",
        "",
    ]
    for kind, counted, key in (("table", "rows", "tables"), ("array group", "samples", "groups")):
        rows = [
            [f"`{t['name']}`", _q(t["shards"]), _q(t["rows"]), size_text(t["bytes"])]
            for t in facts[key]
        ]
        lines += [*_md_table([kind, "shards", counted, "bytes"], rows), ""]
    for msg in facts["unreadable"]:
        lines.append(f"- unreadable: {md(msg, 400)}")
    for f in facts["flags"]:
        lines.append(f"- {md(_flag_text(f), 400)}")
    for c in facts["counts"]:
        listed = ", ".join(f"{md(v, 40)} {n}" for v, n in c["values"].items())
        lines.append(f"- {c['table']} {md(c['column'].replace('_', ' '))}s: {listed}")
    lines += [
        "",
        "## Provenance",
        "",
        f"- schema version {schema['version']} (`data_schema/v{schema['version']}`), digest "
        f"{md(schema['digest'] or '?', 80)}",
        f"- preset {md(facts['preset'] or '?', 40)}, config digest {facts['config_digest']} "
        f"(sections: {', '.join(md(s, 40) for s in facts['sections'])})",
        f"- dims: {dims}",
        f"- code: qgmg {md(facts['code_version'] or '?', 40)}, git {md(_git_text(facts), 60)}",
        "- packages: "
        + ", ".join(f"{md(k, 40)} {md(v, 40)}" for k, v in facts["versions"].items()),
        f"- created {md(facts['created'] or '?', 40)}; disk {size_text(facts['disk_bytes'])}",
        "",
        "## Seeds and streams",
        "",
        f"Run seed {facts['seed']}. Every random thing of an item draws from "
        "`qgmg.seeds.derive(seed, *parts)` of the run seed and the item's id, and the trainers "
        "from the run seed itself (the table is `qgmg.seeds.RULES`), so a rerun recomputes it "
        "exactly. Queries "
        "come from three streams of trajectories with seeds of their own; the validation stream "
        "is for tuning and normally not stored.",
        "",
    ]
    lines += _md_table(
        ["stream", "trajectories (config)", "queries stored"],
        [[s["stream"], _q(s["trajectories"]), s["queries_stored"]] for s in facts["streams"]],
    )
    lines.append("")
    rules = [[md(r.what, 200), _seed_parts(r)] for r in seeds.RULES]
    lines += _md_table(["what", "seed parts"], rules)
    lines += ["", "## Stages", ""]
    if facts["stages"]:
        head = ["stage", "complete", "items done/planned", "failed", "wall s", "cores", "finished"]
        lines += _md_table(head, [[md(c) for c in _stage_cells(s)] for s in facts["stages"]])
    else:
        lines.append("No stage has finished yet.")
    lines += ["", "## Columns", ""]
    for kind, key, head, row in _COLUMN_SECTIONS:
        for name, entries in facts["columns"][key].items():
            lines += [f"### {kind} `{name}`", "", *_md_table(head, [row(e) for e in entries]), ""]
    lines.append("Units are SI (m, s, m/s); a step is one control step of `sim.dt` seconds.")
    return "\n".join(lines) + "\n"


def _seed_parts(rule: seeds.SeedRule) -> str:
    """A seed rule's parts as code, or in words where the seed is the run seed itself."""
    return rule.parts_text() if rule.tag is None else f"`{rule.parts_text()}`"


def _column_cells(c: dict[str, Any]) -> list[str]:
    kind = md(c["type"] + (", nullable" if c["nullable"] else ""), 80)
    return [f"`{c['name']}`", kind, md(c["unit"] or "", 20), md(c["description"], 600)]


def _array_cells(a: dict[str, Any]) -> list[str]:
    unit, meaning = md(a["unit"] or "", 20), md(a["description"], 600)
    return [f"`{a['name']}`", a["dtype"], md(a["shape"], 60), unit, meaning]


# The card's "Columns" sections: (heading, facts key, table head, one entry's cells).
_COLUMN_SECTIONS = (
    ("table", "tables", ["column", "type", "unit", "meaning"], _column_cells),
    ("array group", "arrays", ["array", "dtype", "shape", "unit", "meaning"], _array_cells),
)


def _q(v: Any) -> str:
    return "?" if v is None else str(v)


def write_card(run: Any) -> str:
    """(Re)write the run's ``README.md`` from what it holds now; returns its path."""
    return run.write_bytes(CARD_FILE, markdown(gather(run)).encode())
