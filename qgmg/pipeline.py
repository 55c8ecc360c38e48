"""The stages of a run, each resumable, and the chain that runs them in order.

interactions -> train_dynamics -> queries -> stage1 -> stage2 -> train_generator -> evaluate ->
report. Fan-out stages plan their items deterministically from the config, skip what the store
already committed and hand the rest to a pool of ``Worker`` actors; trainers run as one Ray task
each. Each stage's end is recorded by ``qgmg.resume`` (its marker: counts, the identity of its
outputs and of the stages it read). A rerun skips a stage that is complete, whose inputs are
the ones it finished on and whose outputs still have that identity; it redoes the missing items of
one whose outputs lost shards, and withdraws and redoes one whose inputs changed (and, through
the identities, what follows). A shard healed by a deterministic rerun keeps its content, so the
stages after it do not redo their work. A stage with failed items is not complete: the driver
exits with ``StageFailed`` and a rerun retries exactly those items.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from qgmg import config, orchestrate, resume
from qgmg.card import CARD_FILE, write_card
from qgmg.errors import QgmgError
from qgmg.evaluate import eval_episodes, eval_plan, write_report
from qgmg.optimize.stage2 import item_size
from qgmg.queries import STORED_STREAMS, query_ids, stream_size
from qgmg.records import labels_view
from qgmg.store import Run


class StageFailed(QgmgError):
    """A stage ended with items that failed (or a trainer that failed); a rerun retries them."""


@dataclass
class Context:
    """What every stage needs: the config, the run, how many workers, how to report."""

    cfg: config.Config
    run: Run
    workers: int | None = None  # worker actors; default: the CPUs Ray has / cpus_per_worker
    log: Callable[[str], None] = print
    summaries: dict[str, dict] = field(default_factory=dict)


def open_run(cfg: config.Config, out: str) -> Run:
    """Create the run at ``out`` (or reopen it: the same config and seed resume it)."""
    return Run.create(out, config.to_dict(cfg), cfg.seed)


# --------------------------------------------------------------------------------------------
# Stage bookkeeping
# --------------------------------------------------------------------------------------------


def _finish(
    ctx: Context,
    stage: str,
    summary: dict,
    *,
    planned: int = 1,
    failed: list | None = None,
    committed: int | None = None,
) -> dict:
    """Record how ``stage`` ended; a stage with failed items is recorded incomplete and its
    driver stops with StageFailed naming them (a rerun retries exactly those). ``planned`` and
    ``committed`` count units of output (default: one per item, the failed ones not committed)."""
    failed = failed or []
    ctx.run.compact()  # on S3: the next stage's readers list each records folder, not GET each
    mark = resume.mark_finished(
        ctx.run,
        stage,
        summary,
        planned=planned,
        failed=len(failed),
        committed=planned - len(failed) if committed is None else committed,
    )
    ctx.summaries[stage] = summary
    if failed:
        missing = planned - mark["committed"]
        what = (
            f"{len(failed)} of {planned} item(s) failed"
            if committed is None
            else f"{len(failed)} item(s) failed, {missing} of {planned} not done"
        )
        raise StageFailed(
            f"{stage}: {what} (first: {failed[0].item_id}: {failed[0].error}); "
            f"see failures/{stage}.json, and rerun to retry them"
        )
    return summary


def _fan_out(ctx: Context, stage: str, method: str, items: list[tuple[str, dict]], done: set[str]):
    """Run the items not yet committed on a fresh pool of workers; record failures (and clear
    the record of earlier ones when every item is now committed)."""
    cfg = ctx.cfg
    todo = [(i, p) for i, p in items if i not in done]
    progress = orchestrate.Progress(
        len(items),
        stage,
        sink=lambda snap: ctx.run.write_json("progress.json", snap),
        every_s=cfg.ray.progress_every_s,
    )
    progress.skip(len(items) - len(todo))
    outcomes: list[orchestrate.Outcome] = []
    if todo:
        n_workers = pool_size(ctx, len(todo))
        device = "cuda" if cfg.ray.gpus_per_worker > 0 else "cpu"
        pool = orchestrate.make_pool(
            orchestrate.PoolSpec(
                _worker_class(),
                args=(config.to_dict(cfg), ctx.run.uri, cfg.ray.cpus_per_worker, device),
                n_workers=n_workers,
                num_cpus=cfg.ray.cpus_per_worker,
                num_gpus=cfg.ray.gpus_per_worker,
                max_restarts=cfg.ray.max_retries,
            )
        )
        try:
            outcomes = orchestrate.fan_out(
                pool,
                method,
                todo,
                max_in_flight=max(cfg.ray.max_in_flight, n_workers),
                timeout_s=cfg.ray.task_timeout_s,
                max_retries=cfg.ray.max_retries,
                progress=progress,
            )
        finally:
            orchestrate.close_pool(pool)
    progress.close()
    failed = [o for o in outcomes if not o.ok]
    record = f"failures/{stage}.json"
    if failed:
        ctx.run.write_json(
            record,
            [{"item": o.item_id, "error": o.error, "attempts": o.attempts} for o in failed],
        )
        ctx.log(f"[{stage}] {len(failed)} item(s) failed; see {record}")
        for o in failed[:3]:
            ctx.log(f"  {o.item_id}: {o.error}")
    elif ctx.run.exists(record):
        ctx.run.remove(record)  # every item is committed now: nothing is failing any more
    return outcomes, failed


def _worker_class():
    from qgmg.workers import Worker

    return Worker


# --------------------------------------------------------------------------------------------
# The stages
# --------------------------------------------------------------------------------------------


def interaction_plan(cfg: config.Config) -> list[tuple[str, dict]]:
    """Interaction shards: (shard id, payload with the number of trajectories and world batch)."""
    steps = cfg.interactions.steps_per_trajectory
    n_traj = math.ceil(cfg.interactions.n_interactions / steps)
    per_shard = max(1, cfg.interactions.shard_size // steps)
    items = []
    for i in range(math.ceil(n_traj / per_shard)):
        n = min(per_shard, n_traj - i * per_shard)
        items.append(
            (
                f"i{i:05d}",
                {"shard_id": f"i{i:05d}", "n": n, "batch": min(n, cfg.ray.interaction_batch)},
            )
        )
    return items


def run_interactions(ctx: Context) -> dict:
    """Random interactions for dynamics training, one Zarr shard per task."""
    items = interaction_plan(ctx.cfg)
    outcomes, failed = _fan_out(
        ctx, "interactions", "interactions", items, ctx.run.committed("interactions")
    )
    table = ctx.run.read_table("interactions", columns=["rows", "dropped_unstable"])
    summary = {
        "shards": len(items),
        "interactions": int(np.sum(table.column("rows").to_numpy())),
        "dropped": int(np.sum(table.column("dropped_unstable").to_numpy())),
        # Why, for the shards this run wrote (non-finite, speed, energy: a blow-up; no_start: no
        # collision-free capsule start was found).
        "dropped_this_run": _count(o.result["reasons"] for o in outcomes if o.ok),
    }
    normaliser = None
    if ctx.run.committed("interactions"):
        # The dynamics normaliser's stats, once, in stats.json: computed where and as the
        # trainer would (same task shape, threads and device), so it trains the same model.
        normaliser = {"dynamics": _run_trainer(ctx, "dynamics_normaliser")}
    _write_stats(ctx, normaliser)
    return _finish(ctx, "interactions", summary, planned=len(items), failed=failed)


def _write_stats(ctx: Context, normaliser: dict | None = None) -> None:
    """(Re)write the run's ``stats.json`` (``qgmg.data.stats``: exact statistics of what it
    holds, and the normalisers' stats), after the interactions and when the labels land."""
    from qgmg.data.stats import write_stats

    write_stats(ctx.run, normaliser)


