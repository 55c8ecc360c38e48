"""`qgmg info` and `qgmg query` over a run."""

from __future__ import annotations

import subprocess
import sys

import pyarrow.parquet as pq
import pytest
from store_helpers import eval_run, new_run, sample_arrays, store_cli

from qgmg.errors import CLOSED_PIPE
from qgmg.store import Run


@pytest.fixture
def run(tmp_path) -> Run:
    return new_run(tmp_path)


@pytest.fixture
def cli(monkeypatch):
    return store_cli(monkeypatch)


def test_qgmg_info_prints_what_the_run_holds(run, cli, capsys):
    eval_run(run)
    run.write_arrays("interactions", "i0", sample_arrays("interactions", run.dims))
    assert cli(["info", run.uri, "--verify"]) == 0
    out = capsys.readouterr().out
    assert "schema    v4" in out and "preset=tiny" in out and "K=8" in out
    assert "eval.planned_alone: 3 true / 0 false" in out  # boolean columns counted
    line = next(ln for ln in out.splitlines() if ln.startswith("eval "))
    assert line.split()[1:3] == ["2", "3"]  # shards, rows
    line = next(ln for ln in out.splitlines() if ln.startswith("interactions ") and "KiB" in ln)
    assert "verify: 3 shards checked, 0 bad" in out and line
    path = run.path(next(r.path for r in run.shards("eval") if r.shard_id == "e1"))
    open(path, "r+b").write(b"XXXX")
    assert cli(["info", run.uri, "--verify"]) == 1
    out = capsys.readouterr().out
    assert "BAD table eval/e1: checksum mismatch" in out
    assert "eval: not counted" in out  # the summary still prints, the bad table named


def test_qgmg_query_sql_and_table_modes(run, cli, capsys, tmp_path):
    pytest.importorskip("duckdb")
    eval_run(run)
    sql = "SELECT method, avg(final_cost) AS cost FROM eval GROUP BY method ORDER BY method"
    assert cli(["query", run.uri, sql]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["method", "cost"]
    assert lines[2].split() == ["full", "0.02"] and lines[3].split() == ["minimal", "0.2"]
    assert lines[-1] == "(2 rows)"
    argv = ["query", run.uri, "--table", "eval", "--where", "final_cost < 0.1"]
    assert cli(argv + ["--columns", "query_id,omega"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["query_id", "omega"] and lines[2].split() == [
        "q0",
        "[1,1,1,1,1,1,1,1]",
    ]
    csv_path, pq_path = tmp_path / "out.csv", tmp_path / "out.parquet"
    assert cli(argv + ["--out", str(csv_path)]) == 0
    text = csv_path.read_text().splitlines()
    assert len(text) == 3 and text[0].startswith('"query_id","method","omega"')
    assert cli(["query", run.uri, "SELECT * FROM eval", "--out", str(pq_path)]) == 0
    assert pq.read_table(pq_path).num_rows == 3
    capsys.readouterr()
    assert cli(["query", run.uri, "SELECT * FROM nope"]) == 2
    err = capsys.readouterr().err
    assert "nope does not exist" in err and "tables: queries, stage1" in err
    assert cli(["query", run.uri, "--table", "nope"]) == 2
    assert "unknown table 'nope'" in capsys.readouterr().err
    assert cli(["query", run.uri, "SELECT * FROM read_csv('/etc/passwd')"]) == 2


def test_qgmg_query_without_duckdb_says_how_to_get_it(run, cli, capsys, monkeypatch):
    eval_run(run)
    monkeypatch.setitem(sys.modules, "duckdb", None)
    assert cli(["query", run.uri, "SELECT 1"]) == 2
    assert "pip install 'qgmg[query]'" in capsys.readouterr().err
    assert cli(["query", run.uri, "--table", "eval", "--where", "method = 'minimal'"]) == 0
    assert "(1 row)" in capsys.readouterr().out


def test_qgmg_query_into_a_pipe_closed_early_ends_quietly(run):
    # `qgmg query RUN SQL --limit 0 | head -1`: the reader leaves after a line.
    pytest.importorskip("duckdb")
    sql = "SELECT * FROM range(200000)"  # far more than a pipe's buffer holds
    argv = [sys.executable, "-m", "qgmg.cli", "query", run.uri, sql, "--limit", "0"]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout.readline().split() == [b"range"]
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == CLOSED_PIPE  # as a writer killed by SIGPIPE
    assert "Traceback" not in err and "BrokenPipeError" not in err and err == ""
