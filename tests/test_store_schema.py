"""The declared schema, bad input refused by name (validate, where), and older schema versions."""

from __future__ import annotations

import json
import os

import numpy as np
import pyarrow as pa
import pytest
from store_helpers import (
    SCHEMA,
    new_run,
    old_run,
    sample_arrays,
    sample_rows,
    stage2_row,
    store_cli,
)

from qgmg.records import labels_view
from qgmg.store import SCHEMA_VERSION, Run, StoreError, load_schema
from qgmg.store.schema import SchemaError, parse_type, schema_dir
from qgmg.store.where import WhereError, parse_where


@pytest.fixture
def run(tmp_path) -> Run:
    return new_run(tmp_path)


@pytest.fixture
def cli(monkeypatch):
    return store_cli(monkeypatch)


def test_schema_declares_every_table_and_group_with_version():
    assert SCHEMA.version == SCHEMA_VERSION == 4
    assert list(SCHEMA.tables) == [
        "queries",
        "stage1",
        "stage2",
        "stage2_episodes",
        "eval",
        "interactions",
    ]
    assert list(SCHEMA.groups) == ["interactions", "queries", "trajectories"]
    for spec in SCHEMA.tables.values():
        meta = spec.arrow_schema().metadata
        assert meta[b"qgmg.schema_version"] == b"4"
    omega = SCHEMA.table("stage2").column("omega_star")
    assert omega.arrow_type == pa.list_(pa.int8())
    assert omega.checks[0].length == "K" and omega.checks[0].allowed == (0, 1)
    history = SCHEMA.table("stage2").column("history")
    assert history.checks[0].path == ("[]", "omega")


def test_readme_describes_every_column_and_array():
    readme = (schema_dir().parent / "README.md").read_text()
    for spec in SCHEMA.tables.values():
        for c in spec.columns:
            assert f"`{c.name}`" in readme, f"README lacks column {spec.name}.{c.name}"
    for spec in SCHEMA.groups.values():
        for a in spec.arrays:
            assert f"`{a.name}`" in readme, f"README lacks array {spec.name}/{a.name}"


def test_type_strings_parse_and_reject_garbage():
    t, checks = parse_type("list<struct<a: int8, b: list<float64>>>")
    assert t == pa.list_(pa.struct([("a", pa.int8()), ("b", pa.list_(pa.float64()))]))
    assert checks == []
    for bad in ("list<int8", "lst<int8>", "struct<a int8>", "int8 int8", "struct<A: int8>"):
        with pytest.raises(SchemaError):
            parse_type(bad)


def test_schema_with_another_version_is_refused(tmp_path):
    d = tmp_path / "v4"
    (d / "tables").mkdir(parents=True)
    index = json.loads((schema_dir() / "index.json").read_text())
    index["schema_version"] = 5
    (d / "index.json").write_text(json.dumps(index))
    with pytest.raises(SchemaError, match="index.json: schema_version 5, expected 4"):
        load_schema(d)
    with pytest.raises(SchemaError, match="schema_version 5: this qgmg reads 1, 2, 3, 4"):
        load_schema(version=5)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"omega_star": [1] * 7}, r"column 'omega_star'.*7 values, expected K=8"),
        ({"omega_star": [1] * 7 + [2]}, r"column 'omega_star'.*value 2 not in \[0, 1\]"),
        (
            {"history": [{**stage2_row(8)["history"][0], "omega": [0] * 9}]},
            r"history\[\]\.omega.*9 values, expected K=8",
        ),
        ({"c_star": "cheap"}, r"column 'c_star'"),
        ({"n_mpc": 1.5}, r"column 'n_mpc': expected int32, got double"),
        ({"n_mpc": 300.0}, r"column 'n_mpc'"),
        ({"query_id": None}, r"column 'query_id': null at row 0"),
        ({"history": [{"omega": [1] * 8, "cost": 0.1}]}, r"column 'history\[\]'.*struct fields"),
        ({"surprise": 1}, r"unknown columns \['surprise'\]"),
        ({"stop_reason": "tired"}, r"stop_reason.*value 'tired' not in"),
    ],
)
def test_bad_rows_are_refused_naming_the_column(run, change, message):
    good = stage2_row(8, c_star=0.5)
    rec = run.write_rows("stage2", "q0", [good])
    before = open(run.path(rec.path), "rb").read()
    with pytest.raises(StoreError, match=message):
        run.write_rows("stage2", "q0", [stage2_row(8, **change)])
    assert open(run.path(rec.path), "rb").read() == before
    assert run.read_table("stage2").to_pylist() == [good]
    assert not [p for p in os.listdir(os.path.join(run.root, "stage2")) if p.startswith(".tmp")]


