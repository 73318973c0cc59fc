"""Run independent tasks here, on this machine's cores (joblib) or on a Dask cluster.

A task is ``fn(*args)`` for a module-level ``fn`` (it travels to other processes by name)
that depends on its arguments only, so every backend gives the same results; they come
back in task order. Each task runs BLAS on one thread: the products are small, and the
workers already fill the cores.

Workers: never more than the tasks, nor than the cores this process may run on
(:func:`available_cores`): ``n_jobs=1000`` on 2 cores starts 2 workers, as ``n_jobs=2``
does; one worker runs the tasks here, without a pool.
"""

from __future__ import annotations

import asyncio
import logging
import os
from collections.abc import Callable, Sequence

from threadpoolctl import threadpool_limits
from tqdm.auto import tqdm

__all__ = ["SCHEDULER_TIMEOUT", "SchedulerLost", "available_cores", "effective_workers", "run_tasks"]

SCHEDULER_TIMEOUT = 30  # s to reach the scheduler: an unreachable address fails with OSError


class SchedulerLost(RuntimeError):
    """The Dask scheduler went away (closed, killed, the network lost) while tasks ran:
    the results are incomplete.

    Attributes:
        address: the scheduler's address.
    """

    def __init__(self, address: str, reason: str = "") -> None:
        self.address = address
        super().__init__(f"the scheduler at {address} went away mid-run" + (f" ({reason})" if reason else ""))


def available_cores() -> int:
    """The cores this process may run on: ``os.process_cpu_count`` (Python 3.13), else
    the CPU affinity mask (Linux), else ``os.cpu_count``; at least 1."""
    count = getattr(os, "process_cpu_count", None)
    if count is not None:
        return max(1, count() or 1)
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def effective_workers(n_jobs: int | None, n_tasks: int, cores: int | None = None) -> int:
    """The workers a run of ``n_tasks`` tasks starts for ``n_jobs`` (None: every core):
    ``min(n_jobs, n_tasks, cores)``, at least 1.

    Args:
        n_jobs: the workers asked for, >= 1, or None for every core.
        n_tasks: the tasks to run.
        cores: the cores to count on (default :func:`available_cores`).

    Raises:
        ValueError: ``n_jobs`` below 1.
    """
    if n_jobs is not None and n_jobs < 1:
        raise ValueError(f"n_jobs must be >= 1 or None (every core), got {n_jobs}")
    cores = available_cores() if cores is None else cores
    wanted = cores if n_jobs is None else n_jobs
    return max(1, min(wanted, n_tasks, cores))


def _call(fn: Callable, args: tuple):
    with threadpool_limits(1):
        return fn(*args)


def _lost_errors() -> tuple[type[BaseException], ...]:
    """What a Dask client raises when its scheduler goes away: a cancelled future
    (``FutureCancelledError``, "scheduler-connection-lost"), a closed comm."""
    from concurrent.futures import CancelledError

    from distributed.comm.core import CommClosedError

    return (CancelledError, CommClosedError)


class _NoCancelledReconnect(logging.Filter):
    """Drop the client's tracebacks of its scheduler going away: its reconnection being
    cancelled (asyncio's CancelledError, logged when the client closes) and a heartbeat
    that found the connection closed (a CommClosedError or the stream's own error, logged
    when the scheduler dies between two heartbeats, which a loaded machine makes likely):
    :class:`SchedulerLost` says what happened. Every other record passes."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        if isinstance(exc, asyncio.CancelledError):
            return False
        from distributed.comm.core import CommClosedError

        closed = isinstance(exc, (CommClosedError, ConnectionError)) or type(exc).__name__ == "StreamClosedError"
        return not (closed and "heartbeat" in record.getMessage())


def _on_dask(fn: Callable, tasks: Sequence[tuple], scheduler: str, bar) -> list:
    from distributed import Client, as_completed

    quiet, log = _NoCancelledReconnect(), logging.getLogger("distributed.client")
    log.addFilter(quiet)
    try:
        with Client(scheduler, timeout=SCHEDULER_TIMEOUT) as client:  # OSError: cannot be reached
            try:
                futures = [client.submit(_call, fn, t, pure=False) for t in tasks]
                order = {f.key: i for i, f in enumerate(futures)}
                results: list = [None] * len(tasks)
                for fut in as_completed(futures):
                    results[order[fut.key]] = fut.result()
                    bar.update()
            except _lost_errors() as exc:
                raise SchedulerLost(scheduler, type(exc).__name__) from exc
    finally:
        log.removeFilter(quiet)
    return results


def run_tasks(
    fn: Callable, tasks: Sequence[tuple], n_jobs: int | None = None, scheduler: str | None = None,
    progress: bool = False, desc: str = "tasks",
) -> list:
    """``[fn(*t) for t in tasks]`` on Dask (``scheduler``: its address), joblib
    (:func:`effective_workers` of ``n_jobs``: None for every core) or here (one worker),
    with a progress bar on stderr.

    Raises:
        OSError: the scheduler cannot be reached within ``SCHEDULER_TIMEOUT`` seconds.
        SchedulerLost: the scheduler went away while the tasks ran.
        ValueError: ``n_jobs`` below 1.
        Exception: whatever a task raises, as it raised it.
    """
    workers = effective_workers(n_jobs, len(tasks))
    bar = tqdm(total=len(tasks), desc=desc, unit="task", disable=not progress, leave=False)
    try:
        if scheduler is not None:
            return _on_dask(fn, tasks, scheduler, bar)
        if workers == 1:
            results = []
            for t in tasks:
                results.append(_call(fn, t))
                bar.update()
            return results
        from joblib import Parallel, delayed

        results = []
        for r in Parallel(n_jobs=workers, return_as="generator")(delayed(_call)(fn, t) for t in tasks):
            results.append(r)
            bar.update()
        return results
    finally:
        bar.close()
