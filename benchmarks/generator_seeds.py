"""The generator's spread over training seeds, and its learning curve over the labels.

    python -m benchmarks.generator_seeds --run runs/demo --seeds 3 [--json]
    python -m benchmarks.generator_seeds --run runs/demo --fractions 0.25,0.5,1 [--json]

``--seeds S`` retrains the generator on the run's labels with training seeds ``seed + i``
(i = 0 .. S-1; i = 0 is the run's own model, whose evaluation episodes are reused) and
evaluates both generator methods on the run's test queries (the test stream: for final figures
only), pairing them with the run's own ``full``, ``minimal`` and ``contact`` episodes: those plan
with the same MPPI seeds, so rerunning them would repeat them exactly. It prints a line per seed
and a last line with the mean and standard deviation over seeds of the paper's generator's
speedup and cost gap (the hybrid's under ``hybrid``).

``--fractions`` trains the generator (training seed = the run's) on nested subsets of whole
training trajectories holding those fractions of the labels, and evaluates each on the same
validation queries (``--trajectories`` of the validation stream, default all of it), beside
``full``, ``minimal``, ``mode`` and ``contact`` run once on them: cost and speedup per fraction,
and whether the paper's generator's cost against ``contact`` falls with more labels (a line in
log(labels), extrapolated to where it would reach zero). Models go to ``--out`` (default a
temporary folder); nothing is written to the run.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import require_at_least_one
from benchmarks.fresh_queries import stream_items, summarise
from benchmarks.workers import run_on_workers
from qgmg import config
from qgmg.evaluate import GENERATORS
from qgmg.queries import stream_size
from qgmg.records import labels_view
from qgmg.store import Run

# What one generator method's line holds (qgmg.evaluate.versus's figures).
FIGURES = ("speedup", "cost_gap", "gap_ci_high", "generator_minus_contact")
FIXED = ("full", "minimal", "mode", "contact")


def _episodes(
    cfg: config.Config,
    run: Run,
    stream: str,
    n_traj: int,
    jobs: dict[str, tuple[tuple[str, ...], str | None]],
    timed: int,
    workers: int,
) -> dict[str, list[dict]]:
    """Rows per job ``{name: (methods, generator checkpoint or None: the run's)}`` on the
    queries of the stream's first ``n_traj`` trajectories, the first ``timed`` queries' episodes
    planned alone; every job in one fan-out, one pool of workers."""
    items = [
        item
        for name, (methods, ckpt) in jobs.items()
        for item in stream_items(
            cfg, run, stream, range(n_traj), methods, timed, ckpt, tag=f"{name}:"
        )
    ]
    outcomes = run_on_workers(cfg, run.uri, "fresh_queries", items, workers)
    rows: dict[str, list[dict]] = {name: [] for name in jobs}
    for o in outcomes:
        if not o.ok:
            print(f"{o.item_id}: {o.error}", file=sys.stderr)
            continue
        rows[o.item_id.split(":", 1)[0]] += o.result
    return rows


def _figures(rows: list[dict], cfg: config.Config) -> dict[str, Any]:
    """The headline figures of both generator methods over ``rows``."""
    figures = summarise(rows, cfg)
    hybrid = figures.get("hybrid", {})
    return {
        **{k: figures.get(k) for k in FIGURES},
        "minimal_over_full_cost": figures.get("minimal_over_full_cost"),
        "n_queries": figures["n_queries"],
        "methods": figures["methods"],
        "hybrid": {k: hybrid.get(k) for k in FIGURES},
    }


def _train(
    cfg: config.Config, run: Run, folder: Path, seed: int, fraction: float
) -> tuple[dict, str]:
    """Train a generator into ``folder``; its trainer summary and its checkpoint file."""
    from qgmg.orchestrate import cap_threads
    from qgmg.trainers import generator_checkpoint, train_generator

    cap_threads(cfg.ray.trainer_cpus)
    folder.mkdir(parents=True, exist_ok=True)
    summary = train_generator(cfg, run, seed=seed, fraction=fraction, out=folder)
    return summary, str(generator_checkpoint(folder))


def _mean_sd(values: list[float]) -> tuple[float, float]:
    v = np.array([x for x in values if x is not None], float)
    if not len(v):
        return math.nan, math.nan
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0


def _print(line: dict, as_json: bool) -> None:
    print(json.dumps(line) if as_json else line, flush=True)


def seed_spread(args: argparse.Namespace, cfg: config.Config, run: Run, out: Path) -> dict:
    """A line per training seed on the run's test queries, then their mean and spread."""
    rows = run.read_table("eval").to_pylist()
    if not rows:
        raise SystemExit(f"{args.run}: the eval table is empty; run the evaluate stage first")
    own = [r for r in rows if r["method"] in GENERATORS]
    baseline = [r for r in rows if r["method"] not in GENERATORS]
    test_ids = {r["query_id"] for r in baseline}
    t0 = time.perf_counter()
    seeds = [cfg.seed + i for i in range(args.seeds)]
    retrain = seeds[1:] if own else seeds  # the run's own model: its evaluation episodes
    jobs = {}
    for seed in retrain:
        jobs[f"seed-{seed}"] = (GENERATORS, _train(cfg, run, out / f"seed-{seed}", seed, 1.0)[1])
    n_traj, timed = stream_size(cfg, "test"), cfg.eval.n_alone
    found = _episodes(cfg, run, "test", n_traj, jobs, timed, args.workers) if jobs else {}
    per_seed = []
    for seed in seeds:
        mine = found.get(f"seed-{seed}")
        gen_rows = own if mine is None else [r for r in mine if r["query_id"] in test_ids]
        line = {
            "seed": seed,
            "model": "the run's" if mine is None else "retrained",
            **_figures(baseline + gen_rows, cfg),
        }
        per_seed.append(line)
        _print(line, args.json)
    last: dict[str, Any] = {"bench": "generator_seeds", "seeds": args.seeds}
    for part, src in (("", lambda ln: ln), ("hybrid", lambda ln: ln["hybrid"])):
        figs = {}
        for key in ("speedup", "cost_gap", "generator_minus_contact"):
            mean, sd = _mean_sd([src(ln)[key] for ln in per_seed])
            figs[f"{key}_mean"], figs[f"{key}_sd"] = mean, sd
        if part:
            last[part] = figs
        else:
            last.update(figs)
    last["wall_s"] = round(time.perf_counter() - t0, 1)
    _print(last, True)
    return last


def curve(args: argparse.Namespace, cfg: config.Config, run: Run, out: Path) -> dict:
    """The paper's generator and the hybrid on validation queries, trained on growing shares
    of the labels; the fixed methods run once."""
    fractions = _fractions(args.fractions)
    n_traj = args.trajectories or stream_size(cfg, "validation")
    timed = cfg.eval.n_alone if args.timed is None else args.timed
    t0 = time.perf_counter()
    jobs: dict[str, tuple[tuple[str, ...], str | None]] = {"fixed": (FIXED, None)}
    labels = {}
    for f in fractions:
        if f == 1.0 and not args.retrain:  # the run's own model was trained on every label
            jobs[f"{f:g}"], labels[f] = (GENERATORS, None), labels_view(run).num_rows
        else:
            summary, ckpt = _train(cfg, run, out / f"fraction-{f:g}", cfg.seed, f)
            jobs[f"{f:g}"], labels[f] = (GENERATORS, ckpt), int(summary["examples"])
    found = _episodes(cfg, run, "validation", n_traj, jobs, timed, args.workers)
    points = []
    for f in fractions:
        line = {
            "fraction": f,
            "labels": labels[f],
            **_figures(found["fixed"] + found[f"{f:g}"], cfg),
        }
        points.append(line)
        _print(line, args.json)
    last = {
        "bench": "generator_curve",
        "stream": "validation",
        "trajectories": [0, n_traj],
        "fractions": fractions,
        "labels": [p["labels"] for p in points],
        **{k: [p[k] for p in points] for k in ("speedup", "cost_gap", "generator_minus_contact")},
        "hybrid": {
            k: [p["hybrid"][k] for p in points]
            for k in ("speedup", "cost_gap", "generator_minus_contact")
        },
        "labels_to_match_contact": _extrapolate(
            [p["labels"] for p in points], [p["generator_minus_contact"] for p in points]
        ),
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    _print(last, True)
    return last


def _extrapolate(labels: list[int], diffs: list[float | None]) -> float | None:
    """Labels at which a line in log(labels) through (labels, generator − contact) reaches 0;
    None when there are fewer than two points or the line does not fall."""
    pts = [(math.log(n), d) for n, d in zip(labels, diffs, strict=True) if d is not None and n > 0]
    if len({x for x, _ in pts}) < 2:
        return None
    slope, intercept = np.polyfit([x for x, _ in pts], [d for _, d in pts], 1)
    if slope >= 0:
        return None
    return float(math.exp(-intercept / slope))


def _fractions(text: str) -> list[float]:
    try:
        values = sorted({float(x) for x in text.split(",") if x.strip()})
    except ValueError:
        raise SystemExit(f"--fractions {text!r}: expected comma-separated numbers") from None
    if not values or not all(0.0 < v <= 1.0 for v in values):
        raise SystemExit(f"--fractions {text!r}: expected numbers in (0, 1], e.g. 0.25,0.5,1")
    return values


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a finished run folder")
    ap.add_argument("--seeds", type=int, default=3, help="training seeds (the first: the run's)")
    ap.add_argument("--fractions", default=None, help="the learning curve: e.g. 0.25,0.5,1")
    ap.add_argument(
        "--trajectories", type=int, default=None, help="validation trajectories (curve)"
    )
    ap.add_argument("--timed", type=int, default=None, help="queries planned alone (curve)")
    ap.add_argument(
        "--retrain", action="store_true", help="curve: retrain fraction 1 too (default: reuse)"
    )
    ap.add_argument("--out", default=None, help="folder for the retrained models (default: temp)")
    ap.add_argument("--workers", type=int, default=2, help="worker processes (one CPU each)")
    ap.add_argument("--json", action="store_true", help="print JSON lines")
    args = ap.parse_args(argv)
    require_at_least_one(ap, args, "seeds", "workers")
    run = Run.open(args.run)
    cfg = config.from_dict(run.config)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out or tmp)
        if args.fractions is not None:
            return curve(args, cfg, run, out)
        return seed_spread(args, cfg, run, out)


if __name__ == "__main__":
    main()