def test_missing_column_and_wrong_table_dtype_are_refused(run):
    row = stage2_row(8)
    del row["c_star"]
    with pytest.raises(StoreError, match=r"missing columns \['c_star'\]"):
        run.write_rows("stage2", "q0", [row])
    table = pa.Table.from_pylist([stage2_row(8)])
    table = table.set_column(2, "c_star", pa.array(["0.1"]))
    with pytest.raises(StoreError, match="column 'c_star': expected double, got string"):
        run.write_rows("stage2", "q0", table)
    with pytest.raises(StoreError, match="split.*value 'val' not in"):
        rows = sample_rows("queries", 1, run.dims)
        rows[0]["split"] = "val"
        run.write_rows("queries", "q0", rows)
    assert run.committed("stage2") == set() and run.committed("queries", "table") == set()


def test_bad_arrays_are_refused(run):
    good = sample_arrays("interactions", run.dims)
    cases = [
        ({k: v for k, v in good.items() if k != "actions"}, "missing array 'actions'"),
        ({**good, "extra": good["particles"]}, r"unknown arrays \['extra'\]"),
        ({**good, "omega": np.ones((3, 4, 9), np.int8)}, r"'omega'.*size 9, expected K = 8"),
        ({**good, "omega": np.full((3, 4, 8), 3, np.int8)}, r"'omega': value 3 not in"),
        ({**good, "pos": good["pos"][:, :, :2]}, r"'pos'.*axis 2 has size 2, expected M = 5"),
        ({**good, "particles": good["particles"].astype(float)}, r"'particles': dtype float64"),
        ({**good, "ee_pos": good["ee_pos"][None]}, r"'ee_pos': shape .* has 4 dims"),
    ]
    for arrays, message in cases:
        with pytest.raises(StoreError, match=message):
            run.write_arrays("interactions", "a0", arrays)
    assert run.committed("interactions", "arrays") == set()
    ok = {**good, "omega": good["omega"].astype(np.int64), "pos": good["pos"].astype(float)}
    run.write_arrays("interactions", "a0", ok)
    back = run.read_arrays("interactions", "a0")
    assert back["omega"].dtype == np.int8 and back["pos"].dtype == np.float32


def test_unknown_names_and_bad_ids_are_refused(run):
    with pytest.raises(StoreError, match="unknown table 'nope'; tables are: queries"):
        run.read_table("nope")
    with pytest.raises(StoreError, match="unknown array group 'nope'"):
        run.write_arrays("nope", "a", {})
    with pytest.raises(StoreError, match="unknown table or array group 'nope'"):
        run.committed("nope")
    with pytest.raises(StoreError, match="has no column 'nope'"):
        run.read_table("eval", columns=["nope"])
    for bad in ("../x", "a/b", "", ".hidden"):
        with pytest.raises(ValueError, match="bad shard id"):
            run.write_rows("eval", bad, sample_rows("eval", 1, run.dims))
    for bad in ("../x", "/abs", "manifest/x.json", "run.json", "eval/s0.parquet"):
        with pytest.raises(StoreError, match="bad run path"):
            run.write_json(bad, {})


def test_where_parser_matches_python_and_evaluates_nothing():
    table = pa.table({"a": [1, 2, 3, None], "s": ["x", "y", "z", "x"], "f": [0.5, 1.5, 2.5, 3.5]})
    cases = {
        "a > 1 and s != 'z'": [1],
        "a = 1 or f >= 2.5": [0, 2, 3],
        "not (a in (1, 2))": [2],
        "s not in ('x')": [1, 2],
        "a is null": [3],
        'a is not null and (s = "y" or f < 1)': [0, 1],
        "F > 1 OR s = 'x'": None,
    }
    for text, rows in cases.items():
        if rows is None:
            with pytest.raises(WhereError, match="unknown column 'F'"):
                parse_where(text, table.column_names)
            continue
        mask = table.filter(parse_where(text, table.column_names))
        idx = table.append_column("i", pa.array(range(4))).filter(
            parse_where(text, table.column_names)
        )
        assert idx.column("i").to_pylist() == rows, text
        assert mask.num_rows == len(rows)
    for bad in ("__import__('os').system('true')", "a >", "a = 1 and", "a == b", "(a = 1", "a ; 1"):
        with pytest.raises(WhereError):
            parse_where(bad, ["a", "b"])


