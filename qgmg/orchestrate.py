"""Ray start-up and a generic fan-out over long-lived worker actors.

Knows nothing of trees: it starts Ray in one of three modes, creates a pool of actors, feeds them
items through a bounded in-flight window, retries items whose worker died, records items whose code
raised, enforces a per-task timeout and reports progress. Tasks persist their own results (through
the store) and return small metadata, so nothing large crosses the object store.
"""

from __future__ import annotations

import ipaddress
import os
import re
import secrets
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

from qgmg.errors import QgmgError

LOCAL = "local"
AUTO = "auto"


def init_ray(
    address: str | None = LOCAL,
    *,
    num_cpus: int = 2,
    num_gpus: int | None = None,
    object_store_gib: float = 1.0,
    runtime_env: dict | None = None,
) -> dict[str, Any]:
    """Start or join Ray and return its resources.

    ``address``: ``"local"`` starts a private local cluster with ``num_cpus`` CPUs (the default,
    for a laptop) that listens on 127.0.0.1 only and writes nothing to the home directory;
    ``"auto"`` joins the cluster this process runs in (inside ``ray job submit`` or on a cluster
    node: plain ``ray.init()``); anything else is an explicit address (``ray://host:10001`` or
    ``host:6379``). A process already connected keeps its connection. A cluster that cannot be
    reached, or refuses this process's auth token, is a ``RayConnectError``.
    """
    import ray
    from ray.exceptions import AuthenticationError

    if ray.is_initialized():
        return ray.cluster_resources()
    # Progress bars in workers (no terminal) print a line per update: space them out. Taichi's
    # import starts a thread that asks a server for its latest version and notes the answer in
    # ~/.cache/taichi: no worker has any business calling out or writing there.
    env = {
        "env_vars": {
            "OMP_NUM_THREADS": "1",
            "TI_LOG_LEVEL": "warn",
            "TI_SKIP_VERSION_CHECK": "ON",
            "TQDM_MININTERVAL": "10",
        }
    }
    if runtime_env:
        env = {**runtime_env, "env_vars": {**env["env_vars"], **runtime_env.get("env_vars", {})}}
    where = "a local Ray" if address == LOCAL else f"the Ray cluster at {address or AUTO!r}"
    try:
        if address == LOCAL:
            ensure_local_token()
            with _loopback_node():
                ray.init(
                    address="local",
                    num_cpus=num_cpus,
                    num_gpus=num_gpus,
                    object_store_memory=int(object_store_gib * 2**30),
                    include_dashboard=False,
                    runtime_env=env,
                    log_to_driver=True,
                )
            _check_loopback()
        elif address in (AUTO, None, ""):
            ray.init(runtime_env=env)
        else:
            ray.init(address=address, runtime_env=env)
    except AuthenticationError as e:
        raise RayConnectError(
            f"{where} refused this process's auth token ({_first_line(e)}); give it the "
            f"cluster's token with RAY_AUTH_TOKEN_PATH=FILE (see docs/cluster.md, 'Ray auth token')"
        ) from e
    except ConnectionError as e:
        if address == LOCAL:  # a local start-up that fails is not the user's address at fault
            raise
        raise RayConnectError(f"cannot reach {where}: {_first_line(e)}") from e
    return ray.cluster_resources()


class RayConnectError(QgmgError):
    """Ray could not be started or joined for a reason the user can fix (address, token)."""


# Where Ray looks for its token, in its order: the token itself, a file, ~/.ray/auth_token.
TOKEN_ENV, TOKEN_PATH_ENV = "RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH"


def ensure_local_token() -> None:
    """Give a private local cluster an auth token without touching the home directory.

    Ray's token authentication is on by default, and a bare local ``ray.init`` writes a fresh
    token to ``~/.ray/auth_token``. Instead the token lives only in this process's environment,
    which the Ray processes it starts inherit. It stays there for the life of the process: Ray
    caches the token it loaded, so a second local cluster in this process must use the same one.
    A token the user set (``RAY_AUTH_TOKEN`` or ``RAY_AUTH_TOKEN_PATH``), or auth switched off
    (``RAY_AUTH_MODE=disabled``), is left as it is.
    """
    if os.environ.get("RAY_AUTH_MODE", "").strip().lower() == "disabled":
        return
    if os.environ.get(TOKEN_ENV) or os.environ.get(TOKEN_PATH_ENV):
        return
    os.environ[TOKEN_ENV] = secrets.token_hex(32)  # 256 bits, like Ray's own generator
    from ray._raylet import AuthenticationTokenLoader

    AuthenticationTokenLoader.instance().reset_cache()  # drop a token loaded before this call


