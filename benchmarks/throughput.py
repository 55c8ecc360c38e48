"""Labels per core-hour: stage 1 + stage 2 with the settings before and after, in one run.

    python -m benchmarks.throughput --run runs/demo --json [--queries 48] [--seeds 2]

On the first ``--queries`` training queries of a finished run (its dynamics model for both), each
setting labels every query: stage 1 (CMA-ES) then stage 2 (Algorithm 1, its episodes in
lockstep), with nothing stored. ``old`` is the run's config with ``--old`` overrides (default:
the local preset's planner before the iCEM-style sampler), ``new`` the run's config with
``--new`` overrides (default: none). The paper's one-episode stage-2 rule against the evidence
rule, same planner: ``--old stage2.rule=paper`` on a run whose config has
``stage2.rule=evidence`` (or ``--old stage2.rule=paper --new stage2.rule=evidence`` on any
run); ``--old`` replaces the default planner overrides, it does not add to them. Items of the
two alternate on ``--workers`` one-thread processes, so a machine that slows mid-run slows both
alike. Core-hours are the processes' CPU time. Each label set is then audited as
``benchmarks.labels`` does: omega* against full resolution 1^K, each with ``--seeds`` fresh
MPPI seeds under the planner that made the label; the regret is cost(omega*) - cost(1^K), with
its 95% interval over trajectories, and ``label_minus_contact_mm`` is cost(omega*) -
cost(contact) on the same seeds. The last line:

    {"bench": "throughput", "old_labels_per_core_hour": .., "new_labels_per_core_hour": ..,
     "ratio": .., "new_regret": .., "new_regret_ci_high": .., "new_moved_over_unmoved": ..}
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from typing import Any

import numpy as np

from benchmarks import require_at_least_one
from benchmarks.labels import class_ratio, label_regret, mean_costs, paired_figures
from qgmg import config

# The local preset's planner before the iCEM-style sampler: white noise, 32 samples, 4 + 2.
BEFORE = (
    "plan.samples=32",
    "plan.iters_first=4",
    "plan.iters_after=2",
    "plan.noise_beta=0",
    "plan.elites=0",
    "plan.noise_decay=1",
)

_WORKERS: dict[str, Any] = {}


def _init(configs: dict[str, dict], run_uri: str) -> None:
    import torch

    from qgmg.workers import Worker

    torch.set_num_threads(1)
    for name, cfg_dict in configs.items():
        _WORKERS[name] = Worker(cfg_dict, run_uri, threads=1)


def _label(job: tuple[str, list[str]]) -> dict:
    """One setting's stage 1 and stage 2 for a group of queries, and the CPU time they took."""
    from qgmg import records

    name, ids = job
    w = _WORKERS[name]
    queries = [records.query_from(w.run.load_query(q)) for q in ids]
    c0 = time.process_time()
    priors = [w.prior(q).omega_prior for q in queries]
    c1 = time.process_time()
    labels = w.label(queries, priors)
    return {
        "setting": name,
        "query_ids": ids,
        "feasible": [bool(lab.feasible) for lab in labels],
        "omega_star": [lab.result.omega_star.tolist() for lab in labels],
        # n_mpc counts the episodes run under either rule (R per candidate under the paper's).
        "n_mpc": sum(lab.result.n_mpc for lab in labels),
        "stage1_cpu_s": c1 - c0,
        "stage2_cpu_s": time.process_time() - c1,
    }


def _audit(job: tuple[str, dict]) -> list[dict]:
    """``audit_rows`` of the setting's labels, with the setting's planner."""
    from benchmarks.audit import audit_rows

    name, payload = job
    return [{**row, "setting": name} for row in audit_rows(_WORKERS[name], payload)]


def interleave(a: list, b: list) -> list:
    """a0, b0, a1, b1, ...: the two settings' items alternate, the longer list's rest last."""
    out = []
    for i in range(max(len(a), len(b))):
        out += [x[i] for x in (a, b) if i < len(x)]
    return out


def summarise(name: str, labelled: list[dict], audited: list[dict], cfg: config.Config, classes):
    """A setting's line: labels, CPU, labels per core-hour, the audit's regret and class ratio."""
    from qgmg.evaluate import bootstrap_ci, trajectories

    mine = [r for r in labelled if r["setting"] == name]
    feasible = {
        q: star
        for r in mine
        for q, ok, star in zip(r["query_ids"], r["feasible"], r["omega_star"], strict=True)
        if ok
    }
    cpu1 = sum(r["stage1_cpu_s"] for r in mine)
    cpu2 = sum(r["stage2_cpu_s"] for r in mine)
    rows = [r for r in audited if r["setting"] == name]
    qs, regret = label_regret(rows)
    vs_contact = paired_figures(mean_costs(rows), "star", "contact", cfg, seed_offset=3)
    ci = bootstrap_ci(regret, np.mean, cfg.eval.bootstrap, cfg.seed, groups=trajectories(qs))
    hours = (cpu1 + cpu2) / 3600
    return {
        "bench": "throughput_setting",
        "setting": name,
        "queries": sum(len(r["query_ids"]) for r in mine),
        "labels": len(feasible),
        "mpc_episodes": sum(r["n_mpc"] for r in mine),
        "stage1_cpu_s": round(cpu1, 1),
        "stage2_cpu_s": round(cpu2, 1),
        "labels_per_core_hour": round(len(feasible) / hours, 1) if hours else None,
        "mean_full_segments": round(float(np.mean([sum(s) for s in feasible.values()])), 2)
        if feasible
        else None,
        "regret_mm": round(1000 * float(regret.mean()), 2) if len(regret) else None,
        "regret_ci_mm": [round(1000 * v, 2) for v in ci],
        "label_minus_contact_mm": round(1000 * vs_contact["mean"], 2)
        if vs_contact["mean"] is not None
        else None,
        "label_minus_contact_ci_mm": [round(1000 * v, 2) for v in vs_contact["ci"]]
        if vs_contact["ci"]
        else None,
        "moved_over_unmoved": round(
            class_ratio(list(feasible.values()), [classes[q] for q in feasible]), 2
        )
        if feasible
        else None,
    }


