"""Run independent tasks here, on this machine's cores (joblib) or on a Dask cluster.

A task is ``fn(*args)`` for a module-level ``fn`` (it travels to other processes by name)
that depends on its arguments only, so every backend gives the same results; they come
back in task order. Each task runs BLAS on one thread: the products are small, and the
workers already fill the cores.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from threadpoolctl import threadpool_limits
from tqdm.auto import tqdm

__all__ = ["SCHEDULER_TIMEOUT", "run_tasks"]

SCHEDULER_TIMEOUT = 30  # s to reach the scheduler: an unreachable address fails with OSError


def _call(fn: Callable, args: tuple):
    with threadpool_limits(1):
        return fn(*args)


def run_tasks(
    fn: Callable, tasks: Sequence[tuple], n_jobs: int | None = None, scheduler: str | None = None,
    progress: bool = False, desc: str = "tasks",
) -> list:
    """``[fn(*t) for t in tasks]`` on Dask (``scheduler``: its address), joblib (``n_jobs``
    workers, None: every core) or here (``n_jobs=1``), with a progress bar on stderr.

    Raises:
        OSError: the scheduler cannot be reached within ``SCHEDULER_TIMEOUT`` seconds.
        Whatever a task raises.
    """
    bar = tqdm(total=len(tasks), desc=desc, unit="task", disable=not progress, leave=False)
    try:
        if scheduler is not None:
            from distributed import Client, as_completed

            with Client(scheduler, timeout=SCHEDULER_TIMEOUT) as client:
                futures = [client.submit(_call, fn, t, pure=False) for t in tasks]
                order = {f.key: i for i, f in enumerate(futures)}
                results: list = [None] * len(tasks)
                for fut in as_completed(futures):
                    results[order[fut.key]] = fut.result()
                    bar.update()
            return results
        if n_jobs == 1:
            results = []
            for t in tasks:
                results.append(_call(fn, t))
                bar.update()
            return results
        from joblib import Parallel, delayed

        results = []
        for r in Parallel(n_jobs=n_jobs or -1, return_as="generator")(delayed(_call)(fn, t) for t in tasks):
            results.append(r)
            bar.update()
        return results
    finally:
        bar.close()
