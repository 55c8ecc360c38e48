"""The base of every error a user causes (bad config, bad run folder, failed items, full disk),
and the one boundary that turns such errors into a line on stderr.

Entry points (``qgmg``, ``jobs/*.py``) run their body through ``run_guarded``: a user-caused
error is printed as one line and the process exits non-zero; anything else is a bug and keeps its
traceback. Each layer raises its own subclass (``ConfigError``, ``StoreError``, ...), so
catching this one type never hides a genuine bug behind a ``ValueError``.
"""

from __future__ import annotations

import errno
import os
import select
import sys
from collections.abc import Callable
from typing import TextIO

# The exit status of a user-caused error (argparse uses the same for bad arguments).
USER_ERROR = 2

# OSErrors that say something about the user's files or machine, not about the code: a missing
# or misnamed path, a folder where a file was expected, no permission, a full or read-only disk.
USER_OS_ERRORS = (FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError)
DISK_FULL = frozenset({errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)})  # disk, quota
USER_ERRNOS = DISK_FULL | {errno.EROFS}
INTERRUPTED = 130  # the shell's status for a process ended by Ctrl-C (128 + SIGINT)
CLOSED_PIPE = 141  # the shell's status for a writer whose reader went away (128 + SIGPIPE)


class QgmgError(Exception):
    """A user-caused error: the message alone says what was wrong and what was expected."""


class UsageError(QgmgError, ValueError):
    """A command's arguments are wrong or do not fit together (a ValueError, as argparse's are)."""


def user_message(exc: BaseException) -> str | None:
    """The one-line report of a user-caused error, or None when ``exc`` is a bug.

    A Ray task error (a trainer that raised on its worker) is judged by the error it carries,
    and reports that error's message rather than the remote traceback.
    """
    cause = _ray_task_cause(exc)
    if cause is not None:
        return user_message(cause)
    if isinstance(exc, QgmgError):
        return str(exc) or type(exc).__name__
    if not isinstance(exc, OSError):
        return None
    if exc.errno in DISK_FULL:
        where = f" writing {exc.filename}" if exc.filename else ""
        return f"disk full{where} ({exc.strerror}): free some space and rerun; the run resumes"
    if isinstance(exc, USER_OS_ERRORS) or exc.errno in USER_ERRNOS:
        if exc.filename is not None and exc.strerror:
            return f"{exc.filename}: {exc.strerror}"
        return str(exc) or type(exc).__name__
    return None


def run_guarded(
    fn: Callable[[], int | None], prog: str, debug: bool = False, stream: TextIO | None = None
) -> int:
    """Run an entry point's body and return its exit status.

    A user-caused error (``user_message``) prints ``<prog>: error: <message>`` and returns
    ``USER_ERROR``, Ctrl-C returns ``INTERRUPTED``; with ``debug`` both are raised with their
    traceback instead, as every bug is. Output into a pipe whose reader stopped reading (``|
    head``) ends quietly with ``CLOSED_PIPE``, as a command killed by SIGPIPE would.
    """
    try:
        return int(fn() or 0)
    except BrokenPipeError:
        if not _stdout_closed():
            raise  # a socket's peer went away: a bug or a fault, not a reader done reading
        _drop_stdout()
        return CLOSED_PIPE
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"{prog}: interrupted; rerun the same command to resume", file=stream or sys.stderr)
        return INTERRUPTED
    except Exception as exc:
        message = None if debug else user_message(exc)
        if message is None:
            raise
        print(f"{prog}: error: {message}", file=stream or sys.stderr, flush=True)
        return USER_ERROR


def _stdout_closed() -> bool:
    """Whether stdout is a pipe whose reader has closed it (``qgmg query ... | head``)."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):
        return False  # not a file (a test's capture): not a pipe anyone closed
    if not hasattr(select, "poll"):
        return True  # no poll (Windows): the broken pipe can only have been stdout's
    poller = select.poll()
    poller.register(fd, select.POLLOUT)
    # The write end of a pipe with no reader left polls as an error.
    return any(events & select.POLLERR for _fd, events in poller.poll(0))


def _drop_stdout() -> None:
    """Point stdout at the null device, so the interpreter's last flush of what is still
    buffered does not fail on the closed pipe again (and print a warning) at exit."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)


def _ray_task_cause(exc: BaseException) -> BaseException | None:
    """The error a ``ray.exceptions.RayTaskError`` carries, without importing Ray."""
    ray_exceptions = sys.modules.get("ray.exceptions")
    if ray_exceptions is None or not isinstance(exc, ray_exceptions.RayTaskError):
        return None
    cause = getattr(exc, "cause", None)
    return cause if isinstance(cause, BaseException) and cause is not exc else None
