"""Where the batches run: this process, a local pool of processes, or an existing Dask cluster.

A batch is plain data in, a list of rows out (`run_task`): it reads no files and writes nothing, so any
executor can run it anywhere the package is installed, and the client alone writes the parts. Each executor
yields (task, rows) as batches finish, in any order; every task yields once. On Dask, a batch whose worker
was lost is run again by the scheduler (up to its `allowed-failures`); its future completes once, so it is
never counted twice.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Any

from .spec import SweepSpec

CLUSTER_HINT = "the cluster extra is not installed: pip install -e '.[cluster]' (dask[distributed], dask-jobqueue)"


class ClusterError(RuntimeError):
    """The Dask cluster cannot be used (the extra is missing, the scheduler does not answer, a batch failed)."""


@dataclass(frozen=True)
class BatchTask:
    spec: SweepSpec
    batch: int
    start: int
    stop: int
    engine: str  # "batch" or "trial"
    log_dir: str = ""  # --engine trial: keep the logs there


def run_task(task: BatchTask) -> list[dict[str, Any]]:
    """One batch: its conditions through the chosen engine; rows with the condition index and axis values."""
    from . import design, engine

    conds = design.conditions(task.spec, task.start, task.stop)
    items = [(c.protocol, c.trial) for c in conds]
    if task.engine == "trial":
        from pathlib import Path

        out = engine.run_trials(items, log_dir=Path(task.log_dir) if task.log_dir else None)
    else:
        out = engine.run_batch(items)
    return [{"condition": c.index, **c.values, **row, "seed": c.trial.seed} for c, row in zip(conds, out.rows,
                                                                                              strict=True)]  # fmt: skip


def _worker_init(parent_pid: int) -> None:
    from runner.lab.interrupt import die_with_parent, ignore_in_worker

    die_with_parent(parent_pid)  # it ignores SIGTERM: without this a SIGKILLed sweep's workers would linger
    ignore_in_worker()  # the parent decides what Ctrl-C means; a worker must not die half way through a batch


def local_pool(workers: int) -> ProcessPoolExecutor:
    """`workers` processes of this machine that ignore SIGINT/SIGTERM and die with this one. Forked on Linux:
    a worker starts with the parent's imports (the engine's), where forkserver (Python 3.14's default) or
    spawn import them again in each worker (3 to 4 s more for a sweep on 2 cores)."""
    ctx = mp.get_context("fork" if sys.platform.startswith("linux") else None)
    return ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init, initargs=(os.getpid(),))


class InlineExecutor:
    """Every batch in this process, one after the other (--workers 1)."""

    description = "inline"
    workers = 1
    local_jobs = 1  # the processes of this machine the report may draw in

    def __init__(self, fn: Callable[[BatchTask], Any] = run_task) -> None:
        self.fn = fn

    def run(self, tasks: Sequence[BatchTask]) -> Iterator[tuple[BatchTask, Any]]:
        for task in tasks:
            yield task, self.fn(task)

    def close(self, *, kill: bool = False) -> None:
        pass


class LocalExecutor:
    """A pool of `workers` processes on this machine (`local_pool`; the client stops them)."""

    def __init__(self, workers: int, fn: Callable[[BatchTask], Any] = run_task) -> None:
        self.workers = self.local_jobs = workers
        self.description = f"local pool of {workers} processes"
        self.fn = fn
        self.pool = local_pool(workers)
        self.started: Callable[[], None] = lambda: None  # called once the workers are forked (the first submit)

    def run(self, tasks: Sequence[BatchTask]) -> Iterator[tuple[BatchTask, Any]]:
        pending: dict[Future, BatchTask] = {}
        queue = list(tasks)
        started = False
        while queue or pending:
            while queue and len(pending) < 2 * self.workers:  # a short queue: Ctrl-C loses little
                task = queue.pop(0)
                pending[self.pool.submit(self.fn, task)] = task
            if not started:
                started = True
                self.started()
            done, _ = wait(list(pending), timeout=0.2, return_when=FIRST_COMPLETED)
            for fut in done:
                yield pending.pop(fut), fut.result()

    def close(self, *, kill: bool = False) -> None:
        if kill:
            for child in mp.active_children():  # this executor's workers (the sweep has no other children)
                child.kill()
        self.pool.shutdown(wait=not kill, cancel_futures=True)


def _distributed():
    try:
        import distributed
    except ImportError:
        raise ClusterError(CLUSTER_HINT) from None
    return distributed


def require_cluster_extra() -> None:
    """ClusterError with the install hint when dask.distributed is not installed."""
    _distributed()


def connect(address: str, *, timeout_s: float = 10.0):
    """A Dask `Client` of the scheduler at `address` (tcp://HOST:PORT); ClusterError if it does not answer."""
    distributed = _distributed()
    try:
        return distributed.Client(address, timeout=timeout_s, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise ClusterError(f"cannot reach the Dask scheduler at {address}: {exc}") from None


class DaskExecutor:
    """The batches on an existing Dask distributed cluster (`client.map`, `as_completed`)."""

    def __init__(self, address: str, fn: Callable[[BatchTask], Any] = run_task, *, retries: int = 2) -> None:
        self.address = address
        self.client = connect(address)
        self.fn = fn
        self.retries = retries  # a batch that raised is tried again; a lost worker's batch is the scheduler's
        info = self.client.scheduler_info()
        self.workers = sum(w.get("nthreads", 1) for w in info.get("workers", {}).values())
        self.description = f"Dask scheduler {address} ({len(info.get('workers', {}))} workers, {self.workers} threads)"
        self.local_jobs = default_workers()  # the cluster runs the batches; this machine's cores draw the report
        self._futures: list[Any] = []

    def run(self, tasks: Sequence[BatchTask]) -> Iterator[tuple[BatchTask, Any]]:
        distributed = _distributed()
        keys = [f"valve-sweep-{t.spec.sha256()[:12]}-{t.engine}-{t.batch:05d}-{os.getpid()}" for t in tasks]
        futures = self.client.map(self.fn, list(tasks), key=keys, pure=False, retries=self.retries)
        self._futures = futures
        by_key = {f.key: t for f, t in zip(futures, tasks, strict=True)}
        for fut in distributed.as_completed(futures, loop=self.client.loop):
            try:
                rows = fut.result()
            except Exception as exc:
                raise ClusterError(f"batch {by_key[fut.key].batch} failed on the cluster: {type(exc).__name__}: "
                                   f"{exc}") from None  # fmt: skip
            yield by_key[fut.key], rows
            fut.release()

    def close(self, *, kill: bool = False) -> None:
        with contextlib.suppress(Exception):
            if self._futures:
                self.client.cancel(self._futures)
        with contextlib.suppress(Exception):
            self.client.close()


def default_workers() -> int:
    return max(1, os.cpu_count() or 1)


def make_executor(*, workers: int | None, scheduler: str | None, fn: Callable[[BatchTask], Any] = run_task):
    if scheduler:
        return DaskExecutor(scheduler, fn)
    n = default_workers() if workers is None else workers
    return InlineExecutor(fn) if n <= 1 else LocalExecutor(n, fn)
