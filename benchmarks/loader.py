"""The torch datasets' throughput: streaming shards against loading the whole table.

``python -m benchmarks.loader --run DIR --json`` prints one line per (dataset, source, workers,
scale): samples per second through ``DataLoader(num_workers=...)`` over one epoch of the
streaming dataset (``qgmg.data``, shards read through a 2-shard LRU cache, in ``ShardSampler``
order); the same through the in-memory way (every shard decoded and kept up front, as the
trainers and ``labels_view`` users did, its load time counted: the same item code, so the
ratio is what streaming costs); their ratio; and the peak resident memory of each (the process
and its workers together, sampled every 20 ms). Each measurement runs in a process of its own,
so peaks do not mix. Sources: the local run, and a copy on a local moto S3 server
(``tests/servers.py``). Scales: the run as it is (1x) and ``--times`` bigger (each shard
committed again under new ids in a scratch copy: the same samples, k times as many shards).

The datasets measured are those the run has tables for (interactions; queries; labels once
stage 2 has run).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BUCKET = "qgmg-loader-bench"
DATASETS = ("interactions", "queries", "labels")
BATCH = 32


# --------------------------------------------------------------------------------------------
# helpers (tests/test_loader_bench.py)
# --------------------------------------------------------------------------------------------


def _rss_bytes(pid: int) -> int:
    """Resident memory of one process (Linux /proc), 0 if it is gone."""
    try:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def _descendants(pid: int) -> list[int]:
    """Every child process of ``pid``, recursively (Linux /proc)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            tasks = os.listdir(f"/proc/{p}/task")
        except OSError:
            continue
        for t in tasks:
            try:
                with open(f"/proc/{p}/task/{t}/children") as f:
                    kids = [int(c) for c in f.read().split()]
            except OSError:
                continue
            out += kids
            todo += kids
    return out


class PeakRSS:
    """Peak resident memory of this process and its children together, sampled in a thread."""

    def __init__(self, every_s: float = 0.02):
        self.pid, self.every_s, self.peak = os.getpid(), every_s, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _rss(self) -> int:
        return sum(_rss_bytes(p) for p in [self.pid, *_descendants(self.pid)])

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, self._rss())
            self._stop.wait(self.every_s)

    def __enter__(self) -> PeakRSS:
        self.peak = self._rss()
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self._rss())

    @property
    def gib(self) -> float:
        """The peak in GiB."""
        return self.peak / 2**30


def grow_run(src: str, dst: str, times: int) -> str:
    """A copy of the run at ``src`` in the folder ``dst`` whose interaction and query shards
    are each committed ``times`` times (new shard ids ``<id>x<k>``; query rows point at their
    copy), so its datasets hold ``times`` as many samples of the same content."""
    from qgmg.store import Run

    a = Run.open(src)
    b = Run.create(dst, a.config, a.seed)
    for k in range(times):
        for rec in a.shards("interactions", "arrays"):
            b.write_arrays(
                "interactions", f"{rec.shard_id}x{k}", a.read_arrays("interactions", rec.shard_id)
            )
        for rec in a.shards("queries", "arrays"):
            b.write_arrays("queries", f"{rec.shard_id}x{k}", a.read_arrays("queries", rec.shard_id))
        for rec in a.shards("queries", "table"):
            rows = a.read_table("queries", filters=f"array_shard = '{rec.shard_id}'").to_pylist()
            for r in rows:
                r["query_id"] = f"{r['query_id']}x{k}"
                r["array_shard"] = f"{r['array_shard']}x{k}"
            if rows:
                b.write_rows("queries", f"{rec.shard_id}x{k}", rows)
        labels = a.read_table("stage2").to_pylist() if a.rows("stage2") else []
        for r in labels:
            r["query_id"] = f"{r['query_id']}x{k}"
        if labels:
            b.write_rows("stage2", f"s2x{k}", labels)
    return dst


def upload(src: Path, client: Any, bucket: str, prefix: str) -> str:
    """Every file of the local run ``src`` put under ``prefix`` in ``bucket``; its s3:// URI."""
    for path in sorted(src.rglob("*")):
        if path.is_file() and path.name != "lock.json":
            key = f"{prefix}/{path.relative_to(src).as_posix()}"
            client.put_object(Bucket=bucket, Key=key, Body=path.read_bytes())
    return f"s3://{bucket}/{prefix}"


def available(uri: str) -> list[str]:
    """The datasets the run has the tables for."""
    from qgmg.store import Run

    r = Run.open(uri)
    out = []
    if r.shards("interactions", "arrays"):
        out.append("interactions")
    if r.rows("queries"):
        out.append("queries")
        if r.rows("stage2"):
            out.append("labels")
    return out


class Preloaded:
    """Today's path for a dataset: every shard decoded up front and kept (a forked worker
    keeps them too), standing in for the dataset's LRU cache."""

    def __init__(self, ds: Any):
        self.shards = {
            sid: ds.cache.get(sid, commit)
            for sid, commit in zip(ds.shard_ids, ds.shard_commits, strict=True)
        }

    def get(self, shard_id: str, commit: str | None = None) -> dict[str, np.ndarray]:
        """The shard, from memory."""
        return self.shards[shard_id]


