"""Does the generator fit its own labels? Agreement of sampled ω with ω*, beside the contact rule.

    python -m benchmarks.generator_fit --run runs/demo [--json]
    python -m benchmarks.generator_fit --run runs/demo --retrain --set generator.readout=max

Loads the run's generator (``models/generator/best.pt``) and its labels, splits them as the
generator's trainer did (``qgmg.models.generator_split.train_split`` under the checkpoint's
config), samples the ω a planner uses for each query (the per-segment majority of
``generator.votes`` samples of ``generator.sample_steps`` reverse steps, seeded) and prints one
line per split (``train``, ``validation``) of ``qgmg.models.fit.fit_figures``: ``agreement``
(per-segment agreement with ω*), ``contact_rule_agreement`` (the same for
``qgmg.queries.contact_omega``), ``keep_contact`` / ``labels_keep_contact`` (share of queries whose
ω / ω* keeps the contact segment) and ``segment_freq`` / ``labels_segment_freq``. A line per split
of the per-segment classifier baseline (``qgmg.models.segment_classifier``: the same network
and readout, BCE on ω*, threshold chosen on validation) follows, with ``"model":
"classifier"``; ``--no-classifier`` skips it.

``--retrain`` first trains a generator of the run's config with the ``--set`` overrides into
``--out`` (default a temporary folder; never into the run) and measures that one instead. With
``--seeds N`` it trains N, with training seeds ``seed`` .. ``seed + N - 1`` (each its own
initial weights and its own held-out trajectories), prints each one's lines (``"train_seed"``)
and then, per model and split, a ``"train_seed": "pooled"`` line of the figures over all N
held-out sets together: with ~16 held-out labels one split's agreement moves in steps of 1/128,
so a setting is compared on the pooled lines. ``--votes`` measures with another number of
samples per ω than the config's. Tune on the validation lines only.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from qgmg import config
from qgmg.models.fit import contact_omegas, fit_figures, sample_omegas

SPLITS = ("train", "validation")


def measure(
    gen: Any, data: Any, tree: Any, seed: int = 0, votes: int | None = None
) -> list[dict[str, Any]]:
    """A ``fit_figures`` line per split of ``data`` (a ``GeneratorData``) for the generator
    ``gen``, split by the generator's own config, sampled as planning samples (``votes``
    samples per ω; None: the config's). Each line keeps its ω (``"_omegas"``) for pooling."""
    from qgmg.models.generator_split import train_split

    cfg = gen.cfg
    positions = gen.layout.query_positions(data.s1, data.sg, data.ee1, data.eeg)
    contact = contact_omegas(tree, cfg, np.asarray(data.s1), np.asarray(data.ee1))
    labels = np.asarray(data.omega_star, np.int8)
    g = cfg.generator
    votes = g.votes if votes is None else int(votes)
    lines = []
    for split, rows in zip(SPLITS, train_split(data, cfg), strict=True):
        if not len(rows):
            continue
        t0 = time.perf_counter()
        sampled = sample_omegas(gen, positions[rows], votes, g.sample_steps, seed)
        lines.append(
            {
                "bench": "generator_fit",
                "model": "generator",
                "split": split,
                **fit_figures(sampled, labels[rows], contact[rows]),
                "readout": g.readout,
                "target": g.target,
                "segment_token": g.segment_token,
                "votes": votes,
                "sample_steps": g.sample_steps,
                "wall_s": round(time.perf_counter() - t0, 2),
                "_omegas": (sampled, labels[rows], contact[rows]),
            }
        )
    return lines


