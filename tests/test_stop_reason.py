"""Why stage 2 stopped: Algorithm 1's stop reason in the schema, on disk and in `qgmg info`."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from qgmg import config
from qgmg.optimize.stage2 import STOP_REASONS, Stage2Label, stage2, stage2_queries
from qgmg.records import stage2_row
from qgmg.store import Run, load_schema

K = 8
FEW = np.array([1, 0, 0, 1, 1, 0, 0, 0], np.int8)


def needed_cost(omega: np.ndarray) -> float:
    """0.05 m, plus 0.1 m per missing needed segment (1, 4, 6), plus 1 mm per full segment."""
    return 0.05 + 0.1 * sum(1 for k in (1, 4, 6) if omega[k] == 0) + 0.001 * int(omega.sum())


def cfg2(**kw) -> config.Stage2Config:
    return dataclasses.replace(config.Stage2Config(), **kw)


def _label(res, feasible=True, reason=None) -> Stage2Label:
    return Stage2Label(res, feasible, reason, res.history[0].cost, 0.3)


def labels() -> dict[str, Stage2Label]:
    """One query's stage-2 outcome per stop reason, each from a real Algorithm 1 run."""
    ones = np.ones(K, np.int8)
    out = {
        "grace": _label(stage2(needed_cost, FEW, cfg2(), seed=6)),
        "exhausted": _label(stage2(needed_cost, FEW, cfg2(), seed=0)),
        "all_zero": _label(stage2(lambda om: 0.1, ones, cfg2(), seed=0)),
        "max_iterations": _label(stage2(needed_cost, ones, cfg2(max_iterations=2), seed=0)),
    }
    # Doing nothing (0.05 m) beats MPC at the prior: stopped after the prior, no label.
    (out["infeasible"],) = stage2_queries(
        lambda asks: [(needed_cost(om), 0.05) for _, om, _r in asks],
        [ones],
        cfg2(require_progress=True),
        [0],
    )
    # The evidence rule's own stops: every segment decided, and the episode budget spent.
    evidence = cfg2(rule="evidence", r0=2, r_max=4, max_episodes=64)
    order = np.arange(K)
    (out["decided"], out["budget"]) = stage2_queries(
        lambda asks: [(needed_cost(om), 0.3) for _, om, _r in asks],
        [FEW, ones],
        dataclasses.replace(evidence, max_episodes=10),
        [0, 1],
        [order, order],
    )
    (out["decided"],) = stage2_queries(
        lambda asks: [(needed_cost(om), 0.3) for _, om, _r in asks], [FEW], evidence, [0], [order]
    )
    for reason, label in out.items():
        assert label.result.stop_reason == reason
    return out


@pytest.fixture
def run(tmp_path) -> Run:
    return Run.create(str(tmp_path / "run"), config.to_dict(config.preset("tiny")), seed=3)


def test_the_schema_allows_exactly_the_stop_reasons():
    column = load_schema().table("stage2").column("stop_reason")
    assert not column.nullable and column.type_text == "string"
    assert [c.allowed for c in column.checks] == [STOP_REASONS]
    for reason in STOP_REASONS:
        assert f"'{reason}'" in column.description


def test_a_stage2_row_round_trips_its_stop_reason(run):
    rows = {r: stage2_row(f"train-{i}-5", lab) for i, (r, lab) in enumerate(labels().items())}
    for i, (reason, row) in enumerate(rows.items()):
        assert row["stop_reason"] == reason
        run.write_rows("stage2", f"s{i}", [row])
    back = run.read_table("stage2").to_pylist()
    assert [r["stop_reason"] for r in back] == list(rows)
    assert back == list(rows.values())
    assert [r["feasible"] for r in back] == [True] * 4 + [False] + [True] * 2
    assert Run.open(run.uri).read_table("stage2", filters="stop_reason = 'exhausted'").num_rows == 1


def test_qgmg_info_counts_the_stop_reasons(run, monkeypatch, capsys):
    import qgmg.cli

    monkeypatch.setattr(qgmg.cli, "COMMAND_MODULES", ("qgmg.store.commands",))
    assert qgmg.cli.main(["info", run.uri]) == 0
    assert "stop reasons" not in capsys.readouterr().out  # no stage-2 rows yet
    labs = labels()
    order = ["grace", "grace", "max_iterations", "infeasible", "grace", "exhausted", "infeasible"]
    for i, reason in enumerate(order):
        run.write_rows("stage2", f"s{i}", [stage2_row(f"train-{i}-5", labs[reason])])
    assert qgmg.cli.main(["info", run.uri, "--verify"]) == 0
    out = capsys.readouterr().out
    assert "stage2 stop reasons: grace 3, exhausted 1, max_iterations 1, infeasible 2\n" in out
    assert "stage2.feasible: 5 true / 2 false" in out
