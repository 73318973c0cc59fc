"""Worker threads shared by the process, for batched work that numpy runs outside the GIL.

The batched env renders and draws a step's frames on them
(:class:`~blur_env.vector.TipTiltMirrorVectorEnv`'s ``capture_threads``), and the batched
estimator wrapper solves its envs' fits on them (``solve_threads``). A pool of each size is
made on first use and shared by every batch in the process; a forked child forgets its
parent's pools (their threads do not exist there) and makes its own.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

from .errors import InvalidInputError
from .validation import integer

__all__ = ["AUTO_MAX_THREADS", "available_cores", "shared_pool", "thread_count"]

#: The most threads ``"auto"`` takes: beyond a few, the GIL held between numpy's kernels wins.
AUTO_MAX_THREADS = 4
MAX_THREADS = 64

_POOLS: dict[int, ThreadPoolExecutor] = {}
_POOLS_LOCK = threading.Lock()


def available_cores() -> int:
    """The cores this process may run on (its affinity where the OS tells it)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on Linux
        return os.cpu_count() or 1


def thread_count(name: str, value: int | str) -> int:
    """``value`` as a thread count: ``"auto"`` is the cores at hand, at most
    :data:`AUTO_MAX_THREADS`; an integer is taken as it is (1: no threads).

    Raises:
        InvalidInputError: ``value`` is neither ``"auto"`` nor an integer (the error names ``name``).
        ValueError: an integer below 1 or above 64.
    """
    if isinstance(value, str) and value == "auto":
        return min(AUTO_MAX_THREADS, available_cores())
    if isinstance(value, (str, bytes)):
        raise InvalidInputError(f"{name} must be 'auto' or an integer >= 1, got {value!r}")
    return integer(name, value, 1, MAX_THREADS)


def _forget_pools() -> None:
    """In a forked child: the parent's pools have no threads there (work sent to them would
    wait forever), and their lock may have been held."""
    global _POOLS_LOCK
    _POOLS.clear()
    _POOLS_LOCK = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pools)


def shared_pool(threads: int) -> ThreadPoolExecutor:
    """The process's pool of ``threads`` workers (made on first use)."""
    with _POOLS_LOCK:
        pool = _POOLS.get(threads)
        if pool is None:
            pool = _POOLS[threads] = ThreadPoolExecutor(threads, thread_name_prefix="blur-env")
        return pool
