"""Batched updates: many estimators' frames at once, their solves served in batches.

``update_many(estimators, images, inputs)`` is ``[e.update(Y, u) for ...]`` with the same
results, but the solves of estimators that share a model run as one batch. An update is a
generator (:meth:`~estimators.core.base.Estimator.update_steps`) that yields the solves it
needs, one or a list of independent ones, and is sent their results; this module runs the
updates in rounds: each round takes every estimator's next solves and serves them.

A solve is a *solve request* (the batching protocol,
:class:`~estimators.core.base.BatchRequest`), an object with

- ``solve()``: the solve alone (what :func:`~estimators.core.base.drive` calls);
- ``batch_key()``: requests of one type with equal keys may run as one batch (None: never);
- ``solve_many(requests)`` (a classmethod): the results of like requests at once, an entry
  None where a request is left to its own ``solve()``.

Anything else an update yields is refused: a TypeError naming its type is raised inside
that update (``isinstance(request, BatchRequest)``, checked by its type as it arrives), and
:func:`update_many` raises it once the other estimators are updated.

A round's requests are grouped by ``(type, batch_key())``, each group cut into even
batches of :data:`MIN_BATCH` to :data:`MAX_BATCH` requests (the cuts do not depend on the
thread count, so neither do the results: the rounding of a batched sum can depend on the
batch a request is in), and each batch solved by its type's ``solve_many``; a batch that
fails numerically (ValueError, ArithmeticError, LinAlgError) is left to the requests' own
``solve()``, which reports what failed. The moment estimators' corrections
(:class:`~estimators.core.base.CorrectRequest`: their classes' stacked ``correct_many``)
and the IBE's fits (:class:`estimators.ibe.solver.SolveRequest`: one Gauss-Newton over the
batch) are served so; this module knows neither.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import numpy as np

from blur_env.threads import shared_pool, thread_count

from .base import BatchRequest, Estimator

__all__ = ["update_many", "MIN_BATCH", "MAX_BATCH"]

#: The fewest like requests worth a batch (one alone takes its own ``solve()``), and the
#: most in one (more only add memory traffic: the arrays outgrow the cache).
MIN_BATCH = 2
MAX_BATCH = 32


def update_many(estimators: Sequence[Estimator], images, inputs, *, threads: int | str = 1) -> list[np.ndarray]:
    """Update every estimator with its frame: ``[e.update(Y, u) for e, Y, u in ...]``.

    The estimators' solves are served in batches (module docstring); the results are
    each estimator's own ``update``'s.

    Args:
        estimators: the estimators (distinct objects).
        images: one frame per estimator, (H, W) each.
        inputs: one period's inputs per estimator, (N, axes) each.
        threads: threads the batches of a round run on (1: none; ``"auto"``: the cores at
            hand, at most 4). The results are the same for any count.

    Returns:
        Each estimator's a posteriori x(j, 0), as ``update`` returns it.

    Raises:
        ValueError, InvalidInputError: as ``update``, for the first estimator whose frame or
            inputs are bad (the message starts with its place, ``update_many: estimator i:``);
            the others are updated all the same. Also for ``threads`` not
            ``"auto"`` or an integer in [1, 64] (before any update).
        TypeError: likewise, for the first estimator whose update yields what is not a solve
            request (module docstring).
    """
    threads = thread_count("threads", threads)
    if not (len(estimators) == len(images) == len(inputs)):
        raise ValueError(f"update_many: {len(estimators)} estimators, {len(images)} images and "
                         f"{len(inputs)} inputs: one of each per estimator")
    if len({id(e) for e in estimators}) != len(estimators):
        raise ValueError("update_many: an estimator appears twice (each updates once per frame)")
    n = len(estimators)
    steps = [est.update_steps(Y, us) for est, Y, us in zip(estimators, images, inputs)]
    results: list = [None] * n
    pending: dict[int, object] = {}
    error: BaseException | None = None

    def advance(i: int, value=None, exc: BaseException | None = None) -> None:
        nonlocal error
        try:
            request = steps[i].throw(exc) if exc is not None else steps[i].send(value)
        except StopIteration as done:
            results[i] = done.value
        except (ValueError, TypeError) as bad:  # a bad frame: the rest go on, then it is raised
            if error is None:  # named by its place in the batch (the message names the field)
                try:
                    error = type(bad)(f"update_many: estimator {i}: {bad}")
                    error.__cause__ = bad
                except Exception:  # noqa: BLE001 (a class that takes other arguments: as it is)
                    error = bad
        else:
            refused = _refused(request)
            if refused is not None:  # raised inside its update, as a failed solve would be
                advance(i, exc=refused)
            else:
                pending[i] = request

    for i in range(n):
        advance(i)
    while pending:
        requests, pending = pending, {}
        # every solve of the round, keyed (estimator, position in its list or None)
        flat = {(i, None): r for i, r in requests.items() if not isinstance(r, list)}
        flat.update({(i, j): r for i, rs in requests.items() if isinstance(rs, list) for j, r in enumerate(rs)})
        fits = _solve_batched(flat, threads)
        for i, request in requests.items():
            keys = [(i, None)] if not isinstance(request, list) else [(i, j) for j in range(len(request))]
            try:  # in order, as drive() would: the first failure is raised inside the update
                got = [fits[k] if fits.get(k) is not None else flat[k].solve() for k in keys]
            except BaseException as exc:  # noqa: BLE001 (raised inside its update)
                advance(i, exc=exc)
                continue
            advance(i, got if isinstance(request, list) else got[0])
    if error is not None:
        raise error
    return results


def _refused(request) -> TypeError | None:
    """A TypeError naming what an update yielded that is not a solve request
    (:class:`~estimators.core.base.BatchRequest`, or a list of them); None when all are."""
    for r in request if isinstance(request, list) else [request]:
        if not _is_request_type(type(r)):
            return TypeError(
                f"an update yielded a {type(r).__qualname__}, not a solve request "
                f"(estimators.core.base.BatchRequest: solve(), batch_key() and solve_many())"
            )
    return None


@lru_cache(maxsize=256)
def _is_request_type(kind: type) -> bool:
    """Whether objects of type ``kind`` are solve requests: ``issubclass(kind, BatchRequest)``
    (the protocol's members are methods, so the class decides; the structural check is
    slow, about 10 us, and runs once per type)."""
    return issubclass(kind, BatchRequest)


def _batch_key(request: BatchRequest) -> tuple | None:
    """The group of a request: its type and its ``batch_key()`` (None: never batched)."""
    key = request.batch_key()
    return None if key is None else (type(request), key)


def _solve_batched(requests: dict, threads: int = 1) -> dict:
    """Results of the batchable requests, by key (the others are left to the caller). A
    group of like requests is cut into even batches of at most :data:`MAX_BATCH`, which run
    on ``threads`` threads (numpy's kernels release the GIL). The cuts do not depend on the
    thread count, so neither do the results (the rounding of a batched sum can depend on the
    batch a request is in)."""
    groups: dict[tuple, list] = {}
    for i, request in requests.items():
        key = _batch_key(request)
        if key is not None:
            groups.setdefault(key, []).append(i)
    jobs = []
    for group in groups.values():
        n = len(group)
        parts = -(-n // MAX_BATCH)
        cuts = [round(n * t / parts) for t in range(parts + 1)]
        jobs += [group[a:b] for a, b in zip(cuts, cuts[1:]) if b - a >= MIN_BATCH]

    def solve(idx: list) -> list:
        batch = [requests[i] for i in idx]
        try:
            return type(batch[0]).solve_many(batch)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError):
            return [None] * len(idx)  # their own solve() takes them, and reports what failed

    if threads > 1 and len(jobs) > 1:
        jobs.sort(key=len, reverse=True)  # the largest first, so that none is left to run alone
        solved = list(shared_pool(threads).map(solve, jobs))
    else:
        solved = [solve(idx) for idx in jobs]
    return {i: fit for idx, fits in zip(jobs, solved) for i, fit in zip(idx, fits) if fit is not None}
