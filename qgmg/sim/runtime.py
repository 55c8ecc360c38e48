"""Taichi start-up: once per process, chosen by the caller, never at import."""

from __future__ import annotations

_initialised: tuple[str, int] | None = None


def initialised() -> tuple[str, int] | None:
    """The (arch, threads) Taichi was initialised with in this process, or None."""
    return _initialised


def init_taichi(arch: str = "cpu", threads: int = 1, debug: bool = False) -> tuple[str, int]:
    """Initialise Taichi once for this process; later calls return the first (arch, threads).

    ``arch`` is ``cpu``, ``cuda`` or ``gpu``; ``threads`` caps CPU threads (a Ray worker passes the
    CPUs it was given). Taichi cannot be re-initialised without invalidating every field, so a
    second call with other settings keeps the first and says so in its return value.
    """
    global _initialised
    if _initialised is not None:
        return _initialised
    import taichi as ti

    archs = {"cpu": ti.cpu, "cuda": ti.cuda, "gpu": ti.gpu}
    if arch not in archs:
        raise ValueError(f"unknown Taichi arch {arch!r}; expected one of {', '.join(archs)}")
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    ti.init(
        arch=archs[arch],
        cpu_max_num_threads=threads,
        default_fp=ti.f32,
        random_seed=0,
        debug=debug,
        log_level=ti.WARN,
        offline_cache=True,
        # Taichi's control-flow-graph passes grow superlinearly with the world's one-launch
        # step kernel (2-3 minutes of compile); without them it compiles in under a minute and
        # runs as fast.
        cfg_optimization=False,
    )
    _initialised = (arch, threads)
    return _initialised


def shutdown_taichi() -> None:
    """End this process's Taichi program (worlds die with it): its compiled kernels are written
    to the disk cache now, where a process killed without a clean exit would lose them."""
    global _initialised
    if _initialised is None:
        return
    import taichi as ti

    ti.reset()
    _initialised = None
