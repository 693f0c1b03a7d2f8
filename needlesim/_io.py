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
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_open(path) as fh:
        fh.write(text)


def make_folder(out: str | Path, field: str = "--out") -> Path:
    """Create the results folder before any work, so a bad folder fails at once."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise NeedlesimError(
            "exists and is not a folder; allowed: a folder path", file=str(out), field=field
        )
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise NeedlesimError(
            f"cannot be created ({exc.strerror}); allowed: a writable folder path",
            file=str(out),
            field=field,
        ) from None
    return out