def token_source() -> str | None:
    """Where a Ray client here takes its auth token from, looked up in Ray's own order
    (``"RAY_AUTH_MODE=disabled"`` when it needs none), or None when it has none."""
    if os.environ.get("RAY_AUTH_MODE", "").strip().lower() == "disabled":
        return "RAY_AUTH_MODE=disabled"
    if os.environ.get(TOKEN_ENV):
        return TOKEN_ENV
    if os.environ.get(TOKEN_PATH_ENV):
        return f"{TOKEN_PATH_ENV}={os.environ[TOKEN_PATH_ENV]}"
    default = os.path.join(os.path.expanduser("~"), ".ray", "auth_token")
    return default if os.path.isfile(default) else None


@contextmanager
def _loopback_node() -> Iterator[None]:
    """Start the local node on 127.0.0.1, so every server of it listens on loopback only.

    Ray gives a local node the machine's address, and its GCS, raylet, object manager, workers
    and agents then listen on every interface (0.0.0.0, ::). A node whose address is 127.0.0.1
    binds them all to loopback. Ray picks that address only where multi-node clusters are off
    (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, the Windows and macOS default), a setting it reads
    once at import; an explicit ``_node_ip_address="127.0.0.1"`` is turned back into the
    machine's address. So the setting is switched off around the start-up alone.
    """
    from ray._private import ray_constants

    before = ray_constants.ENABLE_RAY_CLUSTER
    ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        yield
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = before


def _check_loopback() -> None:
    """Refuse a local node that Ray started on a reachable address (a Ray upgrade that changed
    how it picks one): it would listen beyond this machine."""
    import ray

    ip = ray.util.get_node_ip_address()
    if not ipaddress.ip_address(ip).is_loopback:
        ray.shutdown()
        raise RuntimeError(f"the local Ray node started on {ip}, not on loopback")


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def in_ray_job() -> bool:
    """True inside ``ray job submit`` or when RAY_ADDRESS points at a cluster."""
    return bool(os.environ.get("RAY_ADDRESS") or os.environ.get("RAY_JOB_ID"))


def default_address() -> str:
    """``auto`` when launched by Ray (job submission, cluster), else ``local``."""
    return AUTO if in_ray_job() else LOCAL


def cap_threads(n: int) -> None:
    """Cap this process's math threads to the CPUs Ray gave it (torch, OpenMP, BLAS)."""
    n = max(1, int(n))
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(n)
    try:
        import torch

        torch.set_num_threads(n)
    except ImportError:  # torch is a dependency, but the orchestration layer does not need it
        pass


# --------------------------------------------------------------------------------------------
# Progress
# --------------------------------------------------------------------------------------------


class Progress:
    """A tqdm bar in a terminal; otherwise one summary line every ``every_s`` seconds.

    Either way ``snapshot()`` is written through ``sink`` (e.g. ``run.write_json('progress.json')``)
    so a job under ``ray job submit`` can be watched from its run folder.
    """

    def __init__(
        self,
        total: int,
        desc: str,
        *,
        sink: Callable[[dict], None] | None = None,
        every_s: float = 5.0,
        tty: bool | None = None,
        stream: Any = None,
    ) -> None:
        self.total, self.desc, self.sink, self.every_s = total, desc, sink, every_s
        self.stream = stream or sys.stderr
        self.done = self.failed = self.skipped = 0
        self.start = time.monotonic()
        self._last = 0.0
        tty = self.stream.isatty() if tty is None else tty
        self._bar = None
        if tty:
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, file=self.stream, dynamic_ncols=True)

    def skip(self, n: int) -> None:
        """Count ``n`` items already committed by an earlier run."""
        self.skipped += n
        if self._bar is not None:
            self._bar.update(n)
        self._report(force=False)

    def update(self, ok: bool) -> None:
        """Count one finished item."""
        if ok:
            self.done += 1
        else:
            self.failed += 1
        if self._bar is not None:
            self._bar.update(1)
            self._bar.set_postfix(failed=self.failed, refresh=False)
        self._report(force=False)

    def snapshot(self) -> dict[str, Any]:
        """Done, failed, skipped, rate (items/s of this run) and ETA in seconds."""
        elapsed = time.monotonic() - self.start
        finished = self.done + self.failed
        rate = finished / elapsed if elapsed > 0 else 0.0
        left = self.total - finished - self.skipped
        eta = left / rate if rate > 0 else None
        return {
            "stage": self.desc,
            "total": self.total,
            "done": self.done,
            "failed": self.failed,
            "skipped": self.skipped,
            "elapsed_s": round(elapsed, 2),
            "rate_per_s": round(rate, 4),
            "eta_s": None if eta is None else round(eta, 1),
            "time": time.time(),
        }

    def close(self) -> dict[str, Any]:
        """Final report; returns the last snapshot."""
        if self._bar is not None:
            self._bar.close()
        return self._report(force=True)

    def _report(self, force: bool) -> dict[str, Any]:
        now = time.monotonic()
        if not force and now - self._last < self.every_s:
            return {}
        self._last = now
        snap = self.snapshot()
        if self._bar is None:
            eta = "?" if snap["eta_s"] is None else f"{snap['eta_s']:.0f}s"
            print(
                f"[{self.desc}] {snap['done'] + snap['skipped']}/{self.total} done, "
                f"{snap['failed']} failed, {snap['rate_per_s']:.3g}/s, eta {eta}",
                file=self.stream,
                flush=True,
            )
        if self.sink is not None:
            self.sink(snap)
        return snap


