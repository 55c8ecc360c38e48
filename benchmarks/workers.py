"""Running a benchmark's items on a run's workers: a private local Ray, a pool, one fan-out."""

from __future__ import annotations

from typing import Any

from qgmg import config, orchestrate
from qgmg.workers import Worker


class BenchWorker(Worker):
    """The run's ``Worker`` with the benchmarks' own units of work, which the pipeline never
    runs: each is a function of ``benchmarks`` called on the worker's public pieces."""

    def audit(self, payload: dict) -> list[dict]:
        """``benchmarks.audit.audit_rows`` on this worker."""
        from benchmarks.audit import audit_rows

        return audit_rows(self, payload)

    def fresh_queries(self, payload: dict) -> list[dict]:
        """``benchmarks.fresh_queries.fresh_query_rows`` on this worker."""
        from benchmarks.fresh_queries import fresh_query_rows

        return fresh_query_rows(self, payload)

    def label_bench(self, payload: dict) -> Any:
        """``benchmarks.labels``' units on one pool: ``audit`` or ``relabel`` (``unit``)."""
        if payload["unit"] == "relabel":
            return self.relabel(payload)
        return self.audit(payload)

    def relabel(self, payload: dict) -> dict:
        """``benchmarks.labels.relabel``: stage 2 again from stored priors, other seeds."""
        from benchmarks.labels import relabel

        return relabel(self, payload)

    def headroom(self, payload: dict) -> list[dict]:
        """``benchmarks.headroom.headroom_rows`` on this worker."""
        from benchmarks.headroom import headroom_rows

        return headroom_rows(self, payload)


def run_on_workers(
    cfg: config.Config, run_uri: str, method: str, items: list[tuple[str, Any]], workers: int
) -> list[orchestrate.Outcome]:
    """Call ``BenchWorker.<method>`` on each (item id, payload) with ``workers`` one-CPU actors.

    Ray is started here (local, ``workers`` CPUs) unless the caller already connected, and
    shut down again if it was started here; the pool is closed either way.
    """
    import ray

    owned = not ray.is_initialized()  # a caller's own Ray connection is left as it was
    orchestrate.init_ray("local", num_cpus=workers, object_store_gib=cfg.ray.object_store_gib)
    pool = orchestrate.make_pool(
        orchestrate.PoolSpec(
            BenchWorker, args=(config.to_dict(cfg), run_uri, 1, "cpu"), n_workers=workers
        )
    )
    try:
        return orchestrate.fan_out(
            pool,
            method,
            items,
            max_in_flight=workers,
            timeout_s=cfg.ray.task_timeout_s,
            max_retries=cfg.ray.max_retries,
            progress=orchestrate.Progress(len(items), method.replace("_", " ")),
        )
    finally:
        orchestrate.close_pool(pool)
        if owned:  # before the caller prints: the workers' log lines would follow its JSON
            ray.shutdown()
