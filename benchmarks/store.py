"""Store throughput on local disk and on S3: shard writes and reads, resume scan, opening a big run.

    python -m benchmarks.store [--samples 500] [--particles 1317] [--shards 200]
                               [--open-shards 10000] [--backends local,s3] [--json]

For each backend: one interaction shard written and read, many one-row stage1 shards written,
``committed()``, ``read_table`` and ``verify``; then a run of ``--open-shards`` committed shards
opened afresh (``Run.open`` plus ``committed``) and summarised as ``qgmg info`` does, on S3 both
before its manifest index is compacted (one GET per record) and after (one listing and one GET
per folder). The S3 server is moto on 127.0.0.1 (``tests/servers.py``), so its figures are those
of a single-threaded Python server on this machine, not of AWS. ``--json`` prints one JSON object
per figure set, e.g. ``{"bench": "store_open", "shards": 10000, "backend": "s3", "open_s": ...}``.

Positions are a fixed point cloud plus millimetre noise (float32 mantissas stay noisy, so the
compression figure is a pessimistic one for real, smoother simulator output).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from qgmg import config
from qgmg.store import Run
from qgmg.store.commands import info_text

ROOT = Path(__file__).resolve().parents[1]
BUCKET = "qgmg-bench"


def _interactions(samples: int, p: int, k: int, h: int, rng, steps: int = 20) -> dict:
    """``samples`` interactions as trajectories of ``steps`` pushes of a ``p``-particle tree."""
    n = max(1, samples // steps)
    base = rng.uniform(-0.5, 0.5, size=(1, 1, p, 3)).astype(np.float32)
    return {
        "particles": np.arange(p, dtype=np.int64),
        "pos": base + rng.normal(0, 1e-3, size=(n, steps + 1, p, 3)).astype(np.float32),
        "vel_hist0": rng.normal(0, 0.05, size=(n, p, h, 3)).astype(np.float32),
        "ee_pos": rng.normal(size=(n, steps + 1, 3)).astype(np.float32),
        "ee_hist0": rng.normal(size=(n, h, 3)).astype(np.float32),
        "actions": rng.normal(0, 0.01, size=(n, steps, 3)).astype(np.float32),
        "omega": rng.integers(0, 2, size=(n, steps, k)).astype(np.int8),
    }


def _stage1_row(k: int, i: int) -> dict:
    return {
        "query_id": f"q{i:05d}",
        "omega_prior": [1] * k,
        "best_objective": 0.01,
        "evaluations": 600,
        "generations": 30,
        "wall_s": 12.0,
        "trace": [0.1] * 30,
    }


def throughput(uri: str, cfg: dict, args) -> dict[str, float]:
    """Write and read figures of one backend (``uri`` a fresh run)."""
    out: dict[str, float] = {}
    run = Run.create(uri, cfg, seed=0)
    k, h = run.dims["K"], run.dims["H"]
    arrays = _interactions(args.samples, args.particles, k, h, np.random.default_rng(0))
    raw = sum(a.nbytes for a in arrays.values())
    t = time.perf_counter()
    rec = run.write_arrays("interactions", "i0", arrays)
    out["arrays_write_s"] = time.perf_counter() - t
    t = time.perf_counter()
    run.read_arrays("interactions", "i0")
    out["arrays_read_s"] = time.perf_counter() - t
    out["arrays_raw_mib"] = raw / 2**20
    out["arrays_stored_mib"] = rec.bytes / 2**20
    out["arrays_write_mib_s"] = out["arrays_raw_mib"] / out["arrays_write_s"]
    out["arrays_read_mib_s"] = out["arrays_raw_mib"] / out["arrays_read_s"]
    t = time.perf_counter()
    for i in range(args.shards):
        run.write_rows("stage1", f"q{i:05d}", [_stage1_row(k, i)])
    out["table_shards_per_s"] = args.shards / (time.perf_counter() - t)
    t = time.perf_counter()
    done = Run.open(uri).committed("stage1")  # a fresh reader: every record read
    out["committed_scan_ms"] = 1e3 * (time.perf_counter() - t)
    t = time.perf_counter()
    table = run.read_table("stage1")
    out["read_table_ms"] = 1e3 * (time.perf_counter() - t)
    assert len(done) == args.shards and table.num_rows == args.shards
    t = time.perf_counter()
    report = run.verify()
    out["verify_s"] = time.perf_counter() - t
    assert report.ok
    return out


def _open(uri: str, n: int) -> dict[str, float]:
    t = time.perf_counter()
    run = Run.open(uri)
    assert len(run.committed("stage1")) == n
    open_s = time.perf_counter() - t
    t = time.perf_counter()
    text = info_text(Run.open(uri))
    assert any(ln.split()[:2] == ["stage1", str(n)] for ln in text.splitlines()), text
    return {"open_s": open_s, "info_s": time.perf_counter() - t}


def store_open(uri: str, cfg: dict, n: int) -> dict[str, float]:
    """Open a run of ``n`` committed one-row shards afresh (before and after compaction)."""
    run = Run.create(uri, cfg, seed=0)
    k = run.dims["K"]
    t = time.perf_counter()
    writers = 8 if run.objects is not None else 2  # S3 requests wait on the server, not a CPU

    def write(i: int) -> None:
        run.write_rows("stage1", f"q{i:05d}", [_stage1_row(k, i)])

    with ThreadPoolExecutor(writers) as pool:
        list(pool.map(write, range(n)))
    out = {"populate_s": time.perf_counter() - t}
    if run.objects is not None:
        before = _open(uri, n)
        out.update(open_noindex_s=before["open_s"], info_noindex_s=before["info_s"])
    t = time.perf_counter()
    with run.lock():  # the index is written by the lock's holder
        run.compact()
    out["compact_s"] = time.perf_counter() - t
    out.update(_open(uri, n))
    return out


def main(argv: list[str] | None = None) -> list[dict]:
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=500, help="interactions in the shard")
    ap.add_argument("--particles", type=int, default=1317)
    ap.add_argument("--shards", type=int, default=200, help="one-row stage1 shards")
    ap.add_argument("--open-shards", type=int, default=10_000, help="shards of the opened run")
    ap.add_argument("--backends", default="local,s3", help="comma-separated: local, s3")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    unknown = sorted(set(backends) - {"local", "s3"})
    if unknown or not backends:
        ap.error(f"--backends: unknown {unknown}; expected some of local, s3")
    cfg = config.to_dict(config.preset("paper"))
    tmp = tempfile.mkdtemp(prefix="qgmg-store-bench-")
    results: list[dict] = []
    server = None
    try:
        for backend in backends:
            if backend == "s3":
                server = _start_s3(Path(tmp) / "s3")
                base = f"s3://{BUCKET}/{uuid.uuid4().hex[:8]}"
            else:
                base = f"{tmp}/local"
            figures = throughput(f"{base}/throughput", cfg, args)
            results.append({"bench": "store", "backend": backend, **figures})
            if args.open_shards:
                figures = store_open(f"{base}/open", cfg, args.open_shards)
                results.append(
                    {"bench": "store_open", "shards": args.open_shards, "backend": backend}
                    | figures
                )
    finally:
        if server is not None:
            server.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    for r in results:
        print(json.dumps(_rounded(r)) if args.json else _text(r))
    return results


def _start_s3(folder: Path):
    """The moto S3 server the tests use, on 127.0.0.1, with this process pointed at it."""
    sys.path.insert(0, str(ROOT / "tests"))
    try:
        from servers import S3Server
    except ImportError as e:
        raise SystemExit(f"the S3 benchmark needs moto[server] and botocore ({e})") from None
    server = S3Server(folder).start()
    os.environ.update(server.env)
    server.bucket(BUCKET)
    return server


def _rounded(r: dict) -> dict:
    return {k: round(v, 4) if isinstance(v, float) else v for k, v in r.items()}


def _text(r: dict) -> str:
    if r["bench"] == "store":
        return (
            f"[{r['backend']}] interaction shard {r['arrays_raw_mib']:.1f} MiB raw -> "
            f"{r['arrays_stored_mib']:.1f} MiB: write {r['arrays_write_mib_s']:.0f} MiB/s, "
            f"read {r['arrays_read_mib_s']:.0f} MiB/s; one-row shards "
            f"{r['table_shards_per_s']:.0f}/s; committed() {r['committed_scan_ms']:.0f} ms, "
            f"read_table {r['read_table_ms']:.0f} ms, verify {r['verify_s']:.2f} s"
        )
    before = (
        f", before compaction {r['open_noindex_s']:.2f} s (info {r['info_noindex_s']:.2f} s)"
        if "open_noindex_s" in r
        else ""
    )
    return (
        f"[{r['backend']}] {r['shards']} shards: open {r['open_s']:.2f} s, "
        f"qgmg info {r['info_s']:.2f} s{before}"
    )


if __name__ == "__main__":
    main()