@pytest.fixture
def v1_run(tmp_path) -> Run:
    return old_run(tmp_path, "run_v1")


def test_a_v1_run_reads_with_its_own_schema(v1_run, cli, capsys):
    from qgmg.evaluate import shared_episodes

    assert v1_run.version == 1 and v1_run.read_only and v1_run.verify().ok
    eval_rows = v1_run.read_table("eval").to_pylist()
    assert "episode" not in eval_rows[0] and len(eval_rows) == 2  # v1 rows, as they were
    assert shared_episodes(eval_rows) == {"minimal": "full"}  # named by traj_shard in v1
    stage2 = v1_run.read_table("stage2")
    assert "feasible" not in stage2.column_names
    assert labels_view(v1_run).num_rows == stage2.num_rows  # every v1 row is a label
    assert v1_run.read_arrays("queries", "a0")["s1_pos"].shape[0] == 2
    assert cli(["info", v1_run.uri, "--verify"]) == 0
    assert "schema    v1" in capsys.readouterr().out
    assert cli(["query", v1_run.uri, "SELECT count(*) AS n FROM eval"]) == 0


def test_a_v1_run_is_never_written(v1_run):
    with pytest.raises(StoreError, match=r"schema v1, which this qgmg reads but does not write"):
        v1_run.write_rows("stage1", "s9", sample_rows("stage1", 1, v1_run.dims))
    with pytest.raises(StoreError, match="does not write"):
        v1_run.clear("eval")
    with pytest.raises(StoreError, match="does not write"):
        Run.create(v1_run.uri, v1_run.config, seed=v1_run.seed)  # no resuming into it either
    assert v1_run.committed("eval") == {"s0"}


@pytest.fixture
def v2_run(tmp_path) -> Run:
    return old_run(tmp_path, "run_v2")


def test_a_v2_run_reads_with_its_own_schema(v2_run, cli, capsys):
    assert v2_run.version == 2 and v2_run.read_only and v2_run.verify().ok
    stage2 = v2_run.read_table("stage2")
    assert "stop_reason" not in stage2.column_names and "feasible" in stage2.column_names
    assert stage2.column("feasible").to_pylist() == [True, False]
    view = labels_view(v2_run)  # the feasible rows only, as v2 wrote them
    assert view.column("query_id").to_pylist() == ["q0"]
    assert view.column("omega_star").to_pylist() == [[0, 1, 0, 0, 1, 1, 0, 0]]
    assert set(v2_run.read_table("queries").column("split").to_pylist()) == {"train", "test"}
    assert v2_run.load_query("q1")["actions"].shape == (4, 3)
    assert len(v2_run.read_table("eval", filters="method = 'full'")) == 1
    assert cli(["info", v2_run.uri, "--verify"]) == 0
    out = capsys.readouterr().out
    assert "schema    v2" in out and "stage2.feasible: 1 true / 1 false" in out
    assert "stop reasons" not in out  # v2 has no stop_reason column
    assert cli(["query", v2_run.uri, "SELECT count(*) AS n FROM stage2"]) == 0


def test_a_v2_run_is_never_written(v2_run):
    with pytest.raises(StoreError, match=r"schema v2, which this qgmg reads but does not write"):
        row = stage2_row(8)
        del row["stop_reason"]  # a row as v2 declares it: refused all the same
        row["history"] = [{k: h[k] for k in ("omega", "cost", "accepted")} for h in row["history"]]
        v2_run.write_rows("stage2", "s9", [row])
    with pytest.raises(StoreError, match="does not write"):
        Run.create(v2_run.uri, v2_run.config, seed=v2_run.seed)  # no resuming into it either
    assert v2_run.committed("stage2") == {"s0"}