def pooled(lines: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (model, split, votes), ``fit_figures`` over the ω of every line together (the
    held-out sets of several training seeds), marked ``"train_seed": "pooled"``."""

    def key_of(ln: dict[str, Any]) -> tuple:
        return ln["model"], ln["split"], ln.get("votes")

    out = []
    for key in dict.fromkeys(key_of(ln) for ln in lines):
        part = [ln for ln in lines if key_of(ln) == key]
        columns = zip(*(ln["_omegas"] for ln in part), strict=True)
        sampled, labels, contact = (np.concatenate(c) for c in columns)
        first = {k: v for k, v in part[0].items() if k in ("readout", "target")}
        out.append(
            {
                "bench": "generator_fit",
                "model": key[0],
                "split": key[1],
                "train_seed": "pooled",
                "n_seeds": len(part),
                "votes": key[2],
                **fit_figures(sampled, labels, contact),
                **first,
            }
        )
    return out


def measure_classifier(
    data: Any, layout: Any, tree: Any, cfg: config.Config, epochs: int
) -> list[dict[str, Any]]:
    """The classifier baseline's ``fit_figures`` per split, trained on the training split."""
    from qgmg.models.segment_classifier import train_classifier

    t0 = time.perf_counter()
    clf = train_classifier(data, layout, cfg, epochs=epochs)
    train_s = time.perf_counter() - t0
    positions = layout.query_positions(data.s1, data.sg, data.ee1, data.eeg)
    contact = contact_omegas(tree, cfg, np.asarray(data.s1), np.asarray(data.ee1))
    labels = np.asarray(data.omega_star, np.int8)
    lines = []
    for split, rows in zip(SPLITS, (clf.train_idx, clf.val_idx), strict=True):
        if not len(rows):
            continue
        omegas = (clf.predict(positions[rows]), labels[rows], contact[rows])
        lines.append(
            {
                "bench": "generator_fit",
                "model": "classifier",
                "split": split,
                **fit_figures(*omegas),
                "readout": cfg.generator.readout,
                "threshold": clf.threshold,
                "epochs": epochs,
                "train_s": round(train_s, 1),
                "_omegas": omegas,
            }
        )
    return lines


def _retrain(cfg: config.Config, run: Any, out: Path) -> tuple[Any, dict]:
    """Train a generator of ``cfg`` (its seed the training seed) on the run's labels into
    ``out``; it and its summary."""
    from qgmg.orchestrate import cap_threads
    from qgmg.trainers import load_generator, train_generator

    cap_threads(cfg.ray.trainer_cpus)
    out.mkdir(parents=True, exist_ok=True)
    summary = train_generator(cfg, run, out=out)
    return load_generator(out), summary


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a run folder with labels and a generator")
    ap.add_argument("--retrain", action="store_true", help="train a generator first (see --set)")
    ap.add_argument(
        "--set", dest="overrides", action="append", default=[], help="section.key=value"
    )
    ap.add_argument("--out", default=None, help="--retrain's folder (default: temporary)")
    ap.add_argument("--seed", type=int, default=0, help="the samples' seed")
    ap.add_argument(
        "--seeds",
        type=int,
        default=1,
        help="with --retrain: train this many, training seeds config seed + 0..N-1, and pool",
    )
    ap.add_argument(
        "--votes",
        default=None,
        help="samples per ω, one or a comma list (each measured; default: the config's)",
    )
    ap.add_argument("--classifier-epochs", type=int, default=60, help="classifier epochs")
    ap.add_argument("--no-classifier", action="store_true", help="skip the classifier baseline")
    ap.add_argument("--json", action="store_true", help="print JSON lines")
    args = ap.parse_args(argv)
    from qgmg.models.checkpoint import GENERATOR_CKPT
    from qgmg.models.generator import ModelGenerator
    from qgmg.sim.tree import make_tree
    from qgmg.store import Run
    from qgmg.trainers import generator_data

    if args.seeds < 1 or (args.seeds > 1 and not args.retrain):
        ap.error(f"--seeds {args.seeds}: expected 1, or more with --retrain")
    try:
        votes = [None] if args.votes is None else [int(v) for v in args.votes.split(",")]
    except ValueError:
        votes = [0]
    if min(v or 1 for v in votes) < 1:
        ap.error(f"--votes {args.votes!r}: expected integers >= 1, comma-separated")
    if args.overrides and not args.retrain:
        ap.error("--set needs --retrain (the run's model is measured as it is)")
    run = Run.open(args.run)
    data = generator_data(run)
    lines: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.seeds):
            if args.retrain:
                cfg = config.override(config.from_dict(run.config), args.overrides)
                cfg = dataclasses.replace(cfg, seed=cfg.seed + i)
                out = Path(args.out or tmp) / (f"seed{cfg.seed}" if args.seeds > 1 else "")
                gen, summary = _retrain(cfg, run, out)
                extra = {"retrained": True, "epochs": summary["epochs"]}
                extra["train_s"] = summary["seconds"]
            else:
                with run.local_file(GENERATOR_CKPT) as path:
                    gen = ModelGenerator.load(path)
                extra = {"retrained": False}
            extra["train_seed"] = gen.cfg.seed
            tree = make_tree(gen.cfg.tree)
            part = [ln | extra for v in votes for ln in measure(gen, data, tree, args.seed, v)]
            if not args.no_classifier:
                part += [
                    ln | {"train_seed": gen.cfg.seed}
                    for ln in measure_classifier(
                        data, gen.layout, tree, gen.cfg, args.classifier_epochs
                    )
                ]
            _print(part, args.json)
            lines += part
    if args.seeds > 1:
        extra_lines = pooled(lines)
        _print(extra_lines, args.json)
        lines += extra_lines
    return [{k: v for k, v in ln.items() if k != "_omegas"} for ln in lines]


def _print(lines: list[dict[str, Any]], as_json: bool) -> None:
    """Print lines without the ω they keep for pooling."""
    for line in lines:
        shown = {k: v for k, v in line.items() if k != "_omegas"}
        print(json.dumps(shown) if as_json else shown, flush=True)


if __name__ == "__main__":
    main()
