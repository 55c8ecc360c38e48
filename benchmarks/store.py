"""Store throughput: one interaction shard written and read, many small table shards, resume scan.

    python -m benchmarks.store [--samples 500] [--particles 1317] [--shards 200] [--json]

Positions are a fixed point cloud plus millimetre noise (float32 mantissas stay noisy, so the
compression figure is a pessimistic one for real, smoother simulator output).
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time

import numpy as np

from qgmg import config as C
from qgmg.store import Run


def _interactions(n: int, p: int, k: int, h: int, rng) -> dict[str, np.ndarray]:
    base = rng.uniform(-0.5, 0.5, size=(1, p, 3)).astype(np.float32)

    def cloud() -> np.ndarray:
        return base + rng.normal(0, 1e-3, size=(n, p, 3)).astype(np.float32)

    return {
        "pos": cloud(),
        "vel": rng.normal(0, 0.05, size=(n, p, 3)).astype(np.float32),
        "ee_pos": rng.normal(size=(n, 3)).astype(np.float32),
        "ee_hist": rng.normal(size=(n, h, 3)).astype(np.float32),
        "vel_hist": rng.normal(0, 0.05, size=(n, p, h, 3)).astype(np.float32),
        "action": rng.normal(0, 0.01, size=(n, 3)).astype(np.float32),
        "next_pos": cloud(),
        "next_vel": rng.normal(0, 0.05, size=(n, p, 3)).astype(np.float32),
        "next_ee_pos": rng.normal(size=(n, 3)).astype(np.float32),
        "next_ee_hist": rng.normal(size=(n, h, 3)).astype(np.float32),
        "omega": rng.integers(0, 2, size=(n, k)).astype(np.int8),
        "tree_id": np.zeros(n, np.int64),
        "trajectory_id": np.arange(n, dtype=np.int64) // 40,
        "step": (np.arange(n) % 40).astype(np.int32),
    }


def main(argv: list[str] | None = None) -> dict[str, float]:
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=500, help="interactions in the shard")
    ap.add_argument("--particles", type=int, default=1317)
    ap.add_argument("--shards", type=int, default=200, help="one-row stage1 shards")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    cfg = C.to_dict(C.preset("paper"))
    root = tempfile.mkdtemp(prefix="qgmg-store-bench-")
    out: dict[str, float] = {}
    try:
        run = Run.create(f"{root}/run", cfg, seed=0)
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

        row = {
            "omega_prior": [1] * k,
            "best_objective": 0.01,
            "evaluations": 600,
            "generations": 30,
            "wall_s": 12.0,
            "trace": [0.1] * 30,
        }
        t = time.perf_counter()
        for i in range(args.shards):
            run.write_rows("stage1", f"q{i:05d}", [{"query_id": f"q{i:05d}", **row}])
        out["table_shards_per_s"] = args.shards / (time.perf_counter() - t)
        t = time.perf_counter()
        done = run.committed("stage1")
        out["committed_scan_ms"] = 1e3 * (time.perf_counter() - t)
        t = time.perf_counter()
        table = run.read_table("stage1")
        out["read_table_ms"] = 1e3 * (time.perf_counter() - t)
        assert len(done) == args.shards and table.num_rows == args.shards
        t = time.perf_counter()
        report = run.verify()
        out["verify_s"] = time.perf_counter() - t
        assert report.ok
    finally:
        shutil.rmtree(root, ignore_errors=True)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"interaction shard: {args.samples} samples x {args.particles} particles")
        print(
            f"  write {out['arrays_write_s']:.2f} s ({out['arrays_write_mib_s']:.0f} MiB/s raw), "
            f"read {out['arrays_read_s']:.2f} s ({out['arrays_read_mib_s']:.0f} MiB/s raw)"
        )
        print(f"  {out['arrays_raw_mib']:.1f} MiB raw -> {out['arrays_stored_mib']:.1f} MiB stored")
        print(f"{args.shards} one-row stage1 shards: {out['table_shards_per_s']:.0f} shards/s")
        print(
            f"  committed() {out['committed_scan_ms']:.0f} ms, read_table "
            f"{out['read_table_ms']:.0f} ms, verify (all shards) {out['verify_s']:.2f} s"
        )
    return out


if __name__ == "__main__":
    main()
