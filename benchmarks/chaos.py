"""Storms: a run written under a seeded schedule of faults, rerun until it completes, then
checked against a clean run of the same seed.

    python -m benchmarks.chaos --storms N [--workload store|generate] [--backend s3|local]
                               [--seed S] [--json]

A storm is one workload, driven by a *nemesis* that draws its schedule from the storm's seed:

- ``store``: a driver process that takes the run's lock and commits a fixed plan of shards
  (rows of ``queries`` and ``stage1``, arrays of ``queries``) through the store's own commit path,
  each shard's content derived from the run seed and its id, as a stage's workers do. The nemesis
  SIGKILLs the driver at random moments (also during the reruns that heal earlier kills) and, on
  S3, stops it (SIGSTOP) past the lock's stale time, lets a successor take the run over, then
  resumes it: it must find it lost the lock and stop writing. On a local folder it fills the disk
  mid-run (a small tmpfs where this process may mount one), then frees the space.
- ``generate``: the ``tiny`` preset's generation (interactions -> train_dynamics -> queries ->
  stage1 -> stage2, each stage boundary crossed) on a two-node Ray cluster on 127.0.0.1 (a head
  and one more node of one CPU each), whose nemesis kills Ray worker processes, the non-head
  node (started again for the rerun) and the driver, and stalls the driver past the lock.

On S3 every request of every process goes through ``tests/s3_proxy.py`` in front of moto, which
answers a seeded fraction with 503/500, resets connections mid-answer, holds answers past the
client's read timeout and drops answers to applied writes. Reruns continue until the driver
exits 0. The invariant (``check``): every table's and array group's content digest equals the
clean run's; ``verify`` finds no record naming missing or corrupt data; after ``verify --repair``
no data is left without a record; no query id appears twice in a table; ``failures/`` is empty.

The pieces: ``chaos_store`` and ``chaos_generate`` (the workloads and their nemeses),
``chaos_check`` (the invariant), ``chaos_nemesis`` (the storm record and process control).

``--json`` prints one line per storm, then last
``{"bench": "chaos", "storms": N, "faults": {kind: count}, "reruns": .., "mismatches": .., ...}``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

from benchmarks.chaos_generate import generate_storm
from benchmarks.chaos_store import store_storm, writer_main


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.chaos", description=__doc__.splitlines()[0]
    )
    parser.add_argument(
        "--storms", type=int, default=3, help="storms to run (seeds seed..seed+N-1)"
    )
    parser.add_argument("--workload", choices=("store", "generate"), default="store")
    parser.add_argument("--backend", choices=("s3", "local", "both"), default="both")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--rate", type=float, default=0.05, help="fraction of S3 requests faulted")
    parser.add_argument("--json", action="store_true")
    parser.add_argument(
        "--writer", nargs=4, metavar=("URI", "SEED", "SHARDS", "PAUSE"), help=argparse.SUPPRESS
    )
    args = parser.parse_args(argv)
    if args.writer:
        uri, seed, shards, pause = args.writer
        return writer_main(uri, int(seed), int(shards), float(pause))
    if args.storms < 1:
        parser.error(f"--storms must be at least 1, got {args.storms}")
    backends = ("s3", "local") if args.backend == "both" else (args.backend,)
    t0 = time.perf_counter()
    faults: Counter = Counter()
    reruns = mismatches = 0
    clean: dict = {}
    work = Path(tempfile.mkdtemp(prefix="qgmg-chaos-"))
    try:
        for i in range(args.storms):
            seed = args.seed + i
            backend = backends[i % len(backends)]
            if args.workload == "store":
                storm = store_storm(seed, backend, work / f"storm{i}", clean, rate=args.rate)
            else:
                storm = generate_storm(seed, backend, work / f"storm{i}", clean, rate=args.rate)
            faults.update(storm.faults)
            reruns += storm.reruns
            mismatches += bool(storm.problems)
            if args.json:
                print(json.dumps(storm.line()), flush=True)
            else:
                verdict = f"MISMATCH {storm.problems[:3]}" if storm.problems else "same digests"
                print(
                    f"storm {seed} ({backend}): {dict(storm.faults)}, {storm.reruns} reruns, "
                    f"{verdict}",
                    flush=True,
                )
    finally:
        shutil.rmtree(work, ignore_errors=True)
    summary = {
        "bench": "chaos",
        "storms": args.storms,
        "faults": dict(sorted(faults.items())),
        "reruns": reruns,
        "mismatches": mismatches,
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    print(json.dumps(summary) if args.json else summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