# --------------------------------------------------------------------------------------------
# Fan-out
# --------------------------------------------------------------------------------------------


@dataclass
class Outcome:
    """What became of one item: its result metadata or its error."""

    item_id: str
    ok: bool
    result: Any = None
    error: str | None = None
    attempts: int = 1
    wall_s: float = 0.0


@dataclass
class PoolSpec:
    """How to build the worker actors: a class, its constructor arguments, its resources."""

    cls: type
    args: tuple = ()
    kwargs: dict = field(default_factory=dict)
    n_workers: int = 2
    num_cpus: float = 1.0
    num_gpus: float = 0.0
    max_restarts: int = 3


class WorkerStartError(QgmgError):
    """The worker actors could not be built (their constructor raised): nothing can run."""


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def creation_error(err: BaseException) -> str:
    """The constructor's own error (``Type: message``) out of Ray's report of an actor that died
    in its creation task, which carries it only as the text of the remote traceback."""
    lines = _ANSI.sub("", str(err)).rstrip().splitlines()
    frames = [i for i, ln in enumerate(lines) if ln.startswith("  File ")]
    if not frames:
        return lines[-1].strip() if lines else type(err).__name__
    tail = lines[frames[-1] + 1 :]
    while tail and (not tail[0].strip() or tail[0].startswith(" ")):  # the frame's code lines
        tail = tail[1:]
    return "\n".join(tail).strip() or lines[-1].strip()


def make_pool(spec: PoolSpec) -> list[Any]:
    """Create ``spec.n_workers`` actors (restartable, so a dead worker comes back)."""
    import ray

    remote = ray.remote(spec.cls).options(
        num_cpus=spec.num_cpus, num_gpus=spec.num_gpus, max_restarts=spec.max_restarts
    )
    return [remote.remote(*spec.args, **spec.kwargs) for _ in range(spec.n_workers)]


def close_pool(pool: list[Any], timeout_s: float = 60.0) -> None:
    """End a pool's actors: each first asked to ``close`` (so it can let go of what it holds:
    a worker's Taichi writes its compiled kernels to the disk cache only when it ends cleanly),
    then killed whatever it answered."""
    import ray

    closing = [a.close.remote() for a in pool if hasattr(a, "close")]
    if closing:
        ray.wait(closing, num_returns=len(closing), timeout=timeout_s)
    for actor in pool:
        ray.kill(actor)


