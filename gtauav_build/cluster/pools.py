"""Executors opened from a command's options: serially, a local pool of threads or processes, or a Dask
cluster (cluster/dask_executor.py, imported only when asked for). The interface they share is
cluster/executor.py, which imports neither: no module of this room imports back the one that imports it.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, ThreadPoolExecutor, wait
from contextlib import contextmanager
from typing import Iterator

from ..cores import default_workers
from ..errors import UsageError
from ..orphans import die_with_parent
from .executor import IN_FLIGHT_PER_SLOT, Executor, WorkerSetup, bounded_map


def _process_init(setup: WorkerSetup) -> None:
    die_with_parent()
    setup.apply()


class PoolExecutor(Executor):
    """A local pool of ``workers`` threads (GIL-releasing work: OpenCV, rasterio, numpy) or processes (spawned,
    set up by ``setup``, dying with this process)."""

    def __init__(self, workers: int, processes: bool = False, setup: WorkerSetup | None = None):
        self.slots = workers
        self.where = f"{workers} local {'processes' if processes else 'threads'}"
        if processes:
            # spawn, not fork: a forked child of a process with OpenMP / OpenCV threads can hang on their locks
            self.pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                            initializer=_process_init, initargs=(setup or WorkerSetup(),))
        else:
            self.pool = ThreadPoolExecutor(workers)

    def imap(self, fn, tasks, in_flight=None, label=str):
        """Run ``fn`` over ``tasks`` in the pool.

        Args:
            fn, tasks, in_flight, label: as :meth:`Executor.imap`.

        Yields:
            (index, result) as each finishes.
        """
        return bounded_map(lambda i, task: self.pool.submit(fn, task),
                           lambda futs: wait(futs, return_when=FIRST_COMPLETED).done, tasks,
                           in_flight or IN_FLIGHT_PER_SLOT * self.slots, label)

    def close(self) -> None:
        """Wait for the running tasks and end the pool."""
        self.pool.shutdown(wait=True, cancel_futures=True)


@contextmanager
def open_executor(dask: str | None = None, scheduler_file: str | None = None, workers: int | None = None,
                  processes: bool = False, setup: WorkerSetup | None = None,
                  dashboard: bool = False) -> Iterator[Executor]:
    """The executor a command's options ask for.

    Args:
        dask: ``local``, ``local:N`` (a cluster of N single-thread worker processes on this machine) or a
            scheduler's address (``tcp://HOST:8786``); None for no cluster.
        scheduler_file: a Dask scheduler file (``dask scheduler --scheduler-file``), instead of ``dask``.
        workers: without a cluster, the local pool's size (default one per core, at most 8; 1 runs serially).
        processes: a local pool of processes rather than threads.
        setup: how worker processes are set up.
        dashboard: start a local cluster's dashboard (on :8787).

    Yields:
        The Executor, closed (its local workers ended) on leaving.

    Raises:
        UsageError: both a scheduler and a scheduler file, a bad ``local:N``, or Dask not installed.
    """
    if dask or scheduler_file:
        try:
            from .dask_executor import DaskExecutor
        except ImportError as exc:
            raise UsageError("--dask needs dask.distributed, which is not installed: pip install 'gtauav[dask]'") \
                from exc
        executor: Executor = DaskExecutor.connect(dask, scheduler_file, setup or WorkerSetup(), dashboard)
    else:
        n = workers or default_workers()
        if n < 1:
            raise UsageError(f"--workers {n}: must be at least 1")
        executor = Executor() if n == 1 else PoolExecutor(n, processes, setup)
    try:
        yield executor
    finally:
        executor.close()
