"""One writer per run: the lock a driver holds while it writes a run.

On this machine's disk (or a shared mount with POSIX locks, such as NFSv4) the lock is an
exclusive ``flock`` on ``<run>/lock.json``, which also records its holder (host, pid, start time).
The kernel releases it when the holder exits in any way, so a lock whose holder is gone is taken
over at once and safely: there is no stale state to judge. On S3 the lock is the object itself,
created only if absent (If-None-Match) and kept fresh by a heartbeat; a lock whose heartbeat is
older than ``stale_s`` belongs to a driver that is gone and is taken over. Every rewrite of it (a
beat, a takeover, the release) is conditional on the ETag its writer last saw (If-Match), so two
drivers taking over one stale lock cannot both win, and a driver that lost its lock cannot write
over its successor's. Other file systems check and then write, which two drivers can both pass.

A process may take the lock of a run it already holds (nested stages); it is released when the
outermost holder lets go.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import socket
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

from qgmg.store import fs as sfs
from qgmg.store.errors import StoreError

LOCK_FILE = "lock.json"


class RunLockedError(StoreError):
    """Another driver holds the run; the message names it."""


class LockLostError(StoreError):
    """This driver's lock was taken over (it stalled past the stale time): it must stop writing."""


@dataclass
class _Held:
    """A lock this process holds: how many times, and what releases it."""

    count: int
    release: Any
    holder: dict[str, Any] = field(default_factory=dict)
    # On S3: raises LockLostError if the lock is no longer this driver's (None elsewhere: a
    # kernel lock cannot be taken from a live holder, however long it stalls).
    confirm: Any = None


def ensure_held(root: str) -> None:
    """LockLostError if this process held the lock of the run at ``root`` and lost it since; a
    no-op if it holds none (a worker writes under its driver's lock) or holds it still.

    A driver stopped (SIGSTOP, a frozen VM, a long GC pause) past the lock's stale time may have
    been replaced by another driver; the first write after it resumes finds that out here, before
    it writes, instead of a heartbeat later."""
    held = _HELD.get(sfs.join(root, LOCK_FILE))
    if held is not None and held.confirm is not None:
        held.confirm()


_HELD: dict[str, _Held] = {}
_GUARD = threading.Lock()


def holder_text(holder: dict[str, Any] | None) -> str:
    """A lock holder as words: host, pid and start time."""
    if not holder:
        return "a driver that is starting (no holder recorded yet)"
    return (
        f"host {holder.get('host', '?')}, pid {holder.get('pid', '?')}, "
        f"since {holder.get('started', '?')}"
    )


def _me() -> dict[str, Any]:
    now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    return {
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "started": now,
        "token": uuid.uuid4().hex,
        "heartbeat": time.time(),
    }


def _parse(data: bytes) -> dict[str, Any] | None:
    try:
        obj = json.loads(data) if data.strip() else None
    except (json.JSONDecodeError, UnicodeDecodeError):
        return {"host": "?", "pid": "?", "started": "? (unreadable lock file)"}
    return obj if isinstance(obj, dict) else None