def _generator_normaliser(ctx: Context) -> dict | None:
    """The generator's input scales over the labels, once, for stats.json (None without labels:
    nothing to train on yet). Plain float64 numpy on the driver: no device rounds them."""
    from qgmg import trainers

    if labels_view(ctx.run).num_rows == 0:
        return None
    return {"generator": trainers.generator_normaliser(ctx.cfg, ctx.run)}


def _count(counts) -> dict[str, int]:
    """The sum of several {reason: count} dicts."""
    out: dict[str, int] = {}
    for c in counts:
        for k, n in c.items():
            out[k] = out.get(k, 0) + int(n)
    return out


def query_plan(cfg: config.Config) -> list[tuple[str, dict]]:
    """Queries shards: a few trajectories of one stream per task, rolled in one batched world."""
    per = cfg.ray.trajectories_per_task
    items = []
    for stream in STORED_STREAMS:
        ids = list(range(stream_size(cfg, stream)))
        for i in range(0, len(ids), per):
            sid = f"q-{stream}-{i // per:05d}"
            items.append(
                (sid, {"shard_id": sid, "trajectory_ids": ids[i : i + per], "stream": stream})
            )
    return items


def run_queries(ctx: Context) -> dict:
    """Planning queries (s1, sG, actions) from random pushes, train and test split."""
    items = query_plan(ctx.cfg)
    outcomes, failed = _fan_out(ctx, "queries", "queries", items, ctx.run.committed("queries"))
    table = ctx.run.read_table("queries", columns=["split"])
    splits = table.column("split").to_pylist()
    done = [o for o in outcomes if o.ok]
    dropped = {k: sum(o.result[k] for o in done) for k in ("unstable", "still", "no_start")}
    dropped["unstable_reasons"] = _count(o.result["unstable_reasons"] for o in done)
    summary = {
        "queries": len(splits),
        "train": splits.count("train"),
        "test": splits.count("test"),
        "dropped_this_run": dropped,
    }
    if not failed and (summary["train"] == 0 or summary["test"] == 0):
        raise StageFailed(
            f"queries: need train and test queries, got {summary}: every push of one split was "
            "dropped; more trajectories (queries.n_train_trajectories, n_test_trajectories) or "
            "gentler pushes would help"
        )
    return _finish(ctx, "queries", summary, planned=len(items), failed=failed)


