"""The Dask executor: tasks on a dask.distributed cluster, local or remote (docs/scale-out.md).

Imported only when --dask (or --dask-scheduler-file, or GTAUAV_DASK) is given;
nothing else in gtauav needs Dask. A local cluster is N worker processes of
one thread each: every task this toolkit sends holds the GIL for part of its
time, and one thread per process is what the libraries were pinned for.
"""

from __future__ import annotations

import json
import logging
import uuid
from pathlib import Path

import dask
import distributed

from ..cores import default_workers
from ..errors import UsageError, one_line
from ..log import get_logger
from .executor import IN_FLIGHT_PER_SLOT, Executor, WorkerSetup, bounded_map

log = get_logger("dask")
CONNECT_TIMEOUT = "30s"


class GtauavWorkerSetup(distributed.WorkerPlugin):
    """Pins each worker's library threads before its first task (WorkerSetup.apply)."""

    name = "gtauav-worker-setup"

    def __init__(self, config: WorkerSetup):
        self.config = config

    def setup(self, worker) -> None:
        """Called by Dask on every worker, now and as workers join."""
        self.config.apply()


def local_worker_environ() -> dict:
    """The environment a local cluster's nannies give their workers: Dask's own, less MALLOC_TRIM_THRESHOLD_.

    Dask sets it to 64 KiB so that workers hand freed memory back at once; every numpy array past that size
    is then mapped and unmapped anew, and rendering ran 30% slower in a worker than in a plain process
    (benchmarks/bench_scale_out.py: 20.5 s against 15.9 s for 1,000 views). Our tasks free their arrays as
    they end, so glibc's own adaptive threshold serves them better.
    """
    env = dict(dask.config.get("distributed.nanny.pre-spawn-environ", {}))
    env.pop("MALLOC_TRIM_THRESHOLD_", None)
    return env


def parse_local(spec: str) -> int | None:
    """N of ``local:N`` (None for ``local``: one worker per core, at most 8); raise UsageError on anything else."""
    if spec == "local":
        return None
    count = spec.removeprefix("local:")
    if not count.isdigit() or int(count) < 1:
        raise UsageError(f"--dask {spec!r}: write local, local:N (N >= 1 workers) or a scheduler address such as "
                         "tcp://HOST:8786")
    return int(count)


def scheduler_address(path: str) -> str:
    """The address in a scheduler file (`dask scheduler --scheduler-file`: JSON with "address"); a UsageError
    for a file that is missing, not a regular file, too large or not such JSON."""
    p = Path(path)
    if not p.exists():
        raise UsageError(f"--dask-scheduler-file {p}: no such file; start the scheduler with `dask scheduler "
                         f"--scheduler-file {p}` first (it writes the file), or check the path")
    if not p.is_file() or p.stat().st_size > 1 << 20:
        raise UsageError(f"--dask-scheduler-file {p}: not a scheduler file (a regular JSON file of a few hundred bytes)")
    try:
        info = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UsageError(f"--dask-scheduler-file {p}: not JSON ({exc}); give the file `dask scheduler "
                         "--scheduler-file` wrote") from None
    if not isinstance(info, dict) or not isinstance(info.get("address"), str) or "://" not in info["address"]:
        raise UsageError(f"--dask-scheduler-file {p}: holds no scheduler address (\"address\": \"tcp://...\"); "
                         "give the file `dask scheduler --scheduler-file` wrote")
    return info["address"]


class DaskExecutor(Executor):
    """Runs tasks on a dask.distributed Client (see Executor.imap)."""

    def __init__(self, client, cluster=None):
        self.client, self.cluster = client, cluster
        self.slots = max(1, sum(client.nthreads().values()))
        self.where = f"Dask ({len(client.nthreads())} workers, {self.slots} threads at {client.scheduler.address})"

    @classmethod
    def connect(cls, spec: str | None, scheduler_file: str | None, setup: WorkerSetup,
                dashboard: bool = False) -> "DaskExecutor":
        """Start a local cluster or connect to a scheduler, and set up its workers.

        Args:
            spec: ``local``, ``local:N`` or a scheduler address.
            scheduler_file: a scheduler file, instead of ``spec``.
            setup: the WorkerSetup every worker applies.
            dashboard: serve a local cluster's dashboard on :8787.

        Returns:
            The DaskExecutor.

        Raises:
            UsageError: both given, a bad ``local:N``, no scheduler at the address, or Dask not installed.
        """
        if spec and scheduler_file:
            raise UsageError("give --dask or --dask-scheduler-file, not both")
        cluster = None
        try:
            if scheduler_file:  # read here: distributed would wait without end for a missing file to appear
                client = distributed.Client(scheduler_address(scheduler_file), timeout=CONNECT_TIMEOUT)
            elif spec.startswith("local"):
                n = parse_local(spec) or default_workers()
                with dask.config.set({"distributed.nanny.pre-spawn-environ": local_worker_environ()}):
                    cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                                       dashboard_address=":8787" if dashboard else None,
                                                       silence_logs=logging.CRITICAL)
                client = distributed.Client(cluster)
            else:
                client = distributed.Client(spec, timeout=CONNECT_TIMEOUT)
        except OSError as exc:  # no scheduler there (TimeoutError is an OSError)
            if cluster is not None:
                cluster.close()
            where = f"--dask-scheduler-file {scheduler_file}" if scheduler_file else f"--dask {spec}"
            raise UsageError(f"{where}: no Dask scheduler answered within {CONNECT_TIMEOUT} ({one_line(exc, 160)}); "
                             "start one with `dask scheduler`, or use --dask local:N") from None
        client.register_plugin(GtauavWorkerSetup(setup))
        executor = cls(client, cluster)
        log.info(f"running on {executor.where}" + (f"; dashboard {client.dashboard_link}" if dashboard else ""))
        return executor

    def imap(self, fn, tasks, in_flight=None, label=str):
        """Run ``fn`` over ``tasks`` on the cluster.

        Args:
            fn, tasks, in_flight, label: as :meth:`Executor.imap`.

        Yields:
            (index, result) as each finishes.
        """
        token = uuid.uuid4().hex[:8]
        name = getattr(fn, "__name__", "task")
        return bounded_map(
            lambda i, task: self.client.submit(fn, task, key=f"{name}-{i}-{token}", pure=False),
            lambda futs: distributed.wait(futs, return_when="FIRST_COMPLETED").done, tasks,
            in_flight or IN_FLIGHT_PER_SLOT * self.slots, label,
            release=lambda fut: fut.release(),  # collected: a worker lost from now on owes nothing for it
            cancel=self.client.cancel)

    def close(self) -> None:
        """Disconnect; a local cluster's workers are ended."""
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()
