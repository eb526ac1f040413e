"""One interface for running a command's jobs: serially, in a local pool, or on a Dask cluster.

Every executor maps a function over a list of tasks and yields (index, result)
as results arrive, with a bounded number of tasks in flight, and drops each
result's future as soon as it is handed over (a Dask worker that dies later
then owes nothing that was already collected). A task that raises stops the
run: what is still queued is cancelled, and the caller gets one TaskFailed
line naming the task and the worker's error.

Functions and tasks sent to processes or a cluster must be picklable:
module-level functions and plain data (paths, dataclasses), never an open file.
A worker opens what it reads from such a spec and keeps it (cluster/cache.py).
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Sequence

from ..errors import GtauavError, one_line

IN_FLIGHT_PER_SLOT = 2  # tasks queued per worker thread: enough to keep it busy, few enough to bound memory


class TaskFailed(GtauavError):
    """A task raised on a worker; the run stopped and committed nothing."""


@dataclass(frozen=True)
class WorkerSetup:
    """How a worker process is set up before its first task: the threads each library may start.

    A worker runs one task per thread, so its libraries get ``threads`` threads each (Dask's nanny pins only
    OpenMP, MKL and OpenBLAS; GDAL, OpenCV and torch start one thread per core otherwise, and N workers on N
    cores would run N x N threads).
    """

    threads: int = 1
    gdal_cache_mb: int = 64

    def apply(self) -> None:
        """Pin this process's libraries (idempotent); tiles/source.py opens rasters with GDAL_NUM_THREADS."""
        os.environ["GDAL_NUM_THREADS"] = str(self.threads)
        os.environ["GDAL_CACHEMAX"] = str(self.gdal_cache_mb)
        os.environ["GDAL_DISABLE_READDIR_ON_OPEN"] = "EMPTY_DIR"  # no directory listing per file opened
        for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
            os.environ[name] = str(self.threads)
        import cv2

        cv2.setNumThreads(self.threads)
        if "torch" in sys.modules:  # never imported for it: a tile worker has no use for torch
            sys.modules["torch"].set_num_threads(self.threads)


class Executor:
    """Runs tasks; ``slots`` is how many run at once."""

    slots: int = 1
    where: str = "this process"

    def imap(self, fn: Callable[[Any], Any], tasks: Sequence, in_flight: int | None = None,
             label: Callable[[Any], str] = str) -> Iterator[tuple[int, Any]]:
        """Run ``fn(task)`` for every task; yield (task index, result) as each finishes.

        Args:
            fn: a module-level function (picklable for processes and clusters).
            tasks: the tasks (picklable likewise).
            in_flight: the most tasks submitted and not yet collected (default 2 per slot).
            label: names a task in the error of one that fails.

        Yields:
            (index into ``tasks``, result), in completion order.

        Raises:
            TaskFailed: the first task that raised, with the worker's error in one line; the rest are cancelled.
        """
        for i, task in enumerate(tasks):
            try:
                result = fn(task)
            except Exception as exc:
                raise failed(task, exc, label) from exc
            yield i, result

    def close(self) -> None:
        """Release the executor's workers."""

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class SerialExecutor(Executor):
    """Runs each task here, in turn: the executor a command uses when none is asked for (work that has a
    faster way to run in this process, such as embedding without shards, takes it)."""


SERIAL = SerialExecutor()  # holds nothing: one is enough


def runs_here(executor, doing: str) -> bool:
    """Whether ``executor`` is a SerialExecutor (the work has its own way to run in this process) rather than
    another Executor; anything else is a TypeError that names SERIAL (None meant "here" before #38).

    Args:
        executor: what the caller was given.
        doing: the work, as the error says it ("embed", "tile").
    """
    if not isinstance(executor, Executor):
        raise TypeError(f"executor: {executor!r} is no Executor; give cluster.executor.SERIAL to {doing} here")
    return isinstance(executor, SerialExecutor)


def failed(task, exc: BaseException, label: Callable[[Any], str] = str) -> TaskFailed:
    """The one-line error of a task that raised.

    Args:
        task: the task.
        exc: what it raised (a gtauav error keeps its own message; any other is named by its type).
        label: names the task.

    Returns:
        The TaskFailed to raise.
    """
    what = one_line(exc) if isinstance(exc, GtauavError) else f"{type(exc).__name__}: {one_line(exc)}"
    return TaskFailed(f"{label(task)}: {what}")


def bounded_map(submit: Callable[[int, Any], Any], wait_first: Callable[[list], Any], tasks: Sequence, limit: int,
                label: Callable[[Any], str], release: Callable[[Any], None] = lambda fut: None,
                cancel: Callable[[list], None] = lambda futs: [f.cancel() for f in futs]) -> Iterator[tuple[int, Any]]:
    """The loop of every pool: at most ``limit`` futures in flight, results yielded as they finish.

    Args:
        submit: (index, task) -> a future.
        wait_first: futures -> those of them that are done (at least one).
        tasks: the tasks.
        limit: the most futures submitted and not yet collected.
        label: names a task in the error of one that fails.
        release: called on each future once its result is collected (a cluster lets go of it).
        cancel: called on the futures still running when the loop ends early.

    Yields:
        (index, result) as each finishes.

    Raises:
        TaskFailed: the first task that raised.
    """
    todo = iter(enumerate(tasks))
    running: dict = {}
    try:
        while True:
            for i, task in todo:
                running[submit(i, task)] = i
                if len(running) >= limit:
                    break
            if not running:
                return
            for fut in wait_first(list(running)):
                i = running.pop(fut)
                if fut.exception() is not None:
                    raise failed(tasks[i], fut.exception(), label) from fut.exception()
                result = fut.result()
                release(fut)
                yield i, result
    finally:
        if running:
            cancel(list(running))
