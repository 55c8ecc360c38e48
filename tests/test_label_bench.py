"""The label benchmarks' statistics (``benchmarks.labels``, ``headroom``, ``fresh_queries``) on
hand-made inputs, and ``benchmarks.headroom`` end to end on a tiny finished run (slow)."""

import math

import numpy as np
import pytest

from benchmarks.fresh_queries import add_resolution, half_width, paired_spread
from benchmarks.headroom import (
    VARIANTS,
    label_cost,
    per_query,
    speedup,
    summarise,
    variant_config,
)
from benchmarks.labels import (
    agreement,
    contact_shares,
    finite,
    label_regret,
    mean_costs,
    paired_figures,
    repeat_figures,
    sibling_exact,
)
from qgmg import config


@pytest.fixture(scope="module")
def cfg() -> config.Config:
    return config.preset("tiny")


def test_sibling_exact_compares_the_labels_of_queries_cut_from_one_trajectory():
    stars = {
        "train-1-10": [1, 0, 1],
        "train-1-15": [1, 0, 1],  # the same as its sibling
        "train-2-10": [1, 1, 0],
        "train-2-12": [0, 1, 0],  # not
        "train-3-10": [1, 0, 0],  # no sibling: no pair
    }
    assert sibling_exact(stars) == (0.5, 2)
    three = {"train-1-10": [1], "train-1-11": [1], "train-1-12": [0]}
    assert sibling_exact(three) == (pytest.approx(1 / 3), 3)
    share, pairs = sibling_exact({"train-1-10": [1], "train-2-10": [1]})
    assert math.isnan(share) and pairs == 0


def test_repeat_agreement_counts_identical_labels_and_agreeing_segments():
    stored = {"q1": [1, 0, 1], "q2": [1, 1, 1], "q4": [0, 0, 0]}
    again = {"q1": [1, 0, 1], "q2": [0, 1, 1], "q3": [0, 0, 0]}
    exact, seg, n = agreement(stored, again)
    assert (exact, n) == (0.5, 2) and seg == pytest.approx((1 + 2 / 3) / 2)
    assert math.isnan(agreement(stored, {})[0])
    # The rerun's figures: q3 infeasible the second time, feasible the first is left out of both.
    reruns = [
        {
            "query_ids": ["q1", "q2", "q4"],
            "omega_star": [[1, 0, 1], [0, 1, 1], [1, 1, 1]],
            "feasible": [True, True, False],
            "n_mpc": [3, 5, 4],
            "cpu_s": 6.0,
        }
    ]
    rep = repeat_figures(stored, reruns)
    assert rep["repeat_n"] == 2 and rep["repeat_exact"] == 0.5 and rep["repeat_infeasible"] == 1
    assert rep["cpu_s_per_label"] == 2.0 and rep["repeat_n_mpc_per_label"] == 4.0


def test_contact_shares_size_equal_contain_and_omit():
    contact = [0, 1, 0]
    stars = {"a": [0, 1, 0], "b": [0, 1, 1], "c": [1, 0, 0], "d": [0, 0, 0]}
    shares = contact_shares(stars, dict.fromkeys(stars, contact))
    assert shares["label_size"] == pytest.approx(1.0)  # (1 + 2 + 1 + 0) / 4
    assert shares["equal_contact"] == 0.25 and shares["contain_contact"] == 0.5
    assert shares["omit_contact"] == 0.5  # contain + omit = 1: a drop is any contact lost
    assert contact_shares({}, {}) == dict.fromkeys(shares)