def run_stage1(ctx: Context) -> dict:
    """Stage 1 for every training query."""
    ids = query_ids(ctx.run, "train")
    items = [(q, {"query_id": q}) for q in ids]
    _, failed = _fan_out(ctx, "stage1", "stage1", items, ctx.run.committed("stage1"))
    t = ctx.run.read_table("stage1", columns=["omega_prior", "wall_s"])
    summary = {
        "queries": t.num_rows,
        "failed": len(failed),
        "mean_full_segments": float(np.mean([sum(o) for o in t.column("omega_prior").to_pylist()]))
        if t.num_rows
        else 0.0,
    }
    return _finish(ctx, "stage1", summary, planned=len(items), failed=failed)


def pool_size(ctx: Context, n_items: int) -> int:
    """The worker actors a fan-out of ``n_items`` gets: ``ctx.workers``, else the CPUs Ray has
    over ``ray.cpus_per_worker`` (one without a Ray connection); never more than the items."""
    import ray

    n = ctx.workers
    if not n:
        cpus = ray.cluster_resources().get("CPU", 1) if ray.is_initialized() else 1
        n = max(1, int(cpus // ctx.cfg.ray.cpus_per_worker))
    return max(1, min(n, n_items))


def run_stage2(ctx: Context) -> dict:
    """Stage 2 for every query that has a stage-1 prior, in groups of queries a worker runs
    side by side (``ray.lockstep_episodes`` episodes in a query's first round)."""
    t = ctx.run.read_table("stage1", columns=["query_id", "omega_prior"])
    prior = dict(
        zip(t.column("query_id").to_pylist(), t.column("omega_prior").to_pylist(), strict=True)
    )
    done = ctx.run.committed("stage2")
    todo = sorted(q for q in prior if q not in done)
    per = item_size(ctx.cfg.stage2, ctx.cfg.ray.lockstep_episodes, ctx.cfg.ray.stage2_item_batches)
    items = [
        (g[0], {"queries": [{"query_id": q, "omega_prior": prior[q]} for q in g]})
        for g in orchestrate.lockstep_groups(todo, per, pool_size(ctx, len(todo)))
    ]
    _, failed = _fan_out(ctx, "stage2", "stage2", items, set())
    t2 = ctx.run.read_table("stage2", columns=["omega_star", "n_mpc", "feasible"])
    feasible = t2.column("feasible").to_pylist()
    stars = [o for o, ok in zip(t2.column("omega_star").to_pylist(), feasible, strict=True) if ok]
    summary = {
        "queries": t2.num_rows,
        "labels": len(stars),
        "infeasible": t2.num_rows - len(stars),
        "failed": len(ctx.run.committed("stage1") - ctx.run.committed("stage2")),
        "mean_full_segments": float(np.mean([sum(o) for o in stars])) if stars else 0.0,
        "mpc_episodes": int(np.sum(t2.column("n_mpc").to_numpy())) if t2.num_rows else 0,
    }
    _write_stats(ctx, _generator_normaliser(ctx))
    return _finish(ctx, "stage2", summary, planned=len(prior), failed=failed, committed=t2.num_rows)


def _trainer_task(fn_name: str, cfg_dict: dict, run_uri: str, threads: int) -> dict:
    import ray

    from qgmg import trainers
    from qgmg.orchestrate import cap_threads

    cap_threads(threads)
    # The device is what Ray gave this task, not what was asked for: a GPU is used exactly when
    # one was reserved (and the trainer reports it).
    device = "cuda" if ray.get_gpu_ids() else "cpu"
    return getattr(trainers, fn_name)(config.from_dict(cfg_dict), Run.open(run_uri), device=device)


def _run_trainer(ctx: Context, fn_name: str) -> dict:
    import ray

    cfg = ctx.cfg
    gpus = (
        cfg.ray.trainer_gpus if ray.cluster_resources().get("GPU", 0) >= cfg.ray.trainer_gpus else 0
    )
    cpus = min(cfg.ray.trainer_cpus, max(1, int(ray.cluster_resources().get("CPU", 1))))
    task = ray.remote(_trainer_task).options(num_cpus=cpus, num_gpus=gpus, max_retries=1)
    ref = task.remote(fn_name, config.to_dict(cfg), ctx.run.uri, cpus)
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as e:
        if isinstance(e.cause, QgmgError):  # the run's data or config, not a bug: one line
            raise StageFailed(f"{fn_name}: {e.cause}") from None
        raise


def run_train_dynamics(ctx: Context) -> dict:
    """Train the GNN dynamics model on the stored interactions."""
    summary = _run_trainer(ctx, "train_dynamics")
    return _finish(ctx, "train_dynamics", summary)


def run_train_generator(ctx: Context) -> dict:
    """Train the diffusion model generator on queries joined with stage-2 omega*."""
    summary = _run_trainer(ctx, "train_generator")
    return _finish(ctx, "train_generator", summary)


def run_evaluate(ctx: Context) -> dict:
    """Closed-loop MPC on held-out queries with every method."""
    planned = len(eval_episodes(ctx.run, ctx.cfg))
    items = eval_plan(ctx.run, ctx.cfg, lambda n: pool_size(ctx, n))
    _, failed = _fan_out(ctx, "evaluate", "evaluate", items, set())
    rows = ctx.run.rows("eval")
    done = ctx.run.read_table("eval", columns=["episode"]).column("episode").unique()
    summary = {"episodes": len(done), "rows": rows, "failed": len(failed)}
    return _finish(ctx, "evaluate", summary, planned=planned, failed=failed, committed=len(done))


def run_report(ctx: Context) -> dict:
    """report.md and plots from the eval table."""
    summary = write_report(ctx.run, ctx.cfg)
    return _finish(ctx, "report", summary)


STAGE_FUNCS: dict[str, Callable[[Context], dict]] = {
    "interactions": run_interactions,
    "train_dynamics": run_train_dynamics,
    "queries": run_queries,
    "stage1": run_stage1,
    "stage2": run_stage2,
    "train_generator": run_train_generator,
    "evaluate": run_evaluate,
    "report": run_report,
}


def run_stages(ctx: Context, stages: list[str] | None = None, *, force: bool = False) -> dict:
    """Run ``stages`` (default: all) in order, skipping fresh ones; returns per-stage summaries
    with wall times. Holds the run's lock throughout: a second driver is refused."""
    wanted = list(resume.STAGES) if stages is None else stages
    unknown = [s for s in wanted if s not in resume.STAGES]
    if unknown:
        raise StageFailed(
            f"unknown stage(s) {unknown}; expected some of {', '.join(resume.STAGES)}"
        )
    timings: dict[str, float] = {}
    with ctx.run.lock():
        # Markers of an earlier qgmg named files by their full path: read in today's names.
        upgraded = resume.upgrade_markers(ctx.run)
        if upgraded:
            ctx.log(f"markers upgraded to run-relative identities: {', '.join(upgraded)}")
        for stage in resume.STAGES:
            if stage not in wanted:
                continue
            mark = resume.marker(ctx.run, stage)
            if not force and resume.is_fresh(ctx.run, stage):
                ctx.log(f"[{stage}] up to date, skipped")
                ctx.summaries[stage] = {"skipped": True}
                continue
            if mark is not None and (force or not resume.inputs_match(ctx.run, stage, mark)):
                ctx.log(f"[{stage}] inputs changed: withdrawing its old outputs")
                resume.invalidate(ctx.run, stage)
            resume.mark_started(ctx.run, stage)
            ctx.log(f"[{stage}] running")
            t0 = time.perf_counter()
            summary = STAGE_FUNCS[stage](ctx)
            timings[stage] = round(time.perf_counter() - t0, 2)
            ctx.log(f"[{stage}] done in {timings[stage]:.1f} s: {summary}")
            resume.note_time(ctx.run, stage, timings[stage], _ray_cpus())
            write_card(ctx.run)  # the dataset card says what the run holds after each stage
        if not ctx.run.exists(CARD_FILE):  # a run from before the card, every stage skipped
            write_card(ctx.run)
    return {"stages": ctx.summaries, "stages_s": timings}


def _ray_cpus() -> float | None:
    """The CPUs of the Ray cluster this driver is connected to (None without Ray)."""
    import ray

    return ray.cluster_resources().get("CPU") if ray.is_initialized() else None


# --------------------------------------------------------------------------------------------
# Entry point shared by jobs/*.py and the CLI
# --------------------------------------------------------------------------------------------


def add_job_arguments(parser: Any) -> None:
    """The options every job takes: config, output URI, Ray address, workers."""
    config.add_arguments(parser)
    parser.add_argument("--out", required=True, help="run folder or URI (e.g. runs/NAME, s3://...)")
    parser.add_argument(
        "--address",
        default=None,
        help="Ray address: 'local' (a private 2-CPU cluster), 'auto' (the cluster this runs in), "
        "or host:port; default: auto under 'ray job submit', else local",
    )
    parser.add_argument("--workers", type=int, default=None, help="worker actors (default: CPUs)")
    parser.add_argument("--force", action="store_true", help="rerun stages even if up to date")


def job_main(
    stages: list[str] | None, argv: list[str] | None = None, prog: str | None = None
) -> int:
    """Parse job arguments, start Ray, run the given stages (None: all); a user-caused error is
    one line and exit status 2 (``qgmg.errors.run_guarded``)."""
    import argparse

    from qgmg.errors import run_guarded

    parser = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    add_job_arguments(parser)
    parser.add_argument("--debug", action="store_true", help="show the traceback of every error")
    args = parser.parse_args(argv)
    return run_guarded(lambda: run_from_args(args, stages), parser.prog, args.debug)


def run_from_args(args: Any, stages: list[str] | None) -> int:
    """Run stages for parsed ``add_job_arguments`` options; prints where the outputs are."""
    cfg = config.from_arguments(args)
    address = args.address or orchestrate.default_address()
    orchestrate.init_ray(
        address, num_cpus=cfg.ray.num_cpus, object_store_gib=cfg.ray.object_store_gib
    )
    run = open_run(cfg, args.out)
    ctx = Context(cfg=cfg, run=run, workers=args.workers)
    t0 = time.perf_counter()
    result = run_stages(ctx, stages, force=args.force)
    result["wall_s"] = round(time.perf_counter() - t0, 2)
    run.write_json(f"stages/last-{'-'.join(stages) if stages else 'all'}.json", result)
    print(f"run: {args.out}")
    if resume.marker(run, "report") is not None and (stages is None or "report" in stages):
        print(f"report: {run.path('eval/report.md', mkdir=False)}")
    return 0
