"""The tiny pipeline end to end on a local 2-CPU Ray: rows, faults, resume, report.

One run is built once for the module (with injected faults); the tests then read it. Tests that
rerun it, delete parts of it or kill a driver mid-stage work on it through ``scratch``, which
restores it afterwards, so no test sees what another one did and their order does not matter.
The tests of that run are marked slow (it takes minutes to build): `make test-quick` leaves them
out.
"""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import ray

from qgmg import config, orchestrate, pipeline, resume
from qgmg.evaluate import METHODS, eval_episodes, eval_plan, fixed_omegas
from qgmg.evaluate import plan as eval_planning
from qgmg.queries import query_ids
from qgmg.records import episode_id, labels_view
from qgmg.store import Run, StoreError

ROOT = Path(__file__).resolve().parents[1]
OVERRIDES = [
    "queries.n_train_trajectories=3",
    "queries.n_test_trajectories=1",
    "interactions.n_interactions=120",
]


def _cfg() -> config.Config:
    return config.preset("tiny", OVERRIDES)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A finished tiny run, with one worker death and one failing item injected on the way.

    The first run stops at stage 1, whose item raised; the cause is then removed and the rerun
    retries that item alone and finishes the chain. ``first`` is how the first run left things.
    """
    faults = tmp_path_factory.mktemp("faults")
    os.environ["QGMG_FAULT_DIR"] = str(faults)  # inherited by the local Ray's workers
    (faults / "die-q-train-00000").write_text("1")  # the first queries shard kills its worker once
    orchestrate.init_ray("local", num_cpus=2, object_store_gib=0.3)
    out = tmp_path_factory.mktemp("runs") / "tiny"
    cfg = _cfg()
    ctx = pipeline.Context(cfg=cfg, run=pipeline.open_run(cfg, str(out)), log=lambda m: None)
    pipeline.run_stages(ctx, ["interactions", "train_dynamics", "queries"])
    train = query_ids(ctx.run, "train")
    assert len(train) >= 3
    (faults / f"raise-{train[0]}").write_text("1")  # stage 1 of this query raises until removed
    (faults / f"die-{train[1]}").write_text("1")  # stage 1 of this one kills its worker once
    with pytest.raises(pipeline.StageFailed) as failed:
        pipeline.run_stages(ctx)
    first = SimpleNamespace(
        error=str(failed.value),
        failures=ctx.run.read_json("failures/stage1.json"),
        stage1=resume.marker(ctx.run, "stage1"),
        stage2=resume.marker(ctx.run, "stage2"),
        times={r.shard_id: r.time for r in ctx.run.shards("stage1")},
    )
    (faults / f"raise-{train[0]}").unlink()  # the cause is removed
    result = pipeline.run_stages(ctx)
    yield SimpleNamespace(ctx=ctx, out=out, train=train, result=result, first=first)
    ray.shutdown()
    os.environ.pop("QGMG_FAULT_DIR", None)


@pytest.fixture
def scratch(built, tmp_path):
    """The module's run for a test that changes it: a Context of its own over it, and the run
    put back as it was afterwards (from a copy taken before). The test runs on the run's own
    path, not on a copy elsewhere: a model stage's identity digests its files' absolute paths,
    so in a moved run those stages are not fresh."""
    pristine = tmp_path / "pristine"
    shutil.copytree(built.out, pristine)  # contents and modification times
    yield pipeline.Context(cfg=built.ctx.cfg, run=Run.open(str(built.out)), log=lambda m: None)
    shutil.rmtree(built.out)
    shutil.move(pristine, built.out)  # the same file system: a rename


@pytest.mark.slow
def test_stage1_rolls_float32_where_planning_rolls_bf16(built, taichi, monkeypatch):
    import copy

    import torch

    from qgmg import workers
    from qgmg.models import precision

    stored = built.ctx.run.config
    monkeypatch.setattr(precision, "cpu_flags", lambda: frozenset({"avx2"}))
    w = workers.Worker(stored, str(built.out), threads=torch.get_num_threads())
    assert w.stage1_dynamics() is w.dynamics() and not w.dynamics().bf16  # one float32 copy
    monkeypatch.setattr(precision, "cpu_flags", lambda: frozenset({"avx512_bf16"}))
    w = workers.Worker(stored, str(built.out), threads=torch.get_num_threads())
    assert w.dynamics().bf16 and not w.stage1_dynamics().bf16
    assert w.dynamics() is w.dynamics()  # each precision loaded once per worker
    on = copy.deepcopy(stored)
    on["stage1"]["bf16"] = True
    w_on = workers.Worker(on, str(built.out), threads=torch.get_num_threads())
    assert w_on.stage1_dynamics().bf16


@pytest.mark.slow
def test_every_table_holds_exactly_the_expected_rows(built, taichi):
    from qgmg.queries import sample_queries
    from qgmg.sim.tree import make_tree
    from qgmg.sim.world import World

    ctx, train = built.ctx, built.train
    run, cfg = ctx.run, ctx.cfg
    # The queries a fresh world samples for the same trajectories of each stream, each exactly
    # once, in the split of its stream; the validation stream is not stored.
    world = World(make_tree(cfg.tree), cfg.sim, cfg.ray.trajectories_per_task)
    q = cfg.queries
    expected = sample_queries(world, cfg, cfg.seed, range(q.n_train_trajectories), "train")
    expected.extend(sample_queries(world, cfg, cfg.seed, range(q.n_test_trajectories), "test"))
    table = run.read_table("queries", columns=["query_id", "split"]).to_pylist()
    ids = [r["query_id"] for r in table]
    assert sorted(ids) == sorted(q.query_id for q in expected.queries)
    assert len(set(ids)) == len(ids)
    assert all(r["query_id"].startswith(r["split"] + "-") for r in table)
    assert {r["split"] for r in table} == {"train", "test"}
    # Stage 1 and 2: every training query once (the one whose stage 1 raised, after its retry).
    s1 = run.read_table("stage1").column("query_id").to_pylist()
    s2 = run.read_table("stage2").column("query_id").to_pylist()
    assert sorted(s1) == sorted(train) and sorted(s2) == sorted(train)
    # Interactions: the planned shards, and evaluation: every (test query, method) once.
    assert run.committed("interactions") == {sid for sid, _ in pipeline.interaction_plan(cfg)}
    ev = run.read_table("eval", columns=["query_id", "method"]).to_pylist()
    test = query_ids(run, "test")[: cfg.eval.n_test]
    assert sorted((r["query_id"], r["method"]) for r in ev) == sorted(
        (q, m) for q in test for m in METHODS
    )
    # Fixed-omega methods with the same omega on a query point at one shared episode.
    rows = run.read_table("eval").to_pylist()
    fixed = [r for r in rows if r["method"] in ("full", "minimal", "mode")]
    for r in fixed:
        twins = [x for x in fixed if x["query_id"] == r["query_id"] and x["omega"] == r["omega"]]
        assert len({(x["traj_shard"], x["final_cost"], x["planning_s"]) for x in twins}) == 1
    assert len(run.committed("trajectories")) == len({(r["traj_shard"]) for r in rows})
    # The hybrid plans with the paper's generator's very sample plus the contact segment.
    omega = {(r["query_id"], r["method"]): np.array(r["omega"]) for r in rows}
    for q in test:
        union = omega[q, "generator"] | omega[q, "contact"]
        np.testing.assert_array_equal(omega[q, "generator+contact"], union)
        assert omega[q, "contact"].sum() == 1


@pytest.mark.parametrize(
    ("rows", "shared"),
    [
        ([(0, 0), (0, 0), (1, 0)], {"minimal": ["mode"]}),  # mode is minimal's omega
        ([(1, 1), (1, 1), (0, 0)], {"full": ["mode"]}),  # mode is full's
        ([(1, 0), (1, 0), (1, 1)], {}),  # mode is a third omega: its own episode
    ],
)
def test_methods_with_the_same_omega_share_one_evaluation_episode(monkeypatch, rows, shared):
    import pyarrow as pa

    cfg = config.preset("tiny", [*OVERRIDES, "eval.n_alone=1", "ray.lockstep_episodes=3"])
    k = cfg.tree.n_segments
    # (first, rest): segment 0 and the other K - 1 segments of each training omega*.
    stars = [[a] + [b] * (k - 1) for a, b in rows]
    run = SimpleNamespace(committed=lambda name, kind=None: set())
    monkeypatch.setattr(eval_planning, "labels_view", lambda run: pa.table({"omega_star": stars}))
    monkeypatch.setattr(eval_planning, "query_ids", lambda run, split: ["q1", "q2"])
    ctx = pipeline.Context(cfg=cfg, run=run, log=lambda m: None, workers=1)
    episodes = eval_episodes(run, cfg)
    assert len(episodes) == 2 * (len(METHODS) - sum(map(len, shared.values())))
    for q in ("q1", "q2"):
        mine = {e["method"]: e for e in episodes if e["query_id"] == q}
        also = {m: e["also"] for m, e in mine.items() if e["also"]}
        assert also == shared
        # Every method has exactly one row: its own episode's or a sharer's.
        covered = sorted([*mine, *(m for a in also.values() for m in a)])
        assert covered == sorted(METHODS)
        assert all(e["alone"] == (q == "q1") for e in mine.values())  # eval.n_alone = 1
    # Work items: each episode planned alone is its own item, the rest go at most 3 to a
    # lockstep item, in order, the groups shrinking with the work left (one worker here).
    items = eval_plan(run, cfg, lambda n: pipeline.pool_size(ctx, n))
    alone = [p for _i, p in items if p["alone"]]
    together = [p for _i, p in items if not p["alone"]]
    assert all(len(p["episodes"]) == 1 for p in alone) and len(alone) == len(episodes) // 2
    sizes = [len(p["episodes"]) for p in together]
    assert sizes == [
        len(g) for g in orchestrate.lockstep_groups(list(range(len(episodes) // 2)), 3, 1)
    ]
    assert [e for p in together for e in p["episodes"]] == [e for e in episodes if not e["alone"]]
    assert all(
        i == episode_id(p["episodes"][0]["query_id"], p["episodes"][0]["method"]) for i, p in items
    )


@pytest.mark.slow
def test_the_dynamics_normaliser_is_computed_once_and_read_from_the_stats_file(built):
    from qgmg import trainers
    from qgmg.data.stats import normaliser_of

    run = built.ctx.run
    cfg = built.ctx.cfg
    for model, stage in (("dynamics", "train_dynamics"), ("generator", "train_generator")):
        entry = normaliser_of(run, model)
        assert entry["inputs"] == trainers.normaliser_inputs(cfg, run, model, "cpu")
        assert trainers.stored_normaliser(cfg, run, model, "cpu") == entry["stats"]
        assert resume.marker(run, stage)["summary"]["normaliser"] == "stats.json"
    assert set(normaliser_of(run, "dynamics")["stats"]) == {"node", "edge", "global", "target"}
    assert normaliser_of(run, "generator")["stats"]["pos_scale"] > 0
    other = config.override(cfg, {"train.stats_samples": 7})  # another draw: not these stats
    assert trainers.stored_normaliser(other, run, "dynamics", "cpu") is None
    other = config.override(cfg, {"generator.val_frac": 0.3})  # another split: not these scales
    assert trainers.stored_normaliser(other, run, "generator", "cpu") is None


@pytest.mark.slow
def test_a_failing_item_stops_the_run_and_its_rerun_retries_exactly_it(built):
    first, train, run = built.first, built.train, built.ctx.run
    # The first run: the item recorded with its error, the stage not complete, the run stopped.
    assert [f["item"] for f in first.failures] == [train[0]]
    assert "injected failure" in first.failures[0]["error"]
    assert f"stage1: 1 of {len(train)} item(s) failed (first: {train[0]}" in first.error
    assert "failures/stage1.json" in first.error
    assert first.stage1["complete"] is False and first.stage1["failed"] == 1
    assert first.stage1["planned"] == len(train) and first.stage1["committed"] == len(train) - 1
    assert first.stage2 is None  # nothing after a stage with failed items ran
    # The rerun retried that item alone (the others were not redone) and cleared the record.
    after = {r.shard_id: r.time for r in run.shards("stage1")}
    assert set(after) == set(train) and all(after[q] == t for q, t in first.times.items())
    assert not run.exists("failures/stage1.json")
    assert resume.marker(run, "stage1")["complete"] is True
    assert {"stage1", "stage2", "evaluate"} <= set(built.result["stages_s"])
    assert "queries" not in built.result["stages_s"]


@pytest.mark.slow
def test_a_stage_that_reads_a_corrupt_shard_heals_it_without_redoing_what_follows(built, scratch):
    ctx, run = scratch, scratch.run
    rec = next(r for r in run.shards("stage1") if r.shard_id == built.train[-1])
    path = run.path(rec.path, mkdir=False)
    data = bytearray(open(path, "rb").read())
    data[len(data) // 2] ^= 0x04
    open(path, "wb").write(bytes(data))
    with pytest.raises(StoreError, match="checksum mismatch.*set aside"):
        run.read_table("stage1")  # what stage 2 reads: caught, set aside
    result = pipeline.run_stages(ctx)
    # Stage 1 redid that one query; its content is what it was, so nothing after it reran.
    assert set(result["stages_s"]) == {"stage1"}
    assert run.committed("stage1") == set(built.train) and run.verify().problems == []


@pytest.mark.slow
def test_the_report_has_every_method_and_the_eval_tables_numbers(built):
    ctx, out = built.ctx, built.out
    text = (out / "eval" / "report.md").read_text()
    rows = ctx.run.read_table("eval").to_pylist()
    for method in METHODS:
        cost = np.mean([r["final_cost"] for r in rows if r["method"] == method])
        plan = np.mean([r["planning_s"] for r in rows if r["method"] == method])
        line = next(x for x in text.splitlines() if x.startswith(f"| {method} |"))
        assert f"{cost:.4f}" in line and f"{plan:.3f}" in line
    for png in ("cost_time.png", "resolution_by_class.png", "tree.png"):
        assert (out / "eval" / "plots" / png).stat().st_size > 1000
    assert "Sanity" in text and "Headline (`generator`)" in text and "Hybrid" in text
    assert "its ω always contains `contact`'s" in text and "resample" in text
    assert "test stream" in text and "test queries of the same class" in text
    assert "one sample of 10 respaced reverse steps of the 20 trained" in text  # how ω was drawn


@pytest.mark.slow
def test_fresh_queries_evaluate_the_runs_models_on_the_validation_stream(built, tmp_path):
    from benchmarks.fresh_queries import main

    ctx, out = built.ctx, built.out
    with pytest.raises(SystemExit, match="expected an index >= 0"):
        main(["--run", str(out), "--first", "-1"])
    res = main(["--run", str(out), "--trajectories", "2", "--json"])
    assert res["stream"] == "validation" and res["trajectories"] == [0, 2]
    assert res["failed_trajectories"] == 0 and res["n_queries"] >= 1
    assert set(res["methods"]) == set(METHODS)
    assert res["speedup"] > 0 and np.isfinite(res["cost_gap"])
    assert res["hybrid"]["speedup"] > 0 and np.isfinite(res["hybrid"]["cost_gap"])
    # The test stream re-drawn is the run's own test queries, to the cost.
    test = main(["--run", str(out), "--stream", "test", "--methods", "full,contact", "--json"])
    stored = ctx.run.read_table("eval").to_pylist()
    for m in ("full", "contact"):
        mean = np.mean([r["final_cost"] for r in stored if r["method"] == m])
        assert test["methods"][m]["cost_mean"] == pytest.approx(mean, rel=1e-9)
    omegas = fixed_omegas(ctx.run, ctx.cfg.tree.n_segments)
    for twin in ("full", "minimal"):  # the same omega plans the same episode
        if omegas["mode"] == omegas[twin]:
            assert res["methods"]["mode"] == res["methods"][twin]
    # The run's models planned another way; settings that would change the models are refused.
    with pytest.raises(SystemExit, match="generator.votes"):
        main(["--run", str(out), "--set", "model.latent=8"])
    sets = ["--set", "generator.votes=3", "--set", "plan.samples=4"]
    other = main(["--run", str(out), "--trajectories", "1", "--methods", "full,generator", *sets])
    assert other["set"] == ["generator.votes=3", "plan.samples=4"]
    assert set(other["methods"]) == {"full", "generator"}
    assert np.isfinite(other["cost_gap"])
    # Another generator checkpoint: here a copy of the run's own, which plans the same.
    copy = tmp_path / "gen.pt"
    shutil.copyfile(out / "models" / "generator" / "best.pt", copy)
    again = main(
        ["--run", str(out), "--trajectories", "1", "--methods", "full,generator", *sets]
        + ["--generator", str(copy)]
    )
    assert again["generator"] == str(copy.resolve())
    for m in ("full", "generator"):
        assert again["methods"][m]["cost_mean"] == other["methods"][m]["cost_mean"]
    with pytest.raises(SystemExit, match="expected a checkpoint file"):
        main(["--run", str(out), "--generator", str(tmp_path / "missing.pt")])


@pytest.mark.slow
def test_generator_seeds_retrain_on_the_runs_labels_and_pair_with_its_episodes(built, tmp_path):
    from benchmarks.generator_seeds import main

    out = built.out
    res = main(["--run", str(out), "--seeds", "2", "--out", str(tmp_path), "--json"])
    assert res["bench"] == "generator_seeds" and res["seeds"] == 2
    assert (tmp_path / f"seed-{built.ctx.cfg.seed + 1}" / "best.pt").exists()
    for part in (res, res["hybrid"]):
        assert np.isfinite(part["speedup_mean"]) and part["speedup_sd"] >= 0
        assert np.isfinite(part["cost_gap_mean"]) and part["cost_gap_sd"] >= 0
    # The curve: nested shares of the labels on the validation stream, the run's model at 1.
    curve = main(["--run", str(out), "--fractions", "0.5,1", "--trajectories", "1", "--json"])
    assert curve["bench"] == "generator_curve" and curve["fractions"] == [0.5, 1.0]
    assert curve["labels"][0] < curve["labels"][1] == labels_view(built.ctx.run).num_rows
    assert all(np.isfinite(v) for v in curve["generator_minus_contact"])
    with pytest.raises(SystemExit, match=r"numbers in \(0, 1\]"):
        main(["--run", str(out), "--fractions", "0,1"])


def _manifest_times(out: Path) -> dict[str, float]:
    return {str(p): p.stat().st_mtime_ns for p in (out / "manifest").rglob("*.json")}


@pytest.mark.slow
def test_the_label_audit_reruns_labels_and_full_resolution_on_fresh_seeds(built):
    from benchmarks.labels import class_ratio, main

    # Fig. 3 structure, by hand: 2 of 2 class segments full against 1 of 6 others -> 6x.
    assert class_ratio([[1, 1, 0, 0, 0, 0, 0, 1]], [[0, 1]]) == pytest.approx(6.0)
    res = main(["--run", str(built.out), "--queries", "2", "--seeds", "1", "--json"])
    assert res["n_audited"] == 2 and res["failed_items"] == 0
    assert res["n_labels"] == len(built.train) and res["n_infeasible"] == 0
    assert np.isfinite(res["regret_mean"]) and res["regret_ci"][0] <= res["regret_ci"][1]
    assert 0 <= res["all_zero_fraction"] <= 1 and 0 <= res["drops_contact_fraction"] <= 1
    assert res["contact_lost_in_prior"] + res["contact_lost_in_stage2"] == round(
        res["drops_contact_fraction"] * res["n_labels"]
    )


@pytest.mark.slow
def test_bf16_rollouts_of_the_runs_model_compare_with_float32_and_the_simulator(
    built, taichi, one_torch_thread
):
    from benchmarks.bf16 import main

    res = main(["--run", str(built.out), "--queries", "2", "--samples", "2", "--json"])
    assert res["preset"] == "tiny" and res["states"] == 2 and res["samples"] == 2
    assert res["horizon"] == built.ctx.cfg.plan.horizon
    for k in ("bf16_vs_fp32_mm", "fp32_vs_sim_mm", "motion_mm"):
        assert np.isfinite(res[k]) and res[k] >= 0, (k, res)
    assert res["fp32_vs_sim_mm"] > 0  # a model of a few epochs is not the simulator


@pytest.mark.slow
def test_rerunning_a_finished_pipeline_does_no_work(built):
    ctx = pipeline.Context(cfg=built.ctx.cfg, run=Run.open(str(built.out)), log=lambda m: None)
    out = built.out
    before = _manifest_times(out)
    result = pipeline.run_stages(ctx)
    assert all(s == {"skipped": True} for s in result["stages"].values())
    assert result["stages_s"] == {}
    assert _manifest_times(out) == before


@pytest.mark.slow
def test_a_second_driver_of_a_run_is_refused_and_writes_nothing(built, scratch):
    from qgmg.store.lock import RunLockedError

    ctx, out = scratch, built.out  # a forced run, should the lock not hold
    hold = "from qgmg.store import Run; import time; Run.open({!r}).lock().acquire(); "
    hold += "print('held', flush=True); time.sleep(60)"
    other = subprocess.Popen(
        [sys.executable, "-c", hold.format(str(out))], stdout=subprocess.PIPE, text=True
    )
    try:
        assert other.stdout.readline().strip() == "held"
        before = _manifest_times(out)
        with pytest.raises(RunLockedError, match=f"pid {other.pid}"):
            pipeline.run_stages(ctx, force=True)
        assert _manifest_times(out) == before
    finally:
        other.kill()
        other.wait()


@pytest.mark.slow
def test_deleting_a_stage_output_redoes_that_stage_and_those_after_only(built, scratch):
    ctx, out = scratch, built.out
    before = resume.marker(ctx.run, "train_generator")["identity"]
    shutil.rmtree(out / "models" / "generator")
    result = pipeline.run_stages(ctx)
    assert (out / "models" / "generator" / "best.pt").exists()
    # The retrain reproduces the deleted files byte for byte (same data, seeds and threads; no
    # wall time in them), so its identity is unchanged and nothing after it is redone.
    assert resume.marker(ctx.run, "train_generator")["identity"] == before
    assert set(result["stages_s"]) == {"train_generator"}
    assert all(resume.is_fresh(ctx.run, stage) for stage in resume.STAGES)


@pytest.mark.slow
def test_killing_the_driver_and_rerunning_finishes_the_rest_and_redoes_nothing(
    built, scratch, tmp_path
):
    out, items = built.out, built.train  # stage 2's queries: every training query
    held = items[-1]
    # The driver is killed in a state it is known to be in, not after a guessed delay: one
    # query held in progress by its worker (a hold marker), every other one committed.
    faults = tmp_path / "faults"
    faults.mkdir()
    (faults / f"hold-{held}").write_text("1")
    # One query per stage-2 item, so one held query holds up no other (ray.* may change on a
    # resume: it says how to compute, not what).
    sets = [a for o in (*OVERRIDES, "ray.lockstep_episodes=1") for a in ("--set", o)]
    cmd = [sys.executable, str(ROOT / "jobs" / "stage2.py"), "--preset", "tiny", "--out", str(out)]
    env = {**os.environ, "QGMG_FAULT_DIR": str(faults)}
    proc = subprocess.Popen([*cmd, *sets, "--force"], env=env, start_new_session=True)
    run = Run.open(str(out))
    deadline = time.monotonic() + 300
    try:
        # Withdrawn at the start (--force), then committed again one query at a time.
        while not (
            (faults / f"holding-{held}").exists() and run.committed("stage2") == set(items) - {held}
        ):
            assert proc.poll() is None, "the driver ended while a query was held"
            assert time.monotonic() < deadline, "stage 2 never reached the held state"
            time.sleep(0.2)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the driver and the local Ray it started
        proc.wait()
    done = {r.shard_id: r.time for r in run.shards("stage2")}
    assert sorted(done) == sorted(set(items) - {held})
    rerun_env = {**os.environ, "QGMG_FAULT_DIR": ""}
    rerun = subprocess.run(
        [*cmd, *sets], env=rerun_env, capture_output=True, text=True, timeout=300
    )
    (faults / f"hold-{held}").unlink()
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    after = {r.shard_id: r.time for r in run.shards("stage2")}
    assert sorted(after) == sorted(items)  # finished, each query once
    assert all(after[s] == t for s, t in done.items())  # committed shards were not redone


@pytest.mark.parametrize(
    "n,size,workers", [(0, 4, 2), (1, 4, 2), (7, 3, 1), (196, 16, 2), (50, 16, 8)]
)
def test_lockstep_groups_keep_order_and_shrink_with_the_work_left(n, size, workers):
    items = list(range(n))
    groups = orchestrate.lockstep_groups(items, size, workers)
    assert [i for g in groups for i in g] == items  # every item once, in order
    sizes = [len(g) for g in groups]
    assert all(1 <= s <= size for s in sizes)
    assert sizes == sorted(sizes, reverse=True)  # never a large group after a small one
    left = n
    for s in sizes:  # each takes at most its share of what remains (rounded up), or 1
        assert s <= max(1, -(-left // (2 * workers)))
        left -= s
    if n >= 2 * workers * size:
        assert sizes[0] == size  # while there is plenty of work the groups are full
    if n:
        assert sizes[-1] == 1  # the tail is single items, so workers finish together


@pytest.mark.slow
def test_the_planning_sweep_pairs_white_and_icem_on_the_validation_stream(built, tmp_path):
    from benchmarks.planning import main

    png = tmp_path / "sweep.png"
    args = ["--sweep", "--run", str(built.out), "--trajectories", "1", "--grid", "4x1x1"]
    res = main([*args, "--dynamics", "gnn,oracle", "--workers", "1", "--plot", str(png), "--json"])
    assert res == 0 and png.stat().st_size > 1000
    with pytest.raises(SystemExit, match="SAMPLESxITERS_FIRSTxITERS_AFTER"):
        main(["--sweep", "--run", str(built.out), "--grid", "4x1"])
    with pytest.raises(SystemExit):
        main(["--sweep", "--grid", "4x1x1"])  # no run: nothing to plan with


@pytest.mark.slow
def test_throughput_labels_the_same_queries_with_both_settings_and_audits_each(built, capsys):
    import json

    from benchmarks.throughput import interleave, main

    assert interleave([1, 2, 3], ["a"]) == [1, "a", 2, 3]
    new = ["--new", "plan.samples=4", "--new", "plan.noise_beta=2", "--new", "plan.elites=1"]
    args = ["--run", str(built.out), "--queries", "2", "--seeds", "1", "--workers", "1", "--json"]
    res = main([*args, *new])
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines() if x.startswith("{")]
    assert [ln["setting"] for ln in lines[:2]] == ["old", "new"] and lines[-1] == res
    for ln in lines[:2]:
        assert ln["queries"] == 2 and ln["stage1_cpu_s"] > 0 and ln["stage2_cpu_s"] > 0
    assert res["old_overrides"][0] == "plan.samples=32" and res["new_overrides"] == new[1::2]
    if res["ratio"] is not None:  # both settings made labels (the tiny model may make none)
        assert res["ratio"] > 0 and np.isfinite(res["new_regret"])