def test_audit_costs_pair_the_omegas_of_a_query_on_its_seeds(cfg):
    rows = [
        {"query_id": q, "omega": m, "final_cost": c}
        for q, m, c in [
            ("train-1-4", "star", 0.010),
            ("train-1-4", "star", 0.012),
            ("train-1-4", "full", 0.008),
            ("train-1-4", "contact", 0.013),
            ("train-2-4", "star", 0.020),
            ("train-2-4", "full", 0.020),
            ("train-2-4", "contact", 0.019),
            ("train-3-4", "star", 0.005),  # no full: not in the regret
        ]
    ]
    cost = mean_costs(rows)
    assert cost["star"]["train-1-4"] == pytest.approx(0.011)
    ids, regret = label_regret(rows)
    assert ids == ["train-1-4", "train-2-4"] and regret == pytest.approx([0.003, 0.0])
    fig = paired_figures(cost, "star", "contact", cfg)
    assert fig["n"] == 2 and fig["mean"] == pytest.approx((-0.002 + 0.001) / 2)
    assert fig["sd"] == pytest.approx(np.std([-0.002, 0.001], ddof=1))
    assert fig["ci"][0] <= fig["mean"] <= fig["ci"][1]
    assert fig["resolvable"] == pytest.approx((fig["ci"][1] - fig["ci"][0]) / 2)
    only = paired_figures(cost, "star", "contact", cfg, among=["train-2-4"])
    assert only["n"] == 1 and only["mean"] == pytest.approx(0.001) and only["sd"] is None
    assert paired_figures(cost, "star", "oracle", cfg)["n"] == 0


def test_the_resolvable_difference_is_the_intervals_half_width(cfg):
    assert half_width((-0.002, 0.004)) == pytest.approx(0.003)
    assert half_width(None) is None and half_width((math.nan, math.nan)) is None
    cost = {
        "full": {"test-0-4": 0.01, "test-0-5": 0.02, "test-1-4": 0.03},
        "generator": {"test-0-4": 0.012, "test-0-5": 0.02, "test-1-4": 0.036},
        "contact": {"test-0-4": 0.011, "test-0-5": 0.021},
    }
    sd, n = paired_spread(cost, "generator", "full")
    assert n == 3 and sd == pytest.approx(np.std([0.002, 0.0, 0.006], ddof=1))
    assert paired_spread(cost, "generator", "full", ["test-1-4"]) == (None, 1)
    figures = {
        "cost_gap": 0.0027,
        "cost_gap_ci": (0.001, 0.005),
        "generator_minus_contact_ci": (-0.001, 0.001),
        "hard": {"threshold": 0.1, "n": 1, "generator": {"cost_gap_ci": (0.0, 0.002)}},
        "minimal_minus_full_ci": (0.0, 0.01),
    }
    out = add_resolution(figures, cost, hard=["test-0-4"])
    assert out["cost_gap_resolvable"] == pytest.approx(0.002) and out["cost_gap_sd"] == sd
    assert out["generator_minus_contact_sd"] == pytest.approx(np.std([0.001, -0.001], ddof=1))
    assert out["hard"]["generator"]["cost_gap_sd"] is None  # one hard query: no spread
    assert out["hard"]["generator"]["cost_gap_resolvable"] == pytest.approx(0.001)
    assert out["minimal_minus_full_sd"] is None  # no minimal costs
    assert out["minimal_minus_full_resolvable"] == pytest.approx(0.005)


def test_headroom_compares_each_querys_own_label_on_the_feasible_queries(cfg):
    def ep(q, m, seed, c, t=None):
        return {"query_id": q, "method": m, "seed": seed, "final_cost": c, "planning_s": t}

    results = [
        {
            "labels": [
                {
                    "query_id": "validation-0-4",
                    "feasible": True,
                    "omega_star": [1, 0, 0],
                    "contact": [1, 0, 0],
                    "n_mpc": 4,
                },
                {
                    "query_id": "validation-0-6",
                    "feasible": False,  # no oracle: left out of every comparison
                    "omega_star": [1, 1, 1],
                    "contact": [0, 1, 0],
                    "n_mpc": 2,
                },
            ],
            "episodes": [
                ep("validation-0-4", "full", 0, 0.010, 2.0),
                ep("validation-0-4", "full", 1, 0.012),
                ep("validation-0-4", "contact", 0, 0.015, 0.5),
                ep("validation-0-4", "contact", 1, 0.013),
                ep("validation-0-4", "oracle", 0, 0.011, 1.0),
                ep("validation-0-4", "oracle", 1, 0.011),
                ep("validation-0-6", "full", 0, 0.030, 2.0),
                ep("validation-0-6", "contact", 0, 0.040, 0.5),
            ],
            "stage1_cpu_s": 3.0,
            "stage2_cpu_s": 5.0,
            "dropped": 0,
            "still": 1,
        }
    ]
    assert per_query(results[0]["episodes"], "planning_s")["full"]["validation-0-4"] == 2.0
    cost = label_cost(results)
    assert (cost["n_queries"], cost["n_labels"]) == (2, 1)
    assert cost["cpu_s_per_label"] == 4.0 and cost["cpu_s_per_feasible_label"] == 8.0
    assert cost["n_mpc_per_label"] == 3.0
    out = summarise(results, cfg)
    assert out["oracle_minus_contact"] == pytest.approx(0.011 - 0.014)
    assert out["oracle_minus_full"] == pytest.approx(0.011 - 0.011)
    assert out["contact_minus_full"] == pytest.approx(0.003)  # the feasible query's only
    assert out["oracle_speedup"] == pytest.approx(2.0) and out["contact_speedup"] == 4.0
    assert out["label_size"] == 1.0 and out["equal_contact"] == 1.0
    assert out["still_queries"] == 1
    assert speedup({}, "oracle", cfg)["speedup"] is None
    assert finite({"a": [math.nan, 1.0], "b": (math.nan,)}) == {"a": [None, 1.0], "b": [None]}


