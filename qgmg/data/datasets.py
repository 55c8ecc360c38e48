"""Map-style torch datasets over a stored run: interactions, labels and queries.

Each item is a dict of tensors (keys and units below); shards are read lazily through a small
LRU cache (``qgmg.data.cache``) from a local run or an ``s3://`` one, and each DataLoader worker
opens its own handles. Only the tables (small: one row per query or shard) are read up front.
``ShardSampler`` visits the items shard by shard (shards and items within each in a seeded
random order), so a cache of two shards decodes each shard once per epoch.

Bad input is one line naming the run (and the shard): a run without the table or group a
dataset needs, a split the run does not hold, a corrupt shard (which the store sets aside under
``quarantine/``, as on every read).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import pyarrow.compute as pc
import torch
from torch.utils.data import Dataset, Sampler

from qgmg import config
from qgmg.data.cache import DatasetError, RunHandle, ShardCache
from qgmg.models.interaction_data import InteractionSet, split_rng, trajectory_split
from qgmg.records import labels_view
from qgmg.store import Run, StoreError

STATE_FIELDS = ("pos", "vel", "ee_pos", "ee_hist", "vel_hist")  # a stored state, per prefix
DEFAULT_CACHE_SHARDS = 2  # decoded shards a dataset keeps per process


def _t(a: Any) -> torch.Tensor:
    """A tensor owning a copy (an item never aliases the cache)."""
    return torch.from_numpy(np.array(a, copy=True))


class _ShardedDataset(Dataset):
    """What the three datasets share: the run handle, the cache, and item -> (shard, row)."""

    group: str = ""
    names: list[str] | None = None

    def _setup(self, run: Run | str, cache_shards: int | None) -> Run:
        self.handle = RunHandle(run)
        self.cache = ShardCache(self.handle, self.group, self.names, cache_shards)
        try:
            return self.handle.get()
        except (StoreError, FileNotFoundError) as e:
            raise DatasetError(f"{self.handle.uri}: cannot open the run ({e})") from None

    def _commits(self, r: Run) -> dict[str, str | None]:
        """Shard id -> commit of the group's visible shards."""
        try:
            return {rec.shard_id: rec.commit for rec in r.shards(self.group, "arrays")}
        except StoreError as e:
            raise DatasetError(f"{r.uri}: {e}") from None

    def __len__(self) -> int:
        return len(self.shard_of)

    def arrays(self, i: int) -> tuple[dict[str, np.ndarray], int]:
        """The decoded shard holding item ``i`` and the item's row in it."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"item {i} of a dataset of {len(self)}")
        s = int(self.shard_of[i])
        sid, commit = self.shard_ids[s], self.shard_commits[s]
        return self.cache.get(sid, commit), int(self.row_of[i])

    def clear_cache(self) -> None:
        """Forget decoded shards (e.g. in a ``worker_init_fn``; a new process does it anyway)."""
        self.cache.clear()

    def sampler(self, shuffle: bool = True, seed: int = 0) -> ShardSampler:
        """A sampler visiting the items shard by shard (see ``ShardSampler``)."""
        return ShardSampler(self.shard_of, shuffle=shuffle, seed=seed)


def _setting(run: Run, dotted: str) -> Any:
    """One setting of the run's config (the default where an older run's config lacks it;
    the whole config is not parsed, so a run of an older qgmg still reads)."""
    section, key = dotted.split(".")
    got = run.config.get(section, {}).get(key)
    return got if got is not None else getattr(config.section(section, {}), key)


def _check_split(uri: str, what: str, split: str | None, present: Sequence[str]) -> None:
    if split is not None and split not in present:
        have = ", ".join(repr(s) for s in present) or "none"
        raise DatasetError(f"{uri}: {what} has no split {split!r}; it holds {have} (or None: all)")


# --------------------------------------------------------------------------------------------
# interactions
# --------------------------------------------------------------------------------------------


class InteractionDataset(_ShardedDataset):
    """One item per interaction sample (trajectory n, step t) of the ``interactions`` group.

    ``split``: None (every sample), ``"train"`` or ``"validation"``: the dynamics trainer's
    seeded split by whole trajectory (``train.val_frac``, the run's seed); ``shards``: only
    these shard ids (default: every visible one, by id). Items (M stored
    particles, H = ``sim.velocity_history``, K segments; a "step" is ``sim.dt`` seconds):

    - ``pos`` (M, 3) float32 m: positions at step t; ``next_pos`` (M, 3) at t + 1
    - ``vel_hist`` (H, M, 3) float32 m/step: the last H per-step displacements, newest first
    - ``accel`` (M, 3) float32 m/step²: the dynamics target, next displacement minus the newest
    - ``ee_pos`` (3,) m, ``ee_vel_hist`` (H, 3) m/step: the end effector alike
    - ``action`` (3,) float32 m: the effector displacement of step t
    - ``omega`` (K,) int8: the sample's resolution (1 = segment at full resolution)
    - ``particles`` (M,) int64: tree index of each stored particle
    - ``trajectory``, ``step``: int64 scalars (trajectory index over the run's shards in order)
    """

    group = "interactions"

    def __init__(
        self,
        run: Run | str,
        split: str | None = None,
        *,
        shards: list[str] | None = None,
        cache_shards: int | None = DEFAULT_CACHE_SHARDS,
    ):
        r = self._setup(run, cache_shards)
        commits = self._commits(r)
        if shards is not None:
            missing = sorted(set(shards) - set(commits))
            if missing:
                raise DatasetError(
                    f"{r.uri}: interactions shard {missing[0]!r} is not committed (rerun the "
                    "interactions stage)"
                )
            commits = {s: commits[s] for s in shards}
        if not commits:
            raise DatasetError(
                f"{r.uri}: no interaction shards (array group 'interactions' is empty); "
                "run the interactions stage first"
            )
        self.history, self.dt = _setting(r, "sim.velocity_history"), _setting(r, "sim.dt")
        self.steps = _setting(r, "interactions.steps_per_trajectory")
        recs = [rec for rec in r.shards(self.group, "arrays") if rec.shard_id in commits]
        self.shard_ids = [rec.shard_id for rec in recs]
        self.shard_commits = [rec.commit for rec in recs]
        per = np.array([rec.rows for rec in recs], np.int64)  # trajectories per shard
        self.traj_offsets = np.concatenate([[0], np.cumsum(per)])
        n = int(self.traj_offsets[-1])
        _check_split(r.uri, "interactions", split, ("train", "validation"))
        if split is None:
            traj = np.arange(n)
        else:
            seed = r.config.get("seed", r.seed)
            train, val = trajectory_split(n, _setting(r, "train.val_frac"), split_rng(seed))
            traj = train if split == "train" else val
        self.split, self.trajectories = split, traj
        t = np.arange(self.steps)
        self.samples = np.stack(np.meshgrid(traj, t, indexing="ij"), -1).reshape(-1, 2)
        tr = self.samples[:, 0]
        self.shard_of = np.searchsorted(self.traj_offsets, tr, side="right") - 1
        self.row_of = tr - self.traj_offsets[self.shard_of]

    def _frames(self, a: dict[str, np.ndarray], n: int, frames: np.ndarray) -> tuple:
        """Displacements (per step) of the particles and the effector at velocity frames
        ``frames`` (``InteractionSet.vseq``'s numbering: H history frames, then the steps)."""
        h, dt = self.history, self.dt
        vel = np.empty((len(frames),) + a["pos"].shape[2:], np.float32)
        ee = np.empty((len(frames), 3), np.float32)
        for k, j in enumerate(frames):
            if j < h:  # before step 0: the stored history (velocities, newest first) x dt
                vel[k] = a["vel_hist0"][n, :, h - 1 - j] * dt
                ee[k] = a["ee_hist0"][n, h - 1 - j] * dt
            else:
                vel[k] = a["pos"][n, j - h + 1] - a["pos"][n, j - h]
                ee[k] = a["ee_pos"][n, j - h + 1] - a["ee_pos"][n, j - h]
        return vel, ee

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        a, n = self.arrays(i)
        t, h = int(self.samples[i, 1]), self.history
        if a["actions"].shape[1] != self.steps or a["ee_hist0"].shape[1] < h:
            raise DatasetError(
                f"{self.handle.uri}: interactions shard {self.shard_ids[self.shard_of[i]]!r} "
                f"holds {a['actions'].shape[1]} steps and {a['ee_hist0'].shape[1]} history "
                f"frames; the run's config says {self.steps} and {h}"
            )
        frames = np.r_[np.arange(h - 1 + t, t - 1, -1), h + t]  # newest first, then the next
        vel, ee = self._frames(a, n, frames)
        return {
            "pos": _t(a["pos"][n, t]),
            "next_pos": _t(a["pos"][n, t + 1]),
            "vel_hist": _t(vel[:h]),
            "accel": _t(vel[h] - vel[0]),
            "ee_pos": _t(a["ee_pos"][n, t]),
            "ee_vel_hist": _t(ee[:h]),
            "action": _t(a["actions"][n, t]),
            "omega": _t(a["omega"][n, t].astype(np.int8)),
            "particles": _t(a["particles"].astype(np.int64)),
            "trajectory": torch.tensor(int(self.samples[i, 0])),
            "step": torch.tensor(t),
        }

    def shard_arrays(self) -> Iterator[dict[str, np.ndarray]]:
        """Every shard's arrays in order, read through the cache (a trainer's whole data)."""
        for sid, commit in zip(self.shard_ids, self.shard_commits, strict=True):
            yield self.cache.get(sid, commit)


class InteractionGraphs:
    """A collate for ``InteractionDataset``: the items' graphs as the dynamics model takes them.

    ``collate(items)`` returns ``graph`` (``qgmg.graph.Graph``: BuildGraph of each sample's state
    at its ω, with its action), ``accel`` (rows, 3) m/step², the target of every row, and
    ``free`` (rows,) bool, the rows the loss counts: the same rows the dynamics trainer builds.
    """

    def __init__(self, tree: Any, cfg: config.Config):
        from qgmg.graph import GraphBuilder, make_resolution

        self.builder = GraphBuilder(tree, make_resolution(tree, cfg.graph), cfg.graph, cfg.sim)
        self.tree, self.history = tree, cfg.sim.velocity_history

    def __call__(self, items: list[dict[str, torch.Tensor]]) -> dict[str, Any]:
        from qgmg.graph import make_graph

        b = len(items)
        st = {k: torch.stack([it[k] for it in items]).numpy() for k in items[0]}
        vseq = np.concatenate([st["vel_hist"][:, ::-1], (st["next_pos"] - st["pos"])[:, None]], 1)
        ee_vseq = np.concatenate([st["ee_vel_hist"][:, ::-1], np.zeros((b, 1, 3), np.float32)], 1)
        parts = st["particles"][0]
        col_of = np.full(self.tree.n_particles, -1, dtype=np.int64)
        col_of[parts] = np.arange(len(parts))
        one = InteractionSet(  # each sample as a one-step trajectory
            particles=parts,
            col_of=col_of,
            pos=np.stack([st["pos"], st["next_pos"]], 1),
            vseq=np.ascontiguousarray(vseq),
            ee_pos=np.stack([st["ee_pos"], st["ee_pos"]], 1),
            ee_vseq=ee_vseq,
            actions=st["action"][:, None],
            omega=st["omega"][:, None],
            history=self.history,
        )
        batch = self.builder.batch(list(one.omega[:, 0]))
        traj, t = np.arange(b), np.zeros(b, np.int64)
        pos, vel, act, acc = one.rows(batch, traj, t)
        b_ = self.builder
        graph = make_graph(batch, pos, vel, act, b_.axis, b_.half_length, b_.contact_radius)
        return {"graph": graph, "accel": acc, "free": batch.free}


# --------------------------------------------------------------------------------------------
# queries and labels
# --------------------------------------------------------------------------------------------


def _state(a: dict[str, np.ndarray], i: int, prefix: str) -> dict[str, torch.Tensor]:
    return {f"{prefix}_{f}": _t(a[f"{prefix}_{f}"][i]) for f in STATE_FIELDS}


def _multi_hot(segments: list[int], k: int) -> torch.Tensor:
    out = torch.zeros(k, dtype=torch.float32)
    out[list(segments)] = 1.0
    return out


class _QueryRows(_ShardedDataset):
    """Items that are queries rows with their ``queries`` arrays (by array_shard/array_index)."""

    group = "queries"

    def _rows(self, r: Run, table: Any) -> None:
        commits = self._commits(r)
        shards = table.column("array_shard").to_pylist()
        missing = sorted(set(shards) - set(commits))
        if missing:
            raise DatasetError(
                f"{r.uri}: queries rows name array shard {missing[0]!r}, which is not committed "
                "(rerun the queries stage)"
            )
        self.shard_ids = sorted(set(shards))
        self.shard_commits = [commits[s] for s in self.shard_ids]
        pos = {s: j for j, s in enumerate(self.shard_ids)}
        self.shard_of = np.array([pos[s] for s in shards], np.int64)
        self.row_of = np.asarray(table.column("array_index").to_numpy(), np.int64)
        self.query_ids = table.column("query_id").to_pylist()
        self.k = r.dims["K"]

    def _check_row(self, a: dict[str, np.ndarray], i: int, n: int) -> None:
        if not 0 <= n < len(a["action_len"]):
            raise DatasetError(
                f"{self.handle.uri}: query {self.query_ids[i]!r}: array_index {n} outside "
                f"queries shard {self.shard_ids[self.shard_of[i]]!r}"
            )


def _read(r: Run, table: str, **kw: Any):
    try:
        if r.rows(table) == 0:
            what = "stages 1 and 2" if table == "stage2" else f"the {table} stage"
            raise DatasetError(f"{r.uri}: table {table!r} is empty; run {what} first")
        return r.read_table(table, **kw)
    except DatasetError:
        raise
    except StoreError as e:
        raise DatasetError(f"{r.uri}: {e}") from None


class QueryDataset(_QueryRows):
    """One item per planning query (``queries`` rows, in table order); ``split`` None (every
    query) or one the run holds (``train``, ``test``, ``validation``). Items (P particles, H
    history frames, T = the query's ``t_window``):

    - ``s1_pos``, ``sg_pos`` (P, 3) float32 m; ``s1_vel``, ``sg_vel`` (P, 3) m/s;
      ``s1_ee_pos``, ``sg_ee_pos`` (3,) m; ``s1_ee_hist``, ``sg_ee_hist`` (H, 3) m/s;
      ``s1_vel_hist``, ``sg_vel_hist`` (P, H, 3) m/s: the start and goal states
    - ``actions`` (T, 3) float32 m: the displacements that took s1 to sG (``collate`` pads)
    - ``action_len``, ``t_window`` int64 steps; ``query_class`` (K,) float32 multi-hot of the
      segments that move most; ``max_displacement`` float32 m; ``moved_fraction`` float32
    - ``trajectory_id`` int64; ``index``: the item's index (``query_ids[index]`` names it)
    """

    def __init__(
        self,
        run: Run | str,
        split: str | None = None,
        *,
        cache_shards: int | None = DEFAULT_CACHE_SHARDS,
    ):
        r = self._setup(run, cache_shards)
        q = _read(r, "queries")
        present = sorted(set(q.column("split").to_pylist()))
        _check_split(r.uri, "queries", split, present)
        if split is not None:
            q = q.filter(pc.field("split") == split)
        self.split, self.table = split, q
        self._rows(r, q)
        self._meta = q.select(
            ["t_window", "query_class", "max_displacement", "moved_fraction", "trajectory_id"]
        ).to_pylist()

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        a, n = self.arrays(i)
        self._check_row(a, i, n)
        m = self._meta[i]
        length = int(a["action_len"][n])
        return {
            **_state(a, n, "s1"),
            **_state(a, n, "sg"),
            "actions": _t(a["actions"][n, :length]),
            "action_len": torch.tensor(length),
            "t_window": torch.tensor(int(m["t_window"])),
            "query_class": _multi_hot(m["query_class"], self.k),
            "max_displacement": torch.tensor(m["max_displacement"], dtype=torch.float32),
            "moved_fraction": torch.tensor(m["moved_fraction"], dtype=torch.float32),
            "trajectory_id": torch.tensor(int(m["trajectory_id"])),
            "index": torch.tensor(i),
        }

    @staticmethod
    def collate(items: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
        """Stack the items; ``actions`` zero-padded to the longest (``action_len`` says each)."""
        out = torch.utils.data.default_collate(
            [{k: v for k, v in it.items() if k != "actions"} for it in items]
        )
        longest = max(int(it["actions"].shape[0]) for it in items)
        acts = torch.zeros(len(items), longest, 3)
        for j, it in enumerate(items):
            acts[j, : it["actions"].shape[0]] = it["actions"]
        out["actions"] = acts
        return out


class LabelDataset(_QueryRows):
    """One item per stage-2 label: a query joined with its stage-2 row (the rows of
    ``qgmg.records.labels_view``, in its order). ``feasible_only`` (default) keeps the labels;
    False adds the infeasible queries (their ``omega_star`` is the prior's). ``split`` as in
    ``QueryDataset``. Items:

    - ``s1_*`` and ``sg_*``: the start and goal states, as in ``QueryDataset``
    - ``omega_star`` (K,) float32 in {0, 1}: ω*, 1 = segment at full resolution
    - ``query_class`` (K,) float32 multi-hot; ``t_window`` int64 steps
    - ``c_star``, ``prior_cost``, ``nothing_cost`` float32 m: closed-loop task costs of ω*, of the
      prior and of doing nothing (NaN where a v1 run did not store them); ``feasible`` bool
    - ``trajectory_id`` int64; ``index`` int64 (``query_ids[index]``)
    """

    def __init__(
        self,
        run: Run | str,
        split: str | None = None,
        feasible_only: bool = True,
        *,
        cache_shards: int | None = DEFAULT_CACHE_SHARDS,
    ):
        r = self._setup(run, cache_shards)
        _read(r, "queries", columns=["query_id"])
        _read(r, "stage2", columns=["query_id"])
        try:
            extra = ("prior_cost", "nothing_cost", "feasible")
            view = labels_view(r, feasible_only=feasible_only, extra=extra)
        except StoreError as e:
            raise DatasetError(f"{r.uri}: {e}") from None
        present = sorted(set(view.column("split").to_pylist()))
        _check_split(r.uri, "labels", split, present)
        if split is not None:
            view = view.filter(pc.field("split") == split)
        self.split, self.table, self.feasible_only = split, view, feasible_only
        self._rows(r, view)
        cols = ["t_window", "query_class", "omega_star", "c_star", "trajectory_id"]
        cols += [c for c in ("prior_cost", "nothing_cost", "feasible") if c in view.column_names]
        self._meta = view.select(cols).to_pylist()

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        a, n = self.arrays(i)
        self._check_row(a, i, n)
        m = self._meta[i]
        nan = float("nan")
        return {
            **_state(a, n, "s1"),
            **_state(a, n, "sg"),
            "omega_star": torch.tensor(m["omega_star"], dtype=torch.float32),
            "query_class": _multi_hot(m["query_class"], self.k),
            "t_window": torch.tensor(int(m["t_window"])),
            "c_star": torch.tensor(m["c_star"], dtype=torch.float32),
            "prior_cost": torch.tensor(m.get("prior_cost", nan), dtype=torch.float32),
            "nothing_cost": torch.tensor(m.get("nothing_cost", nan), dtype=torch.float32),
            "feasible": torch.tensor(bool(m.get("feasible", True))),
            "trajectory_id": torch.tensor(int(m["trajectory_id"])),
            "index": torch.tensor(i),
        }


def table_files(run: Run, table: str) -> list[str]:
    """The Parquet files of a table's committed shards (local paths, or ``s3://`` URIs): what
    Hugging Face ``datasets``, polars or DuckDB read. A glob of ``RUN/<table>/*.parquet`` may
    also catch a shard set aside as corrupt or an orphan; these are exactly the sound ones."""
    try:
        recs = run.shards(table, "table")
    except StoreError as e:
        raise DatasetError(f"{run.uri}: {e}") from None
    local = run.objects is None and "://" not in run.uri
    scheme = "" if local else run.uri.split("://", 1)[0] + "://"
    return [scheme + run.path(rec.path, mkdir=False) for rec in recs]


# --------------------------------------------------------------------------------------------
# sampling
# --------------------------------------------------------------------------------------------


class ShardSampler(Sampler[int]):
    """Indices shard by shard: with ``shuffle``, the shards in a seeded random order and the
    items of each in a seeded random order too (a new order per ``set_epoch``), so a cache of
    one or two shards decodes each shard about once per epoch (once per worker with workers)."""

    def __init__(self, shard_of: np.ndarray, shuffle: bool = True, seed: int = 0):
        self.shard_of, self.shuffle, self.seed, self.epoch = np.asarray(shard_of), shuffle, seed, 0

    def set_epoch(self, epoch: int) -> None:
        """Draw another order (seeded by (seed, epoch))."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.shard_of)

    def __iter__(self) -> Iterator[int]:
        order = np.argsort(self.shard_of, kind="stable")
        if not self.shuffle:
            return iter(order.tolist())
        rng = np.random.default_rng([self.seed, self.epoch])
        shards = np.unique(self.shard_of)
        rank = np.empty(int(shards.max(initial=-1)) + 1, np.int64)
        rank[shards] = rng.permutation(len(shards))
        key = rng.random(len(self.shard_of))  # random within a shard
        order = np.lexsort((key, rank[self.shard_of]))
        return iter(order.tolist())
