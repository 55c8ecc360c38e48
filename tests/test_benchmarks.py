"""The quick benchmarks run, on the tiny preset, and print what their docstrings promise.

Their figures are measurements of a machine and are never asserted; what is asserted is that each
one still runs against today's code (a benchmark that reads a renamed field fails only when
someone needs its figure) and prints well-formed lines. The four that read a finished run
(``fresh_queries``, ``labels``, ``bf16``, ``generator_seeds``) run in ``test_pipeline.py`` on its
run.
"""

import json
import math

import pytest

pytestmark = pytest.mark.usefixtures("taichi", "one_torch_thread")


def _lines(capsys) -> list[dict]:
    """The JSON lines the benchmark printed (Taichi's banner lines are skipped)."""
    out = capsys.readouterr().out
    return [json.loads(ln) for ln in out.splitlines() if ln.startswith("{")]


def _positive(line: dict, *keys: str) -> None:
    for k in keys:
        assert math.isfinite(line[k]) and line[k] > 0, (k, line)


def test_train_prints_one_line_per_thread_count_with_its_epochs(capsys):
    from benchmarks.train import main

    res = main(["--preset", "tiny", "--trajectories", "4", "--threads", "1", "--json"])
    (line,) = _lines(capsys)
    assert line == res[0] and line["bench"] == "train_dynamics" and line["threads"] == 1
    assert line["epochs"] == 3  # the tiny preset's max_epochs
    _positive(line, "epoch_s", "wall_s", "best_val", "one_step_ratio")


def test_episodes_prints_a_rate_per_lockstep_size(capsys):
    from benchmarks.episodes import main

    main(["--preset", "tiny", "--episodes", "2", "--rounds", "2", "--batches", "1,4", "--json"])
    lines = _lines(capsys)
    rates = [ln for ln in lines if ln["bench"] == "episodes"]
    assert [ln["E"] for ln in rates] == [1, 4]
    # Two rounds of whole groups: E=4 fills its one group of 2 episodes with 2 repeats.
    assert [ln["episodes"] for ln in rates] == [4, 8]
    for ln in rates:
        _positive(ln, "episodes_per_s")
        assert len(ln["per_round"]) == 2 and min(ln["per_round"]) > 0


def test_episodes_refuses_zero_rounds(capsys):
    from benchmarks.episodes import main

    with pytest.raises(SystemExit):
        main(["--preset", "tiny", "--rounds", "0"])
    assert "--rounds must be >= 1" in capsys.readouterr().err


@pytest.mark.slow  # times the GNN at every resolution: about a minute
def test_gnn_prints_each_resolution(capsys):
    from benchmarks.gnn import main

    main(["--presets", "tiny", "--threads", "1", "--repeats", "1", "--min-time", "0", "--json"])
    lines = _lines(capsys)
    forwards = [ln for ln in lines if ln["bench"] == "gnn"]
    assert {"full", "minimal"} <= {ln["omega"] for ln in forwards}
    for ln in forwards:
        _positive(ln, "ms_per_forward")
    for ln in lines:
        if ln["bench"] == "gnn_ratio":
            _positive(ln, "full_over_minimal")


def test_gnn_flops_times_the_split_first_layers_against_the_concatenation_they_equal(capsys):
    from benchmarks.gnn import main

    args = ["--flops", "--presets", "tiny", "--threads", "1", "--repeats", "1", "--min-time", "0"]
    main([*args, "--json"])
    (line,) = _lines(capsys)
    assert line["bench"] == "gnn_flops" and line["preset"] == "tiny" and line["threads"] == 1
    assert line["max_rel_diff"] < 1e-5  # the same layer, computed two ways
    _positive(line, "us_per_vertex_old", "us_per_vertex_new", "ratio")


def test_planning_prints_each_resolution(capsys):
    from benchmarks.planning import main

    main(["--presets", "tiny", "--reps", "1", "--threads", "1", "--json"])
    lines = [ln for ln in _lines(capsys) if ln["bench"] == "planning"]
    assert {"full", "minimal"} <= {ln["omega"] for ln in lines}
    for ln in lines:
        _positive(ln, "ms_per_mppi_iteration", "s_per_episode")