def _m(mm: float | None) -> float | None:
    """Millimetres as metres (None stays None)."""
    return mm / 1000 if mm is not None else None


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a run folder with a trained dynamics model")
    ap.add_argument("--queries", type=int, default=48, help="training queries labelled")
    ap.add_argument("--seeds", type=int, default=2, help="fresh MPPI seeds per omega (audit)")
    ap.add_argument("--group", type=int, default=8, help="queries side by side per item")
    ap.add_argument("--workers", type=int, default=2, help="processes (one thread each)")
    ap.add_argument("--old", action="append", default=None, metavar="KEY=VALUE")
    ap.add_argument("--new", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", action="store_true", help="JSON lines")
    args = ap.parse_args(argv)
    require_at_least_one(ap, args, "queries", "seeds", "group", "workers")

    from qgmg.store import Run

    run = Run.open(args.run)
    base = run.config
    old = config.override(config.from_dict(base), list(args.old or BEFORE))
    new = config.override(config.from_dict(base), args.new)
    configs = {"old": config.to_dict(old), "new": config.to_dict(new)}
    qrows = run.read_table("queries", columns=["query_id", "split", "query_class"]).to_pylist()
    train = sorted(r["query_id"] for r in qrows if r["split"] == "train")[: args.queries]
    if not train:
        raise SystemExit(f"{args.run}: no training queries")
    classes = {r["query_id"]: r["query_class"] for r in qrows}
    chunks = [train[i : i + args.group] for i in range(0, len(train), args.group)]

    def emit(row: dict) -> None:
        print(json.dumps(row) if args.json else row, flush=True)

    ctx = get_context("spawn")
    with ProcessPoolExecutor(
        args.workers, mp_context=ctx, initializer=_init, initargs=(configs, run.uri)
    ) as ex:
        jobs = interleave([("old", c) for c in chunks], [("new", c) for c in chunks])
        labelled = []
        for i, res in enumerate(ex.map(_label, jobs)):
            labelled.append(res)
            print(f"[throughput] labelled {i + 1}/{len(jobs)} items", file=sys.stderr)
        per = max(1, old.ray.lockstep_episodes // (3 * args.seeds))  # queries per item
        audits = {}
        for name in ("old", "new"):
            stars = {
                q: s
                for r in labelled
                if r["setting"] == name
                for q, ok, s in zip(r["query_ids"], r["feasible"], r["omega_star"], strict=True)
                if ok
            }
            ids = sorted(stars)
            parts = [ids[i : i + per] for i in range(0, len(ids), per)]
            audits[name] = [
                (
                    name,
                    {
                        "query_ids": c,
                        "seeds": args.seeds,
                        "omega_star": {q: stars[q] for q in c},
                        "contact": True,
                    },
                )
                for c in parts
            ]
        jobs = interleave(audits["old"], audits["new"])
        audited = []
        for i, rows in enumerate(ex.map(_audit, jobs)):
            audited += rows
            print(f"[throughput] audited {i + 1}/{len(jobs)} items", file=sys.stderr)
    lines = {
        n: summarise(n, labelled, audited, c, classes) for n, c in (("old", old), ("new", new))
    }
    for line in lines.values():
        emit(line)
    o, n = lines["old"], lines["new"]
    out = {
        "bench": "throughput",
        "queries": len(train),
        "old_labels_per_core_hour": o["labels_per_core_hour"],
        "new_labels_per_core_hour": n["labels_per_core_hour"],
        "ratio": round(n["labels_per_core_hour"] / o["labels_per_core_hour"], 2)
        if o["labels_per_core_hour"] and n["labels_per_core_hour"]
        else None,
        "new_regret": n["regret_mm"] / 1000 if n["regret_mm"] is not None else None,
        "new_regret_ci_high": n["regret_ci_mm"][1] / 1000,
        "new_moved_over_unmoved": n["moved_over_unmoved"],
        "eps_tol": new.stage2.eps_tol,
        "old_regret": o["regret_mm"] / 1000 if o["regret_mm"] is not None else None,
        "old_moved_over_unmoved": o["moved_over_unmoved"],
        "new_label_minus_contact": _m(n["label_minus_contact_mm"]),
        "old_label_minus_contact": _m(o["label_minus_contact_mm"]),
        "new_overrides": args.new,
        "old_overrides": list(args.old or BEFORE),
    }
    emit(out)
    return out


if __name__ == "__main__":
    main()
