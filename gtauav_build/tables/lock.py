"""Many readers or one writer: an advisory lock per dataset or run folder.

``writer_lock(folder, command)`` takes an exclusive ``flock`` on
FOLDER/.gtauav.lock and writes the holder's pid and command into it;
``reader_lock(folder, command)`` takes a shared one and adds a line to
FOLDER/.gtauav.readers. Any number of readers (train, eval, localize, index,
bench) share a folder; a writer facing readers, or a reader facing a writer,
fails at once with a one-line error naming the holders. Refusing rather than
waiting is deliberate: a reader may be a training run of hours, and a command
that waits without a word looks hung.

The kernel drops a flock when its process dies (kill -9 included), so a stale
lock is never in the way; a dead reader's line is ignored (its pid is gone)
and the next writer clears the file.

Re-entrant within a process (the demo and the importers call tile, render and
pair on a folder they already hold, bench calls train and eval): a writer
covers reading, and a reader that goes on to write upgrades its lock when no
other process reads.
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
READERS_NAME = ".gtauav.readers"
_held: dict[str, list] = {}  # resolved folder -> [open file, depth, "read" | "write"]


def _command(command: str | None) -> str:
    return command or " ".join(Path(a).name if i == 0 else a for i, a in enumerate(sys.argv))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # PermissionError: alive, under another user
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    return True


def _name_holder(fh, command: str | None) -> None:
    """Write this process's pid and command into the lock file (what a refused command shows)."""
    fh.seek(0)
    fh.truncate()
    fh.write(f"pid {os.getpid()}: {_command(command)}\n")
    fh.flush()


def _clear_holder(fh) -> None:
    with contextlib.suppress(OSError):
        fh.seek(0)
        fh.truncate()


def _readers(folder: Path) -> list[str]:
    """'pid N: command' of the live readers of ``folder`` (other than this process)."""
    try:
        lines = (folder / READERS_NAME).read_text(errors="replace").splitlines()
    except OSError:
        return []
    out = []
    for line in lines:
        pid = line.partition(":")[0].removeprefix("pid ").strip()
        if pid.isdigit() and int(pid) != os.getpid() and _alive(int(pid)) and line not in out:
            out.append(line)
    return out


def _refusal(folder: Path, fh, wanted: str) -> DatasetError:
    fh.seek(0)
    writer = fh.read().strip()
    readers = _readers(folder)
    if writer:
        return DatasetError(f"{folder}: another gtauav command is writing it ({writer}); wait for it to finish, "
                            "or stop it")
    if readers and wanted == "write":
        more = f" and {len(readers) - 3} more" if len(readers) > 3 else ""
        return DatasetError(f"{folder}: being read by {'; '.join(readers[:3])}{more}; writing now would change what "
                            "they read: wait for them to finish, or stop them")
    return DatasetError(f"{folder}: another gtauav command holds it (a process that has not written its name yet); "
                        "wait for it to finish, or stop it")


def _open_lock(folder: Path, create: bool):
    path = folder / LOCK_NAME
    try:
        return open(path, "a+")
    except OSError as exc:
        if not create and path.exists():  # a read-only dataset: a shared flock needs only read access
            with contextlib.suppress(OSError):
                return open(path)
        if not create:
            return None  # nobody can write a folder we cannot create a file in through this path either
        raise DatasetError(f"{path}: cannot open the lock file ({exc.strerror}); is {folder} writable?") from exc


def _take(fh, folder: Path, mode: str) -> None:
    """flock ``fh`` exclusive ("write") or shared ("read") without waiting; refused naming the holders."""
    try:
        fcntl.flock(fh, (fcntl.LOCK_EX if mode == "write" else fcntl.LOCK_SH) | fcntl.LOCK_NB)
    except BlockingIOError:
        err = _refusal(folder, fh, mode)
        fh.close()
        raise err from None


