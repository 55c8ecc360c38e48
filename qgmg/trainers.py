"""The two trainers over a stored run: dynamics (on interactions) and generator (on omega*).

Each reads what it needs through the store, trains with the one trainer skeleton
(``qgmg.models.training``: checkpoints, resume, early stopping, pictures in ``models/<name>/``) on
the device it is given, and returns the same JSON-able summary.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from qgmg import config as C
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


def summary(res: TrainResult, device: str, **inputs: int) -> dict[str, Any]:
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


def train_dynamics(cfg: C.Config, run: Run, device: str = "cpu") -> dict[str, Any]:
    """Train the GNN dynamics model on every committed interaction shard of ``run``."""
    from qgmg.models.train_dynamics import train_dynamics as train
    from qgmg.sim.tree import make_tree

    shard_ids = sorted(run.committed("interactions"))
    if not shard_ids:
        raise QgmgError(f"{run.uri}: no interaction shards; run the interactions stage first")

    def shards():
        return (run.read_arrays("interactions", sid) for sid in shard_ids)

    with run.local_dir("models/dynamics") as out:  # the run's folder, or a copy synced back
        res = train(shards, make_tree(cfg.tree), cfg, out, device=device, progress=True)
    return summary(res, device, shards=len(shard_ids))


def generator_data(run: Run):
    """The generator's training examples: the training view's s1 and sG particle and effector
    positions and their omega*, in the view's row order."""
    from qgmg.models.train_generator import GeneratorData

    view = run.training_view()
    if view.num_rows == 0:
        raise QgmgError(f"{run.uri}: no stage-2 rows; run stages 1 and 2 first")
    rows = view.select(["array_shard", "array_index", "query_class_label", "omega_star"])
    rows = rows.to_pylist()
    names = ("s1_pos", "sg_pos", "s1_ee_pos", "sg_ee_pos")
    cols: dict[str, list[np.ndarray]] = {n: [] for n in names}
    by_shard: dict[str, dict[str, np.ndarray]] = {}
    for r in rows:
        sid = r["array_shard"]
        if sid not in by_shard:  # each shard read once, only the arrays needed
            by_shard[sid] = run.read_arrays("queries", sid, list(names))
        for n in names:
            cols[n].append(by_shard[sid][n][r["array_index"]])
    labels = [r["query_class_label"] for r in rows]
    codes = {lab: i for i, lab in enumerate(sorted(set(labels)))}
    s1, sg, ee1, eeg = (np.stack(cols[n]).astype(np.float32) for n in names)
    return GeneratorData(
        s1=s1,
        sg=sg,
        ee1=ee1,
        eeg=eeg,
        omega_star=np.asarray([r["omega_star"] for r in rows], np.int8),
        labels=np.asarray([codes[lab] for lab in labels], np.int64),
    )


def train_generator(cfg: C.Config, run: Run, device: str = "cpu") -> dict[str, Any]:
    """Train the diffusion model generator on the run's training view."""
    from qgmg.models.train_generator import train_generator as train
    from qgmg.sim.tree import make_tree

    data = generator_data(run)
    with run.local_dir("models/generator") as out:  # the run's folder, or a copy synced back
        res = train(data, make_tree(cfg.tree), cfg, out, device=device, progress=True)
    return summary(res, device, examples=len(data))
