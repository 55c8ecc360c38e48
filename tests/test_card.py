"""The dataset card: the facts gathered from a run, RUN/README.md, `qgmg info` (text and
--json), a card rewritten by every finished stage, and a run from someone else rendered safely."""

import hashlib
import json
import os
import re
import time

import pytest
from store_helpers import sample_arrays, sample_rows

from qgmg import config
from qgmg.card import gather, load_snippet, markdown, text, write_card
from qgmg.store import Run

STOPS = ["grace", "grace", "infeasible", "exhausted"]


@pytest.fixture
def run(tmp_path) -> Run:
    """A tiny run with 5 queries (4 train, 1 test, their arrays too), 4 stage-2 rows (3 labels,
    1 infeasible) and a finished stage marker."""
    run = Run.create(str(tmp_path / "run"), config.to_dict(config.preset("tiny")), seed=3)
    rows = sample_rows("queries", 5, run.dims)
    for i, r in enumerate(rows):
        r.update(array_shard="a0", array_index=i, split="train" if i < 4 else "test")
        r.update(query_id=f"{r['split']}-{i}-4", t_window=4)
    arrays = sample_arrays("queries", run.dims, n=5)
    arrays["action_len"][:] = 4
    run.write_arrays("queries", "a0", arrays)
    run.write_rows("queries", "a0", rows)
    stage2 = sample_rows("stage2", 4, run.dims)
    for i, (r, stop) in enumerate(zip(stage2, STOPS, strict=True)):
        r.update(query_id=f"train-{i}-4", stop_reason=stop, feasible=stop != "infeasible")
        r.update(reason=None if r["feasible"] else "no progress")
        run.write_rows("stage2", f"s{i}", [r])
    mark = {"stage": "queries", "complete": True, "planned": 2, "committed": 2, "failed": 0}
    run.write_json("stages/queries.json", {**mark, "finished": 1.8e9, "wall_s": 12.5, "cores": 2})
    return run


def test_the_card_says_what_the_run_holds_and_where_it_came_from(run):
    facts = gather(run)
    assert facts["labels"] == {"feasible": 3, "infeasible": 1}
    rows = {t["name"]: (t["shards"], t["rows"]) for t in facts["tables"]}
    assert rows["queries"] == (1, 5) and rows["stage2"] == (4, 4) and rows["eval"] == (0, 0)
    stops = next(c for c in facts["counts"] if c["column"] == "stop_reason")["values"]
    assert stops == {"grace": 2, "exhausted": 1, "infeasible": 1}  # in the schema's order
    streams = {s["stream"]: (s["trajectories"], s["queries_stored"]) for s in facts["streams"]}
    assert streams == {"train": (1, 4), "validation": (1, 0), "test": (1, 1)}
    canonical = json.dumps(run.config, sort_keys=True, separators=(",", ":"))
    assert facts["config_digest"] == "sha256:" + hashlib.sha256(canonical.encode()).hexdigest()
    (stage,) = facts["stages"]
    assert stage == {
        "stage": "queries",
        "complete": True,
        "planned": 2,
        "committed": 2,
        "failed": 0,
        "wall_s": 12.5,
        "cores": 2,
        "finished": "2027-01-15T08:00:00+00:00",
    }
    units = {c["name"]: c["unit"] for c in facts["columns"]["tables"]["eval"]}
    assert units["final_cost"] == "m" and units["planning_s"] == "s"

    path = write_card(run)
    card = open(path).read()
    assert path == run.path("README.md", mkdir=False)
    assert "**labels:** 3 feasible, 1 infeasible" in card
    assert "| `queries` | 1 | 5 |" in card and "| `stage2` | 4 | 4 |" in card
    assert "stage2 stop reasons: grace 2, exhausted 1, infeasible 1" in card
    assert "| queries | yes | 2/2 | 0 | 12.5 | 2 | 2027-01-15T08:00:00+00:00 |" in card
    assert f"config digest {facts['config_digest']}" in card and "schema version 4" in card
    assert "| `final_cost` | float64 | m |" in card and "| `plans` | float32 |" in card
    assert "\n".join(load_snippet(run.uri)) in card


def test_the_card_lists_every_seed_rule_of_the_one_table(run):
    from qgmg import seeds
    from qgmg.card import md

    card = markdown(gather(run))
    seeds_section = card[card.index("## Seeds and streams") : card.index("## Stages")]
    for rule in seeds.RULES:
        parts = rule.parts_text() if rule.tag is None else f"`{rule.parts_text()}`"
        assert f"| {md(rule.what, 200)} | {parts} |" in seeds_section, rule.what
    assert "| stage 2 candidates of a query" in seeds_section  # the row the card once lacked