@contextlib.contextmanager
def _reenter(key: str, mode: str, folder: Path, command: str | None) -> Iterator[None]:
    entry = _held[key]
    upgraded = False
    if mode == "write" and entry[2] == "read":
        try:
            fcntl.flock(entry[0], fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise _refusal(folder, entry[0], "write") from None
        entry[2], upgraded = "write", True
        _name_holder(entry[0], command)
    entry[1] += 1
    try:
        yield
    finally:
        entry[1] -= 1
        if upgraded:
            _clear_holder(entry[0])
            fcntl.flock(entry[0], fcntl.LOCK_SH)
            entry[2] = "read"


@contextlib.contextmanager
def writer_lock(folder: Path, command: str | None = None) -> Iterator[None]:
    """Hold the exclusive lock of ``folder`` for the block (see the module docstring)."""
    folder = Path(folder)
    created = not folder.exists()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DatasetError(f"{folder}: cannot create the folder ({exc.strerror}); check the path and permissions") from exc
    key = str(folder.resolve())
    if key in _held:
        with _reenter(key, "write", folder, command):
            yield
        return
    new_lock = not (folder / LOCK_NAME).exists()
    fh = _open_lock(folder, create=True)
    _take(fh, folder, "write")
    _name_holder(fh, command)
    with contextlib.suppress(OSError):
        (folder / READERS_NAME).unlink()  # no reader holds the folder now: their lines are stale
    _held[key] = [fh, 1, "write"]
    remove_stale_temporaries(folder)  # the sole writer now: any *.part-* here is a dead writer's leftover
    failed = False
    try:
        yield
    except BaseException:
        failed = True
        raise
    finally:
        if failed and new_lock and not created:  # a refused command leaves no lock file in a folder it did not own
            with contextlib.suppress(OSError):
                (folder / LOCK_NAME).unlink()
        _held.pop(key, None)
        _clear_holder(fh)
        fcntl.flock(fh, fcntl.LOCK_UN)
        fh.close()
        if created and [p.name for p in folder.iterdir()] == [LOCK_NAME]:  # a command that failed leaves no folder
            with contextlib.suppress(OSError):
                (folder / LOCK_NAME).unlink()
                folder.rmdir()


@contextlib.contextmanager
def reader_lock(folder: Path, command: str | None = None) -> Iterator[None]:
    """Hold a shared lock of the existing folder ``folder`` for the block: no writer can replace what
    is read meanwhile (see the module docstring)."""
    folder = Path(folder)
    if not folder.is_dir():  # the reader's own checks say what is missing
        yield
        return
    key = str(folder.resolve())
    if key in _held:
        with _reenter(key, "read", folder, command):
            yield
        return
    fh = _open_lock(folder, create=False)
    if fh is None:
        yield
        return
    _take(fh, folder, "read")
    with contextlib.suppress(OSError):
        with open(folder / READERS_NAME, "a") as readers:  # O_APPEND: concurrent readers' lines do not mix
            readers.write(f"pid {os.getpid()}: {_command(command)}\n")
    _held[key] = [fh, 1, "read"]
    try:
        yield
    finally:
        _held.pop(key, None)
        fcntl.flock(fh, fcntl.LOCK_UN)
        fh.close()


def locked(*names: str, reads: tuple[str, ...] = ()):
    """Decorator: hold ``writer_lock`` on the first of the named folder arguments that is given, and
    ``reader_lock`` on each of the ``reads`` arguments that is given.

    The names are checked against the signature when the function is decorated, so renaming a
    parameter fails at import instead of silently running unlocked. Under torchrun only rank 0 takes
    the writer lock (the other ranks write nothing); every rank reads."""
    def decorate(fn):
        sig = inspect.signature(fn)
        unknown = [n for n in (*names, *reads) if n not in sig.parameters]
        if unknown:
            raise TypeError(f"@locked on {fn.__qualname__}: no parameter {', '.join(unknown)}")

        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            bound = sig.bind(*args, **kwargs)
            bound.apply_defaults()
            with contextlib.ExitStack() as stack:
                folder = next((bound.arguments[n] for n in names if bound.arguments.get(n) is not None), None)
                if folder is not None and os.environ.get("RANK", "0") == "0":
                    stack.enter_context(writer_lock(Path(folder)))
                for name in reads:
                    if bound.arguments.get(name) is not None:
                        stack.enter_context(reader_lock(Path(os.fspath(bound.arguments[name]))))
                return fn(*args, **kwargs)

        return wrapper

    return decorate
