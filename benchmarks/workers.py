"""Running a benchmark's items on a run's workers: a private local Ray, a pool, one fan-out."""

from __future__ import annotations

from typing import Any

from qgmg import config as C
from qgmg import orchestrate as O


def run_on_workers(
    cfg: C.Config, run_uri: str, method: str, items: list[tuple[str, Any]], workers: int
) -> list[O.Outcome]:
    """Call ``Worker.<method>`` on each (item id, payload) with ``workers`` one-CPU actors.

    Ray is started here (local, ``workers`` CPUs) unless the caller already connected, and
    shut down again if it was started here; the pool is closed either way.
    """
    import ray

    from qgmg.workers import Worker

    owned = not ray.is_initialized()  # a caller's own Ray connection is left as it was
    O.init_ray("local", num_cpus=workers, object_store_gib=cfg.ray.object_store_gib)
    pool = O.make_pool(
        O.PoolSpec(Worker, args=(C.to_dict(cfg), run_uri, 1, "cpu"), n_workers=workers)
    )
    try:
        return O.fan_out(
            pool,
            method,
            items,
            max_in_flight=workers,
            timeout_s=cfg.ray.task_timeout_s,
            max_retries=cfg.ray.max_retries,
            progress=O.Progress(len(items), method.replace("_", " ")),
        )
    finally:
        O.close_pool(pool)
        if owned:  # before the caller prints: the workers' log lines would follow its JSON
            ray.shutdown()