def test_the_cards_five_lines_load_the_labels(run):
    code = load_snippet(run.uri)
    assert len(code) == 5
    scope: dict = {}
    exec("\n".join(code[:4]), scope)  # the last line prints the batch's shapes
    batch = scope["batch"]
    assert batch["omega_star"].shape == (3, run.dims["K"])  # the three train labels


def test_qgmg_info_prints_the_cards_facts_and_json(run, capsys):
    from qgmg.cli import main

    assert main(["info", run.uri]) == 0
    out = capsys.readouterr().out
    assert out.rstrip("\n") == text(gather(run))
    assert "stage2.feasible: 3 true / 1 false" in out
    assert "streams   train 1 trajectories (4 queries stored)" in out
    line = [ln for ln in out.splitlines() if ln.startswith("queries ")][-1]  # the stages'
    assert line.split()[1:] == ["yes", "2/2", "0", "12.5", "2", "2027-01-15T08:00:00+00:00"]
    assert main(["info", run.uri, "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == gather(run)
    assert main(["info", run.uri, "--json", "--verify"]) == 2


def test_every_finished_stage_rewrites_the_card(run, monkeypatch):
    from qgmg import pipeline

    def fake_queries(ctx):  # a stage that commits one more query shard and ends
        rows = sample_rows("queries", 1, ctx.run.dims, prefix="x")
        rows[0].update(query_id="test-9-4", split="test", array_shard="a1", array_index=0)
        ctx.run.write_arrays("queries", "a1", sample_arrays("queries", ctx.run.dims, n=1))
        ctx.run.write_rows("queries", "a1", rows)
        return pipeline._finish(ctx, "queries", {"queries": 6}, planned=2)

    monkeypatch.setitem(pipeline.STAGE_FUNCS, "queries", fake_queries)
    ctx = pipeline.Context(cfg=config.preset("tiny"), run=run, log=lambda _msg: None)
    before = time.time()
    pipeline.run_stages(ctx, ["queries"], force=True)
    card = open(run.path("README.md", mkdir=False)).read()
    assert "- **queries:** 1 rows" in card  # the forced rerun withdrew the old shard
    mark = run.read_json("stages/queries.json")
    assert mark["complete"] and mark["wall_s"] >= 0 and mark["finished"] >= before
    assert "cores" in mark  # None without Ray
    assert "| queries | yes | 2/2 | 0 |" in card
    os.remove(run.path("README.md", mkdir=False))  # a run from before the card: written anyway
    pipeline.run_stages(ctx, [])
    assert open(run.path("README.md", mkdir=False)).read() == card


def test_strings_from_someone_elses_run_cannot_inject_markdown_or_escape_the_run(run):
    meta = json.loads(open(run.path("run.json", mkdir=False)).read())
    meta["created"] = "<script>alert(1)</script>\n# owned [click](http://evil)"
    meta["git"] = {"commit": "`x`|![img](http://evil/x.png)", "dirty": True}
    meta["versions"]["qgmg"] = "1.0\n\n```\nimport os"
    open(run.path("run.json", mkdir=False), "w").write(json.dumps(meta))
    run.write_json("stages/stage1.json", {"complete": "yes", "wall_s": "lots", "finished": 1e300})
    before = set(_files(run))
    other = Run.open(run.uri)
    card = markdown(gather(other))
    assert "<script>" not in card and "&lt;script&gt;" in card
    assert "](http" not in card and "\\# owned \\[clic" in card  # escaped, cut short
    assert not re.search(r"(?<!\\)[#!\[\]|`]", card.split("- created ")[1].split("; disk")[0])
    assert not any(line.startswith(("# owned", "import os")) for line in card.splitlines())
    assert card.count("```") == 2  # the load snippet's fence only
    row = next(ln for ln in card.splitlines() if ln.startswith("| stage1 "))
    assert row == "| stage1 | yes | ?/? | ? | ? | ? | ? |"  # no number, shown as unknown
    assert all(len(ln) < 2000 for ln in card.splitlines())
    assert "\n" not in text(gather(other)).splitlines()[2]
    write_card(other)
    assert set(_files(run)) - before == {"README.md"}  # one file, in the run, at a fixed name


def _files(run: Run) -> list[str]:
    root = run.path("run.json", mkdir=False).rsplit("/", 1)[0]
    return [
        os.path.relpath(os.path.join(d, f), root) for d, _, files in os.walk(root) for f in files
    ]