def make_dataset(name: str, uri: str, in_memory: bool) -> Any:
    """The streaming dataset ``name`` over the run, or (``in_memory``) the same items cut from
    every shard decoded up front, as the trainers and ``labels_view`` users did before."""
    from qgmg.data import InteractionDataset, LabelDataset, QueryDataset

    make = {"interactions": InteractionDataset, "queries": QueryDataset, "labels": LabelDataset}
    ds = make[name](uri, cache_shards=None if in_memory else 2)
    if in_memory:
        ds.cache = Preloaded(ds)
    return ds


def measure(name: str, uri: str, workers: int, in_memory: bool, batch: int = BATCH) -> dict:
    """Samples per second of one epoch through a DataLoader (dataset construction and, for the
    in-memory one, its whole load counted), and the peak RSS (GiB) meanwhile."""
    import torch
    from torch.utils.data import DataLoader

    from qgmg.data import QueryDataset, ShardSampler

    torch.set_num_threads(1)
    with PeakRSS() as mem:
        t0 = time.perf_counter()
        ds = make_dataset(name, uri, in_memory)
        collate = QueryDataset.collate if name == "queries" else None
        loader = DataLoader(
            ds,
            batch_size=batch,
            sampler=ShardSampler(ds.shard_of, seed=0),
            num_workers=workers,
            collate_fn=collate,
            persistent_workers=False,
        )
        n = 0
        for b in loader:
            n += len(next(iter(b.values())))
        seconds = time.perf_counter() - t0
    return {"samples": n, "seconds": seconds, "samples_per_s": n / seconds, "peak_rss_gib": mem.gib}


def line(dataset: str, source: str, workers: int, scale: int, stream: dict, memory: dict) -> dict:
    """The issue's JSON line of one case."""
    return {
        "bench": "loader",
        "dataset": dataset,
        "source": source,
        "workers": workers,
        "scale": scale,
        "samples": stream["samples"],
        "samples_per_s": round(stream["samples_per_s"], 1),
        "in_memory_samples_per_s": round(memory["samples_per_s"], 1),
        "ratio": round(stream["samples_per_s"] / memory["samples_per_s"], 3),
        "peak_rss_gib": round(stream["peak_rss_gib"], 3),
        "in_memory_peak_rss_gib": round(memory["peak_rss_gib"], 3),
    }


def _case(args: list[str], env: dict[str, str]) -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "benchmarks.loader", "--case", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    if out.returncode != 0:
        raise SystemExit(f"case {args} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> list[dict]:
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", help="a local run folder")
    ap.add_argument("--times", type=int, default=4, help="the bigger scale (0: 1x only)")
    ap.add_argument("--workers", default="0,2")
    ap.add_argument("--sources", default="local,s3")
    ap.add_argument("--datasets", default=",".join(DATASETS), help="some of " + ",".join(DATASETS))
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--case", nargs=4, help=argparse.SUPPRESS)  # dataset uri workers in_memory
    args = ap.parse_args(argv)
    if args.case:
        name, uri, workers, mem = args.case
        print(json.dumps(measure(name, uri, int(workers), mem == "1")))
        return []
    if not args.run or not (Path(args.run) / "run.json").is_file():
        ap.error("--run must be a local qgmg run folder (with run.json)")
    sources = [s for s in args.sources.split(",") if s]
    if set(sources) - {"local", "s3"}:
        ap.error("--sources: expected some of local, s3")
    workers = [int(w) for w in args.workers.split(",") if w]
    wanted = [d for d in args.datasets.split(",") if d]
    if set(wanted) - set(DATASETS):
        ap.error(f"--datasets: expected some of {', '.join(DATASETS)}")
    tmp = Path(tempfile.mkdtemp(prefix="qgmg-loader-bench-"))
    scales = {1: str(Path(args.run).resolve())}
    server, env, results = None, dict(os.environ), []
    try:
        if args.times > 1:
            scales[args.times] = grow_run(scales[1], str(tmp / f"x{args.times}"), args.times)
        if "s3" in sources:
            sys.path.insert(0, str(ROOT / "tests"))
            from servers import S3Server

            server = S3Server(tmp / "s3").start()
            env.update(server.env)
            server.bucket(BUCKET)
        for scale, local in scales.items():
            uris = {"local": local}
            if server is not None:
                prefix = f"x{scale}-{uuid.uuid4().hex[:6]}"
                uris["s3"] = upload(Path(local), server.client(), BUCKET, prefix)
            for name in (n for n in available(local) if n in wanted):
                for source in sources:
                    for w in workers:
                        stream = _case([name, uris[source], str(w), "0"], env)
                        memory = _case([name, uris[source], str(w), "1"], env)
                        r = line(name, source, w, scale, stream, memory)
                        results.append(r)
                        print(json.dumps(r) if args.json else _text(r), flush=True)
    finally:
        if server is not None:
            server.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    return results


def _text(r: dict) -> str:
    return (
        f"{r['dataset']:>12} {r['source']:>5} x{r['scale']} workers={r['workers']}: "
        f"{r['samples_per_s']:.0f}/s streaming vs {r['in_memory_samples_per_s']:.0f}/s in memory "
        f"(ratio {r['ratio']:.2f}); peak {r['peak_rss_gib']:.2f} GiB vs "
        f"{r['in_memory_peak_rss_gib']:.2f} GiB"
    )


if __name__ == "__main__":
    main()