class RunLock:
    """The lock of one run; ``with RunLock(fs, root, uri): ...`` holds it for the block."""

    def __init__(
        self,
        fs: Any,
        root: str,
        uri: str,
        *,
        heartbeat_s: float = 10.0,
        stale_s: float = 60.0,
        objects: Any = None,
        on_release: Any = None,
    ) -> None:
        """``objects``: the run's ObjectStore on S3 (conditional puts); ``on_release``: called by
        the last holder just before it lets go (still holding the lock)."""
        self.fs, self.root, self.uri = fs, root, uri
        self.objects, self.on_release = objects, on_release
        self.path = sfs.join(root, LOCK_FILE)
        self.heartbeat_s, self.stale_s = heartbeat_s, stale_s
        self.took_over: dict[str, Any] | None = None  # the gone holder this lock replaced
        self._confirm: Any = None  # on S3: raises LockLostError once the lock is another's

    def __enter__(self) -> RunLock:
        self.acquire()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()

    def holder(self) -> dict[str, Any] | None:
        """Who holds the lock now as far as the lock file says (None: nobody recorded)."""
        try:
            return _parse(sfs.read_file(self.fs, self.path))
        except FileNotFoundError:
            return None

    def acquire(self) -> None:
        """Take the lock, or RunLockedError naming the live holder."""
        with _GUARD:
            held = _HELD.get(self.path)
            if held is not None:
                held.count += 1
                return
            self._confirm = None
            if sfs.is_local(self.fs):
                release, holder = self._acquire_local()
            elif self.objects is not None:
                release, holder = self._acquire_conditional()
            else:
                release, holder = self._acquire_object()
            confirm = self._confirm
            _HELD[self.path] = _Held(1, self._with_hook(release, confirm), holder, confirm)

    def release(self) -> None:
        """Let go of one hold; the last one frees the lock."""
        with _GUARD:
            held = _HELD.get(self.path)
            if held is None:
                return
            held.count -= 1
            if held.count == 0:
                del _HELD[self.path]
                held.release()

    def _with_hook(self, release, confirm=None):
        hook = self.on_release
        if hook is None:
            return release

        def run_hook_then_release() -> None:
            try:
                if confirm is not None:
                    try:
                        confirm()
                    except LockLostError:
                        return  # the hook writes: not over a successor's run
                hook()
            finally:
                release()

        return run_hook_then_release

    def _refused(self, holder: dict[str, Any] | None, beat: float) -> RunLockedError:
        return RunLockedError(
            f"{self.uri}: the run is held by another driver ({holder_text(holder)}, "
            f"last heartbeat {time.time() - beat:.0f} s ago); wait for it to finish or "
            "stop it, then rerun"
        )

    # ---------------------------------------------------------------- this machine's disk

    def _acquire_local(self):
        import fcntl

        os.makedirs(self.root, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _parse(os.pread(fd, 1 << 16, 0))
            os.close(fd)
            raise RunLockedError(
                f"{self.uri}: the run is held by another driver ({holder_text(holder)}); "
                "wait for it to finish or stop it, then rerun"
            ) from None
        previous = _parse(os.pread(fd, 1 << 16, 0))
        self.took_over = previous  # a holder recorded but not holding: it is gone
        me = _me()
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(me, sort_keys=True) + "\n").encode(), 0)
        os.fsync(fd)

        def release() -> None:
            os.ftruncate(fd, 0)  # nobody recorded: the next holder took over nothing
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

        return release, me

    # ---------------------------------------------------------------- S3: conditional puts

    def _acquire_conditional(self):
        objects = self.objects
        me = _me()

        def body() -> bytes:
            return (json.dumps(me, sort_keys=True) + "\n").encode()

        etag = objects.create(self.path, body())
        if etag is None:
            got = objects.get(self.path)
            if got is None:  # released in between: try once more, as a newcomer
                etag = objects.create(self.path, body())
                if etag is None:
                    raise RunLockedError(f"{self.uri}: another driver took the run's lock first")
            else:
                holder = _parse(got[0])
                beat = (holder or {}).get("heartbeat")
                if isinstance(beat, (int, float)) and time.time() - beat < self.stale_s:
                    raise self._refused(holder, beat)
                self.took_over = holder
                etag = objects.replace(self.path, body(), got[1])  # only over what we judged
                if etag is None:
                    raise RunLockedError(f"{self.uri}: another driver took the run's lock first")
        # The ETag of our last write, when it was confirmed (monotonic clock: it runs on while
        # the process is stopped), and who took the lock over once a beat found it gone.
        state: dict[str, Any] = {"etag": etag, "confirmed": time.monotonic(), "lost": None}
        stop = threading.Event()
        beating = threading.Lock()  # one rewrite at a time: a beat or a writer's confirmation

        def renew() -> None:
            """Rewrite the lock over our last ETag; marks it lost if another driver's it is."""
            with beating:
                if state["lost"] is not None:
                    return
                me["heartbeat"] = time.time()
                new = objects.replace(self.path, body(), state["etag"])
                if new is None:
                    got = objects.get(self.path)
                    state["lost"] = _parse(got[0]) if got is not None else {}
                    return
                state["etag"], state["confirmed"] = new, time.monotonic()

        def beat() -> None:
            while not stop.wait(self.heartbeat_s):
                try:
                    renew()
                except OSError:
                    continue  # the store is unreachable for now: beat again later
                if state["lost"] is not None:
                    return  # taken over: this driver's writes are no longer the run's

        def confirm() -> None:
            # Beats more than half the stale time late mean this process may have stalled past
            # it: renew before writing, which finds a successor if there is one.
            if state["lost"] is None and time.monotonic() - state["confirmed"] > self.stale_s / 2:
                renew()
            if state["lost"] is not None:
                raise LockLostError(
                    f"{self.uri}: this driver lost the run's lock to another "
                    f"({holder_text(state['lost'])}) while it was stalled past the lock's stale "
                    f"time ({self.stale_s:g} s); it stops writing (the other driver goes on)"
                )

        thread = threading.Thread(target=beat, name="qgmg-run-lock", daemon=True)
        thread.start()

        def release() -> None:
            stop.set()
            thread.join(timeout=5)
            if state["lost"] is None:
                objects.delete(self.path, state["etag"])  # not a successor's lock

        self._confirm = confirm  # ensure_held's check, for the writes made under this lock
        return release, me

    # ---------------------------------------------------------------- other file systems

    def _acquire_object(self):
        me = _me()
        data = (json.dumps(me, sort_keys=True) + "\n").encode()
        if not sfs.create_exclusive(self.fs, self.path, data):
            holder = self.holder()
            beat = (holder or {}).get("heartbeat")
            if isinstance(beat, (int, float)) and time.time() - beat < self.stale_s:
                raise self._refused(holder, beat)
            self.took_over = holder
            sfs.delete(self.fs, self.path)
            if not sfs.create_exclusive(self.fs, self.path, data):
                raise RunLockedError(f"{self.uri}: another driver took the run's lock first")
        stop = threading.Event()

        def beat() -> None:
            while not stop.wait(self.heartbeat_s):
                mine = self.holder()
                if not mine or mine.get("token") != me["token"]:
                    return  # taken over: this driver's writes are no longer the run's
                me["heartbeat"] = time.time()
                sfs.write_file(self.fs, self.path, (json.dumps(me, sort_keys=True) + "\n").encode())

        thread = threading.Thread(target=beat, name="qgmg-run-lock", daemon=True)
        thread.start()

        def release() -> None:
            stop.set()
            thread.join(timeout=5)
            mine = self.holder()
            if mine and mine.get("token") == me["token"]:
                sfs.delete(self.fs, self.path)

        return release, me