def test_the_long_variant_is_a_valid_config_on_the_runs_tree(cfg):
    long = variant_config(cfg, "long", [])
    assert long.queries.trajectory_steps == 48 and long.plan.episode_steps == 40
    assert long.queries.t_window_max <= long.plan.episode_steps
    assert long.tree == cfg.tree and long.model == cfg.model  # the run's model still fits
    assert variant_config(cfg, "base", ["stage2.rule=evidence"]).stage2.rule == "evidence"
    with pytest.raises(SystemExit, match="dynamics model is reused"):
        variant_config(cfg, "base", ["tree.n_particles=100"])
    assert set(VARIANTS) == {"base", "long"}


# The end-to-end checks read test_pipeline's tiny finished run (the fixture builds it once per
# module that uses it): the audit's new figures, and headroom from stage 1 to its comparisons.
from test_pipeline import built  # noqa: E402, F401


@pytest.mark.slow
def test_the_label_audit_reruns_stage2_and_pairs_labels_with_contact(built):  # noqa: F811
    from benchmarks.labels import main

    res = main(["--run", str(built.out), "--queries", "2", "--seeds", "1", "--json"])
    assert res["n_audited"] == 2 and res["failed_items"] == 0
    assert np.isfinite(res["label_minus_contact"]) and res["label_minus_contact_resolvable"] >= 0
    assert res["contact_drop_rate"] == res["drops_contact_fraction"] == res["omit_contact"]
    assert res["equal_contact"] <= res["contain_contact"] and res["label_size"] >= 0
    assert res["sibling_pairs"] >= 1 and 0 <= res["sibling_exact"] <= 1
    assert res["repeat_n"] + res["repeat_infeasible"] == 2 and res["cpu_s_per_label"] > 0
    if res["repeat_n"]:
        assert 0 <= res["repeat_exact"] <= res["repeat_segment_agreement"] <= 1
    quick = main(["--run", str(built.out), "--queries", "1", "--seeds", "1", "--no-repeat"])
    assert "repeat_exact" not in quick and quick["n_audited"] == 1


@pytest.mark.slow
def test_headroom_labels_validation_queries_and_plans_their_own_labels(built):  # noqa: F811
    from benchmarks.headroom import main

    stored = {p: p.stat().st_mtime_ns for p in built.out.rglob("*") if p.is_file()}
    args = ["--run", str(built.out), "--trajectories", "1", "--timed", "2", "--workers", "1"]
    res = main([*args, "--json"])
    assert res["bench"] == "headroom" and res["failed_items"] == 0 and res["n_queries"] >= 1
    assert res["cpu_s_per_label"] > 0 and res["methods"]["full"]["cost_mean"] > 0
    if res["n_labels"]:  # the tiny model may make no feasible label
        assert np.isfinite(res["oracle_minus_contact"]) and res["oracle_speedup"] > 0
    long = main([*args, "--variant", "long", "--set", "plan.episode_steps=12", "--json"])
    assert long["variant"] == "long" and "plan.episode_steps=12" in long["set"]
    assert {p: p.stat().st_mtime_ns for p in built.out.rglob("*") if p.is_file()} == stored