def test_optimize_prints_stage1_and_stage2(capsys):
    from benchmarks.optimize import main

    args = ["--preset", "tiny", "--queries", "1", "--stage2-queries", "1", "--repeats", "1"]
    main([*args, "--threads", "1", "--json"])
    lines = {ln["bench"]: ln for ln in _lines(capsys)}
    assert {"stage1", "stage2"} <= set(lines)
    _positive(lines["stage1"], "s_per_query", "batched_over_sequential")
    _positive(lines["stage2"], "s_per_query", "s_per_episode")


def test_generator_sampling_prints_one_query_and_a_flat_batch(capsys):
    from benchmarks.generator_sampling import main

    res = main(["--preset", "tiny", "--repeats", "1", "--samples", "1,2", "--queries", "2"])
    res += main(["--preset", "tiny", "--repeats", "1", "--samples", "2", "--json"])
    assert [(ln["queries"], ln["n"]) for ln in res] == [(1, 1), (1, 2), (2, 1), (1, 2), (8, 1)]
    assert _lines(capsys) == res[3:]  # the table run printed text, the --json run its lines
    for ln in res:
        _positive(ln, "ms_per_call")


def test_store_prints_local_figures(capsys):
    from benchmarks.store import main

    args = ["--samples", "10", "--particles", "50", "--shards", "3", "--open-shards", "10"]
    main([*args, "--backends", "local", "--json"])
    lines = {ln["bench"]: ln for ln in _lines(capsys)}
    assert lines["store"]["backend"] == "local" and lines["store_open"]["shards"] == 10
    _positive(lines["store"], "arrays_write_s", "table_shards_per_s")


def test_the_learning_curve_extrapolates_where_generator_minus_contact_would_reach_zero():
    from benchmarks.generator_seeds import _extrapolate

    # d = 0.006 - 0.002 ln(n / 40): zero at n = 40 e^3.
    labels = [40, 80, 160]
    diffs = [0.006 - 0.002 * math.log(n / 40) for n in labels]
    assert _extrapolate(labels, diffs) == pytest.approx(40 * math.exp(3.0), rel=1e-6)
    assert _extrapolate(labels, [0.006, 0.007, 0.008]) is None  # more labels do not help
    assert _extrapolate([160], [0.004]) is None  # one point is no line


def test_the_sweep_counts_rollouts_and_finds_the_fewest_that_match_white():
    from benchmarks.planning_sweep import (
        equal_cost_ratio,
        parse_grid,
        rollouts_per_episode,
        sampler_plan,
    )
    from qgmg import config

    assert parse_grid("32x4x2, 8x2x1") == [(32, 4, 2), (8, 2, 1)]
    for bad in ("32x4", "0x1x1", "ax1x1"):
        with pytest.raises(SystemExit, match="--grid"):
            parse_grid(bad)
    plan = config.preset("local").plan  # 20 steps, a replan every 4: 5 plans
    icem = {"beta": 2.0, "elite_frac": 0.125, "decay": 0.8}
    p = sampler_plan(plan, (32, 4, 2), icem)
    assert (p.samples, p.iters_first, p.iters_after, p.elites) == (32, 4, 2, 4)
    assert rollouts_per_episode(p) == 32 * (4 + 4 * 2)
    assert sampler_plan(plan, (8, 2, 1), icem).elites == 1
    white = {"rollouts": 384, "costs": [0.03, 0.03]}
    new = [
        {"rollouts": 48, "costs": [0.04, 0.04]},  # cheaper but worse: no match
        {"rollouts": 112, "costs": [0.02, 0.03]},
        {"rollouts": 192, "costs": [0.01, 0.01]},
    ]
    ratio, best = equal_cost_ratio(white, new)
    assert best["rollouts"] == 112 and ratio == pytest.approx(384 / 112)
    assert equal_cost_ratio(white, new[:1]) == (None, {})


def test_a_simulated_schedule_counts_work_over_the_workers_time():
    from benchmarks.scaling import simulate

    # 1 worker: busy = work / (work + overheads).
    one = simulate([1.0], 0.5, labels=10, feasible=1.0, workers=1, group=5)
    assert one["queries"] == 10
    assert one["busy_fraction"] == pytest.approx(10 / (10 + 0.5 * 4), abs=1e-3)
    # Many workers, equal times: the guided groups end together, nearly all time is work.
    many = simulate([1.0, 1.2, 0.8], 0.0, labels=6000, feasible=0.8, workers=64, group=16)
    assert many["queries"] == 7500 and many["busy_fraction"] > 0.95
