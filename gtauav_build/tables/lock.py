"""One writer at a time: an advisory lock per dataset or run folder.

``writer_lock(folder, command)`` takes an exclusive ``flock`` on
FOLDER/.gtauav.lock and writes the holder's pid and command into it. A second
writer fails at once with a one-line error naming the holder. The kernel drops
a flock when its process dies (kill -9 included), so a stale lock is never in
the way: the next writer simply takes it. Readers take no lock.

Re-entrant within a process (the demo and the importers call tile, render and
pair on a folder they already hold); a flock held through another open file
of the same process would otherwise refuse its own holder.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import inspect
import os
import sys
from pathlib import Path
from typing import Iterator

from ..errors import DatasetError
from .atomic import remove_stale_temporaries

LOCK_NAME = ".gtauav.lock"
_held: dict[str, list] = {}  # resolved folder -> [open file, depth]


@contextlib.contextmanager
def writer_lock(folder: Path, command: str | None = None) -> Iterator[None]:
    """Hold the writer lock of ``folder`` for the block (see the module docstring)."""
    folder = Path(folder)
    created = not folder.exists()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DatasetError(f"{folder}: cannot create the folder ({exc.strerror}); check the path and permissions") from exc
    key = str(folder.resolve())
    if key in _held:
        _held[key][1] += 1
        try:
            yield
        finally:
            _held[key][1] -= 1
        return
    path = folder / LOCK_NAME
    try:
        fh = open(path, "a+")
    except OSError as exc:
        raise DatasetError(f"{path}: cannot open the lock file ({exc.strerror}); is {folder} writable?") from exc
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.seek(0)
        holder = fh.read().strip() or "a process that has not written its name yet"
        fh.close()
        raise DatasetError(f"{folder}: another gtauav command is writing it ({holder}); "
                           "wait for it to finish, or stop it") from None
    fh.seek(0)
    fh.truncate()
    fh.write(f"pid {os.getpid()}: {command or ' '.join(sys.argv)}\n")
    fh.flush()
    _held[key] = [fh, 1]
    remove_stale_temporaries(folder)  # the sole writer now: any *.part-* here is a dead writer's leftover
    try:
        yield
    finally:
        _held.pop(key, None)
        with contextlib.suppress(OSError):
            fh.seek(0)
            fh.truncate()
        fcntl.flock(fh, fcntl.LOCK_UN)
        fh.close()
        if created and [p.name for p in folder.iterdir()] == [LOCK_NAME]:  # a command that failed leaves no folder
            with contextlib.suppress(OSError):
                path.unlink()
                folder.rmdir()


def locked(*names: str):
    """Decorator: hold ``writer_lock`` on the first of the named folder arguments that is given.

    Under torchrun only rank 0 takes it (the other ranks write nothing)."""
    def decorate(fn):
        sig = inspect.signature(fn)

        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            bound = sig.bind(*args, **kwargs)
            bound.apply_defaults()
            folder = next((bound.arguments[n] for n in names if bound.arguments.get(n) is not None), None)
            if folder is None or os.environ.get("RANK", "0") != "0":
                return fn(*args, **kwargs)
            with writer_lock(Path(folder)):
                return fn(*args, **kwargs)

        return wrapper

    return decorate
