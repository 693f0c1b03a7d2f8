"""Files a reader may open are written whole or not at all.

Each is written to a hidden temporary file beside it and renamed over it
(``os.replace``, atomic on POSIX): a run killed at any moment, a full disk or a
Ctrl-C leaves the previous file or the new one, never a truncated one, and the
temporary file is removed on any error.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from .errors import NeedlesimError


@contextmanager
def atomic_open(path: str | Path, mode: str = "w", **kwargs) -> Iterator:
    """``open(path, mode)`` whose content appears at ``path`` only when the block ends
    without an error."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, mode, **kwargs) as fh:
            yield fh
        os.replace(tmp, path)
    except OSError as exc:  # name the file the reader knows, not the temporary one
        tmp.unlink(missing_ok=True)
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_open(path) as fh:
        fh.write(text)


def check_folder_arg(where: str, out, field: str = "out") -> None:
    """A folder argument of an API call (``where``): a non-empty str or a path."""
    if not isinstance(out, str | os.PathLike) or not str(out):
        raise NeedlesimError(f"got {out!r:.80}; allowed: a folder path", file=where,
                             field=field)  # fmt: skip


def make_folder(out: str | Path, field: str = "out") -> Path:
    """Create the results folder before any work, so a bad folder fails at once."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise NeedlesimError(
            f"{out}: exists and is not a folder; allowed: a folder path", field=field
        )
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise NeedlesimError(
            f"{out}: cannot be created ({exc.strerror}); allowed: a writable folder path",
            field=field,
        ) from None
    return out


#: The lock file of a results folder that a needlesim process is writing.
LOCK_NAME = ".needlesim.lock"
_held: dict[Path, int] = {}  # lock path -> depth, in this process


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


@contextmanager
def folder_lock(folder: str | Path, field: str = "out") -> Iterator[None]:
    """Hold ``folder/.needlesim.lock`` while writing there: a second process writing to
    the same folder is refused (one line, naming the holder's pid) instead of the last
    writer winning silently. Re-entrant within a process; a lock left by a process that
    is gone (killed) is taken over."""
    lock = Path(folder) / LOCK_NAME
    if lock in _held:
        _held[lock] += 1
        try:
            yield
        finally:
            _held[lock] -= 1
        return
    me = str(os.getpid())
    try:
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        try:
            holder = int(lock.read_text().strip() or 0)
        except (OSError, ValueError):
            holder = 0
        if holder and _alive(holder):
            raise NeedlesimError(
                f"{folder}: another needlesim process (pid {holder}) is writing here; "
                f"allowed: a folder no other run is writing to (or remove {LOCK_NAME} if "
                f"pid {holder} is not needlesim)",
                field=field,
            ) from None
        write_atomic(lock, me)  # a stale lock: its process is gone
    else:
        try:
            with os.fdopen(fd, "w") as fh:
                fh.write(me)
        except OSError as exc:  # a full disk: no empty lock left behind
            lock.unlink(missing_ok=True)
            raise OSError(exc.errno, exc.strerror, str(lock)) from None
    _held[lock] = 1
    for tmp in Path(folder).glob(".*.tmp*"):  # what writers killed mid-write left
        pid = tmp.name.rpartition(".tmp")[2]
        if pid.isdigit() and int(pid) != os.getpid() and not _alive(int(pid)):
            tmp.unlink(missing_ok=True)
    try:
        yield
    finally:
        del _held[lock]
        lock.unlink(missing_ok=True)


@contextmanager
def deferred_interrupt() -> Iterator[None]:
    """Hold a Ctrl-C (SIGINT) until the block ends, then raise it (KeyboardInterrupt).

    For the last, short part of a run once its results are on disk (events, frames,
    closing the recording): an interrupt there would leave the recording without them
    and report a finished run as interrupted. Only in the main thread (where signal
    handlers live); elsewhere the block runs unprotected.
    """
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, _frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught:
        raise KeyboardInterrupt