def lockstep_groups(items: list, size: int, workers: int = 1) -> list[list]:
    """``items`` in order, in groups of at most ``size`` sized to the work left: each group takes
    at most 1/(2 * ``workers``) of what remains, so a stage's last groups are small and the
    workers finish together instead of idling behind a few large ones (guided scheduling)."""
    size, share = max(1, int(size)), 2 * max(1, int(workers))
    out, i = [], 0
    while i < len(items):
        n = min(size, max(1, -(-(len(items) - i) // share)))
        out.append(items[i : i + n])
        i += n
    return out


def fan_out(
    pool: list[Any],
    method: str,
    items: Iterable[tuple[str, Any]],
    *,
    max_in_flight: int | None = None,
    timeout_s: float = 3600.0,
    max_retries: int = 3,
    progress: Progress | None = None,
    on_outcome: Callable[[Outcome], None] | None = None,
) -> list[Outcome]:
    """Run ``actor.<method>(payload)`` for every ``(item_id, payload)``, in completion order.

    At most ``max_in_flight`` calls are outstanding (default: two per actor, so each actor has its
    next item queued while it works). A call whose actor died (crash, SIGKILL, ``os._exit``) or that
    ran past ``timeout_s`` is retried up to ``max_retries`` times on a live actor; a call whose code
    raised is recorded as failed with its message and never retried (it would raise again: results
    are seeded by item id). Returns one Outcome per item. Workers whose constructor raised
    fail the whole call with a ``WorkerStartError`` that names the constructor's error.
    """
    import ray
    from ray.exceptions import ActorUnavailableError, GetTimeoutError, RayActorError, RayTaskError

    if not pool:
        raise ValueError("fan_out needs at least one worker actor")
    window = max_in_flight or 2 * len(pool)
    queue = list(items)[::-1]  # pop() from the end keeps the caller's order
    load = {i: 0 for i in range(len(pool))}
    running: dict[Any, tuple[str, Any, int, int, float]] = {}  # ref -> id, payload, actor, try, t0
    attempts: dict[str, int] = {}  # submissions per item
    failures: dict[str, int] = {}  # deaths and timeouts per item, bounded by max_retries
    unavailable: dict[str, int] = {}  # calls refused by a restarting actor, bounded separately
    max_unavailable = 40  # x 0.25 s: a restart that takes longer than ~10 s counts as a death
    outcomes: list[Outcome] = []

    def submit(item_id: str, payload: Any) -> None:
        actor = min(load, key=load.get)
        attempts[item_id] = attempts.get(item_id, 0) + 1
        ref = getattr(pool[actor], method).remote(payload)
        load[actor] += 1
        running[ref] = (item_id, payload, actor, attempts[item_id], time.monotonic())

    def finish(outcome: Outcome) -> None:
        outcomes.append(outcome)
        if progress is not None:
            progress.update(outcome.ok)
        if on_outcome is not None:
            on_outcome(outcome)

    def retry_or_fail(item_id: str, payload: Any, why: str, t0: float) -> None:
        failures[item_id] = failures.get(item_id, 0) + 1
        unavailable.pop(item_id, None)
        if failures[item_id] <= max_retries:
            queue.append((item_id, payload))
        else:
            finish(Outcome(item_id, False, None, why, attempts[item_id], time.monotonic() - t0))

    while queue or running:
        while queue and len(running) < window:
            submit(*queue.pop())
        ready, _ = ray.wait(list(running), num_returns=1, timeout=1.0)
        now = time.monotonic()
        for ref in ready:
            item_id, payload, actor, n, t0 = running.pop(ref)
            load[actor] -= 1
            try:
                result = ray.get(ref, timeout=0)
            except RayTaskError as e:  # the item's own code raised: record, do not retry
                msg = f"{type(e.cause).__name__}: {e.cause}" if e.cause else str(e)
                finish(Outcome(item_id, False, None, msg, n, now - t0))
            except ActorUnavailableError as e:  # died, or still restarting: give it a moment
                unavailable[item_id] = unavailable.get(item_id, 0) + 1
                time.sleep(0.25)
                if unavailable[item_id] > max_unavailable:
                    retry_or_fail(item_id, payload, f"worker unavailable: {e}", t0)
                else:
                    queue.append((item_id, payload))
            except (RayActorError, GetTimeoutError) as e:  # the worker died: retry elsewhere
                if getattr(e, "actor_init_failed", False):
                    # Its constructor raised: Ray never restarts such an actor, and every
                    # actor of the pool runs the same constructor on the same arguments.
                    raise WorkerStartError(
                        f"the workers failed to start: {creation_error(e)}"
                    ) from e
                retry_or_fail(item_id, payload, f"worker died: {type(e).__name__}", t0)
            else:
                finish(Outcome(item_id, True, result, None, n, now - t0))
        for ref, (item_id, payload, actor, _n, t0) in list(running.items()):
            if now - t0 > timeout_s:  # hung: restart that actor, retry its item
                running.pop(ref)
                load[actor] -= 1
                ray.kill(pool[actor], no_restart=False)
                retry_or_fail(item_id, payload, f"timed out after {timeout_s:g} s", t0)
    return outcomes
