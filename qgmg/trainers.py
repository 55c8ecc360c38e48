"""The two trainers over a stored run: dynamics (on interactions) and generator (on omega*).

Each reads what it needs through the store, trains with the one trainer skeleton
(``qgmg.models.training``: checkpoints, resume, early stopping, pictures in ``models/<name>/``) on
the device it is given, and returns the same JSON-able summary.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from qgmg import config
from qgmg.errors import QgmgError
from qgmg.models.training import TrainResult
from qgmg.store import Run


def _jsonable(d: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out[k] = _jsonable(v)
        elif isinstance(v, (np.floating, np.integer)):
            out[k] = v.item()
        elif isinstance(v, (int, float, str, bool, list)) or v is None:
            out[k] = v
    return out


def summary(res: TrainResult, device: str, **inputs: int | float) -> dict[str, Any]:
    """A trainer's JSON-able summary: what it read (``inputs``), how training went, its figures."""
    return {
        **inputs,
        "epochs": res.epochs,
        "best_epoch": res.best_epoch,
        "best_val": float(res.best_val),
        "stopped_early": bool(res.stopped_early),
        "resumed": bool(res.resumed),
        "seconds": float(res.seconds),
        "metrics": _jsonable(res.metrics),
        "device": device,
    }


# What each model's normaliser is of besides the config: the stored data it is computed on, and
# the config sections it reads (with the seed, which draws the split and the samples).
NORMALISER_DATA = {
    "dynamics": (("arrays", "interactions"),),
    "generator": (("table", "stage2"), ("table", "queries"), ("arrays", "queries")),
}
NORMALISER_SECTIONS = {
    "dynamics": ("tree", "sim", "graph", "model", "train"),
    "generator": ("tree", "sim", "graph", "generator"),
}


def _interaction_shards(run: Run) -> list[str]:
    shard_ids = sorted(run.committed("interactions"))
    if not shard_ids:
        raise QgmgError(f"{run.uri}: no interaction shards; run the interactions stage first")
    return shard_ids


def normaliser_inputs(cfg: config.Config, run: Run, model: str, device: str) -> dict[str, Any]:
    """What ``model``'s normaliser is of: the content digests of the data it reads, the config
    sections and seed it reads, and the device its features are computed on (a GPU rounds
    differently)."""
    d = config.to_dict(cfg)
    keyed = {"seed": cfg.seed, **{k: d[k] for k in NORMALISER_SECTIONS[model]}}
    text = json.dumps(keyed, sort_keys=True, separators=(",", ":"))
    return {
        "data": {f"{k}:{n}": run.content_digest(n, k) for k, n in NORMALISER_DATA[model]},
        "config": "sha256:" + hashlib.sha256(text.encode()).hexdigest(),
        "device": device,
    }


def dynamics_normaliser(cfg: config.Config, run: Run, device: str = "cpu") -> dict[str, Any]:
    """The dynamics normaliser's stats on the training split of the run's interactions, computed
    once (the interactions stage stores them in ``stats.json``), with the ``inputs`` they are of."""
    from qgmg.data import InteractionDataset
    from qgmg.models.train_dynamics import dynamics_stats
    from qgmg.sim.tree import make_tree

    data = InteractionDataset(run, shards=_interaction_shards(run), cache_shards=1)
    stats = dynamics_stats(data.shard_arrays, make_tree(cfg.tree), cfg, device=device)
    return {"inputs": normaliser_inputs(cfg, run, "dynamics", device), "stats": stats}


def generator_normaliser(cfg: config.Config, run: Run, device: str = "cpu") -> dict[str, Any]:
    """The generator's input scales on the training split of the run's labels (the pipeline's
    split: ``cfg.seed``, every label), computed once when the labels land, with their inputs."""
    from qgmg.models.train_generator import input_scales
    from qgmg.sim.tree import make_tree

    scales = input_scales(generator_data(run), make_tree(cfg.tree), cfg)
    return {"inputs": normaliser_inputs(cfg, run, "generator", device), "stats": scales.to_dict()}


def stored_normaliser(cfg: config.Config, run: Run, model: str, device: str) -> Any:
    """``model``'s normaliser stats from ``stats.json`` if they are of exactly these inputs."""
    from qgmg.data.stats import normaliser_of

    entry = normaliser_of(run, model)
    if entry is None or entry.get("inputs") != normaliser_inputs(cfg, run, model, device):
        return None
    return entry.get("stats")


def train_dynamics(
    cfg: config.Config, run: Run, device: str = "cpu", stats: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Train the GNN dynamics model on every committed interaction shard of ``run``; its
    normaliser's stats are ``stats`` if given, else those ``stats.json`` holds for these inputs,
    else computed on the training split (a run written before the file held them)."""
    from qgmg.data import InteractionDataset
    from qgmg.models.train_dynamics import fit_dynamics
    from qgmg.sim.tree import make_tree

    shard_ids = _interaction_shards(run)
    source = "given"
    if stats is None:
        stats = stored_normaliser(cfg, run, "dynamics", device)
        source = "stats.json" if stats is not None else "computed"
    # The users' dataset, read a shard at a time (its batches draw from every trajectory at
    # random, so the trainer keeps the samples in memory: InteractionSet).
    data = InteractionDataset(run, shards=shard_ids, cache_shards=1)
    with run.local_dir("models/dynamics") as out:  # the run's folder, or a copy synced back
        tree = make_tree(cfg.tree)
        res = fit_dynamics(data.shard_arrays, tree, cfg, out, device=device, stats=stats)
    return summary(res, device, shards=len(shard_ids)) | {"normaliser": source}


def query_clouds(run: Run, rows: list[dict]) -> tuple[np.ndarray, ...]:
    """s1 and sG particle positions (N, P, 3) and effector positions (N, 3) of ``queries`` rows
    (their ``array_shard`` and ``array_index``), float32, each array shard read once."""
    names = ("s1_pos", "sg_pos", "s1_ee_pos", "sg_ee_pos")
    cols: dict[str, list[np.ndarray]] = {n: [] for n in names}
    by_shard: dict[str, dict[str, np.ndarray]] = {}
    for r in rows:
        sid = r["array_shard"]
        if sid not in by_shard:  # only the arrays needed
            by_shard[sid] = run.read_arrays("queries", sid, list(names))
        for n in names:
            cols[n].append(by_shard[sid][n][r["array_index"]])
    return tuple(np.stack(cols[n]).astype(np.float32) for n in names)


def generator_data(run: Run):
    """The generator's training examples: the labels (``qgmg.data.LabelDataset``, the training
    view's rows in its order): s1 and sG particle and effector positions and their omega*, with
    each query's class (``labels``) and push trajectory (``groups``: the validation split holds
    out whole trajectories)."""
    from qgmg.data import LabelDataset
    from qgmg.models.train_generator import GeneratorData

    if run.rows("stage2") == 0:
        raise QgmgError(f"{run.uri}: no stage-2 rows; run stages 1 and 2 first")
    data = GeneratorData.from_labels(LabelDataset(run, cache_shards=4))
    if len(data) == 0:
        raise QgmgError(f"{run.uri}: no feasible stage-2 rows (labels) to train on")
    return data


def train_generator(
    cfg: config.Config,
    run: Run,
    device: str = "cpu",
    *,
    seed: int | None = None,
    fraction: float = 1.0,
    out: str | Path | None = None,
) -> dict[str, Any]:
    """Train the diffusion model generator on the run's training view.

    With the defaults this is the pipeline's stage: the model of ``cfg`` in the run's
    ``models/generator`` (resumed from its ``last.pt`` if there). For experiments:

    - ``seed``: the training seed instead of ``cfg.seed`` (the network's initial weights, the
      validation split, the batches' draws); it is the seed the checkpoint's config records. None
      (or ``cfg.seed``) trains exactly the pipeline's model.
    - ``fraction``: train on a seeded subset of whole trajectories holding about this fraction of
      the labels (``models.generator_split.trajectory_subset``), drawn with the training seed;
      1.0 is every label. Subsets are nested: for one seed the trajectories of fraction 0.25 are
      among those of 0.5. The validation split is then made within the subset.
    - ``out``: a local folder for the checkpoints (``best.pt``, ``last.pt``, ``loss.png``;
      ``load_generator`` reads it back) instead of the run's ``models/generator``, which is then
      left untouched. A folder that holds a ``last.pt`` is resumed, so use a fresh one per
      (seed, fraction).

    Returns the trainer summary, with ``examples`` (labels trained and validated on),
    ``trajectories``, ``seed`` and ``fraction``.
    """
    from qgmg.models.generator_split import check_fraction, check_seed, trajectory_subset
    from qgmg.models.query_graph import QueryScales
    from qgmg.models.train_generator import fit_generator
    from qgmg.sim.tree import make_tree

    used = cfg.seed if seed is None else check_seed(seed)
    check_fraction(fraction)  # the range, before the data is read
    if out is not None and (not isinstance(out, (str, Path)) or "://" in str(out)):
        raise ValueError(f"out must be a local folder (str or Path), got {out!r}")
    data = generator_data(run)
    fraction = check_fraction(fraction, len(data))
    if fraction < 1.0:
        data = data.take(trajectory_subset(data.groups, fraction, used))
    kw: dict[str, Any] = {"device": device, "progress": True, "seed": used}
    source = "computed"
    if used == cfg.seed and fraction == 1.0:  # the pipeline's split: what stats.json is of
        stored = stored_normaliser(cfg, run, "generator", device)
        if stored is not None:
            kw["scales"], source = QueryScales.from_dict(stored), "stats.json"
    if out is not None:
        res = fit_generator(data, make_tree(cfg.tree), cfg, Path(out), **kw)
    else:
        with run.local_dir("models/generator") as folder:  # the run's, or a copy synced back
            res = fit_generator(data, make_tree(cfg.tree), cfg, folder, **kw)
    return summary(
        res,
        device,
        examples=len(data),
        trajectories=len(np.unique(data.groups)),
        seed=used,
        fraction=fraction,
    ) | {"normaliser": source}


def generator_checkpoint(folder: str | Path) -> Path:
    """The best model's file in a local folder that ``train_generator(..., out=folder)`` wrote:
    the folder stands for a run's ``models/generator``, so it is ``GENERATOR_CKPT``'s name."""
    from qgmg.models.checkpoint import GENERATOR_CKPT

    return Path(folder) / PurePosixPath(GENERATOR_CKPT).name


def load_generator(folder: str | Path, device: str = "cpu"):
    """The best generator in a local folder that ``train_generator(..., out=folder)`` wrote."""
    from qgmg.models.generator import ModelGenerator

    return ModelGenerator.load(generator_checkpoint(folder), device=device)
