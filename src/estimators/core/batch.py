"""Batched updates: many estimators' frames at once, the IBE's Gauss-Newton across envs.

``update_many(estimators, images, inputs)`` is ``[e.update(Y, u) for ...]`` with the same
results, but the corrections of estimators that share a model run as one batch: MBE1's
and the moment EKF's as stacked arrays (their classes' ``_correct_many``: the
frames' moments and noise, the gain or filterpy's update equations), and the IBE's fits
(the tracked fit of each frame, the start-up's candidate fits, a contest's two-frame fits)
as vectorized Gauss-Newton solves, :class:`BatchGaussNewton`, in rounds: each round takes every
estimator's next solve, and solves of one kind (window length, coarse or not) run as one
batch: the streaks and Jacobians of all envs rendered together, the normal equations ``H = J^T W J + Lambda``,
``g = J^T W r - Lambda (z - zbar)`` formed and solved as stacked arrays, the line search
run in rounds over the envs still searching (a round's batches on ``threads`` threads).
It makes the per-env solver's decisions
(:class:`estimators.ibe.estimator._GaussNewton`: the state-only step far from the minimum, steps
taken as they are, backtracking, chord steps, the stopping rules) env by env with masks,
so each env's fit is the per-env fit up to rounding. A fit the batch does not cover (gross
outliers to drop under Huber's loss, a singular system) is solved by the per-env solver.

Everything else an update does (frame checks, candidates, contests, covariances) is each
estimator's own code: :meth:`~estimators.core.base.Estimator._update_steps` yields the solves
it needs (one, or a list of independent ones) and this module serves them.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from blur_env.noise import pixel_variance
from blur_env.rendering import render
from blur_env.threads import shared_pool, thread_count

from ..ibe.estimator import (
    _BACKTRACKS,
    _NEAR,
    _TRIAL_JACOBIAN,
    _TRUSTED,
    _TRUSTED_SHIFT,
    _TURN_BACK_ALPHA,
    _TURN_BACK_COS,
    HUBER_REJECT,
    HUBER_REJECT_MAX,
    _Fit,
    _SolveRequest,
)
from .base import Estimator, _CorrectRequest
from .streak import FAR_OFF_SENSOR, window_affine

__all__ = ["update_many", "BatchGaussNewton"]

#: Frames rendered per call: a few share a call's overhead; more make temporaries of over a
#: megabyte, which the allocator maps afresh (page faults) and which spill out of the cache
#: (measured at 256 envs: 4 gives about 1.2x the wrapper's rate of 8).
RENDER_CHUNK = 4
#: The fewest tracked fits of one model worth a batch (one alone takes the per-env solver),
#: and the most in one (more only add memory traffic: the arrays outgrow the cache).
MIN_BATCH = 2
MAX_BATCH = 32


def update_many(estimators: Sequence[Estimator], images, inputs, *, threads: int | str = 1) -> list[np.ndarray]:
    """Update every estimator with its frame: ``[e.update(Y, u) for e, Y, u in ...]``.

    The IBEs' fits are solved together (module docstring); other estimators run as in
    :meth:`~estimators.core.base.Estimator.update`.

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
    """
    threads = thread_count("threads", threads)
    if not (len(estimators) == len(images) == len(inputs)):
        raise ValueError(f"update_many: {len(estimators)} estimators, {len(images)} images and "
                         f"{len(inputs)} inputs: one of each per estimator")
    if len({id(e) for e in estimators}) != len(estimators):
        raise ValueError("update_many: an estimator appears twice (each updates once per frame)")
    n = len(estimators)
    steps = [est._update_steps(Y, us) for est, Y, us in zip(estimators, images, inputs)]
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


def _batch_key(request) -> tuple | None:
    """Requests with equal keys share a model and a kind of solve and can run as one batch
    (None: never)."""
    if isinstance(request, _CorrectRequest):  # a moment estimator's correction
        model = request.est._batch_fingerprint()
        return None if model is None else ("correct",) + model
    if not isinstance(request, _SolveRequest):
        return None
    est = request.est
    bg = est._bg
    return (id(est.camera), est.timing.tf, est.nx, est.nb, est.weighting, est.loss, est.huber_delta,
            est.max_iter, est.xtol, est.ftol, est.stat_tol, est._var_floor,
            None if bg is None else (bg.shape, bg.nbx, bg.nby), len(request.window), bool(request.coarse))


def _solve_batched(requests: dict, threads: int = 1) -> dict:
    """Fits of the batchable requests, by key (the others are left to the caller). A group
    of like solves is cut into even batches of at most :data:`MAX_BATCH`, which run on
    ``threads`` threads (numpy's kernels release the GIL). The cuts do not depend on the
    thread count, so neither do the fits (the rounding of a batched sum can depend on the
    batch an env is in)."""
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
            if isinstance(batch[0], _CorrectRequest):
                return type(batch[0].est)._correct_many(batch)
            return BatchGaussNewton(batch).run()
        except (ValueError, ArithmeticError, np.linalg.LinAlgError):
            return [None] * len(idx)  # the per-env solver takes them, and reports what failed

    if threads > 1 and len(jobs) > 1:
        jobs.sort(key=len, reverse=True)  # the largest first, so that none is left to run alone
        solved = list(shared_pool(threads).map(solve, jobs))
    else:
        solved = [solve(idx) for idx in jobs]
    return {i: fit for idx, fits in zip(jobs, solved) for i, fit in zip(idx, fits) if fit is not None}


class BatchGaussNewton:
    """The per-env Gauss-Newton (:class:`estimators.ibe.estimator._GaussNewton`) of B fits, vectorized
    over the envs (module docstring): windows of K frames each (the same K and ``coarse``
    for all), each env with its own prior (or none) and start.

    Arrays carry a leading env axis: frames ``Y`` (B, K, H, W), the affine exposed outputs
    ``M`` (B, K, Ne, axes, nx) and ``c_out`` (B, K, Ne, axes), the iterate ``z = [theta, c]``,
    residuals and weights (B, K, H, W), Jacobians ``J`` (B, K, nx, H, W), systems
    ``H`` (B, nz, nz).
    """

    def __init__(self, requests: Sequence[_SolveRequest]):
        est = requests[0].est
        self.camera, self.tf = est.camera, est.timing.tf
        self.nx, self.nb, self.bg = est.nx, est.nb, est._bg
        self.loss, self.delta, self.weighting = est.loss, est.huber_delta, est.weighting
        self.max_iter, self.xtol, self.ftol, self.stat_tol = est.max_iter, est.xtol, est.ftol, est.stat_tol
        self.coarse = bool(requests[0].coarse)
        self.shift_ok = _TRUSTED_SHIFT * float(np.min(self.camera.kernel.std))
        self.B = B = len(requests)
        nz = self.nx + self.nb
        frames = np.stack([np.stack([e.Y for e in r.window]) for r in requests])
        self.valid = est._valid(frames)
        self.Y = np.where(self.valid, frames, 0.0)
        affine = [window_affine(r.est.lifted, np.stack([e.us for e in r.window])) for r in requests]
        self.M = np.stack([m for m, _ in affine])  # (B, K, Ne, axes, nx)
        self.c_out = np.stack([c for _, c in affine])
        self.T = self.M if self.M.shape[3] == 2 else np.concatenate([self.M, np.zeros_like(self.M)], axis=3)
        self.zbar = np.stack([np.zeros(nz) if r.zbar is None else np.asarray(r.zbar, float) for r in requests])
        self.info = np.stack([np.zeros((nz, nz)) if r.info is None else np.asarray(r.info, float) for r in requests])
        # a prior on the state (not only on the background): the solve builds the joint
        # system at once (the per-env solver's "tracked")
        self.tracked = np.any(self.info[:, : self.nx, : self.nx] != 0, axis=(1, 2))
        self.theta = np.stack([np.asarray(r.theta0, dtype=float) for r in requests])
        self.c = np.stack([np.asarray(r.c0, dtype=float) for r in requests]) if self.nb else np.zeros((B, 0))
        self.n_valid = self.valid.reshape(B, -1).sum(axis=1)
        self.expected = 0.5 * np.maximum(self.n_valid, 1.0)
        self.w_uniform = 1.0 / max(est.noise_std() ** 2, est._var_floor)
        self._variance = lambda pred: pixel_variance(
            pred, read_noise=self.camera.read_noise, gain=self.camera.gain, bits=self.camera.bits,
            floor=est._var_floor)

    # the problem's pieces, for envs ``e`` ------------------------------------------------------
    def outputs(self, e, theta) -> np.ndarray:
        """The exposed outputs (n, K, Ne, axes) of ``theta``."""
        return np.einsum("bkian,bn->bkia", self.M[e], theta) + self.c_out[e]

    def evaluate(self, e, theta, c, jacobian: bool):
        """Residuals (n, K, H, W), predictions and, with ``jacobian``, J (n, K, nx, H, W)."""
        cam = self.camera
        H, W = cam.shape
        pos = np.clip(cam.positions(self.outputs(e, theta)), -FAR_OFF_SENSOR, max(H, W) + FAR_OFF_SENSOR)
        n, K = len(e), self.M.shape[1]
        pred = np.empty((n, K, H, W))
        J = np.empty((n, K, self.nx, H, W)) if jacobian else None
        chunk = max(1, RENDER_CHUNK // K)  # frames whose temporaries stay in the cache
        for lo in range(0, n, chunk):
            sl = slice(lo, lo + chunk)
            if jacobian:
                pred[sl], J[sl] = render(pos[sl], cam.kernel, cam.shape, self.tf, tangents=self.T[e[sl]],
                                         mode=cam.mode, tol=1e-9)
            else:
                pred[sl] = render(pos[sl], cam.kernel, cam.shape, self.tf, mode=cam.mode, tol=1e-9)
        pred += cam.baseline
        if self.nb:
            C = c.reshape(n, self.bg.nby, self.bg.nbx)
            pred += (self.bg.By @ C @ self.bg._BxT)[:, None]
        r = np.where(self.valid[e], self.Y[e] - pred, 0.0)
        return r, pred, J

    def base_weights(self, e, pred):
        w = np.full(pred.shape, self.w_uniform) if self.weighting == "uniform" else 1.0 / self._variance(pred)
        return np.where(self.valid[e], w, 0.0)

    def irls_weights(self, r, wb):
        if self.loss != "huber":
            return wb
        z = np.abs(r) * np.sqrt(wb)
        return wb * np.where(z > self.delta, self.delta / np.maximum(z, 1e-300), 1.0)

    def data_cost(self, r, wb) -> np.ndarray:
        n = len(r)
        if self.loss == "huber":
            z = np.abs(r) * np.sqrt(wb)
            d = self.delta
            return np.where(z <= d, 0.5 * z * z, d * z - 0.5 * d * d).reshape(n, -1).sum(axis=1)
        return 0.5 * (wb * r * r).reshape(n, -1).sum(axis=1)

    def prior_cost(self, e, theta, c) -> np.ndarray:
        d = np.concatenate([theta, c], axis=1) - self.zbar[e]
        return 0.5 * np.einsum("bi,bij,bj->b", d, self.info[e], d)

    def normal_equations(self, e, r, w, J, theta, c, joint: bool):
        """``H = J_z^T W J_z + Lambda``, ``g = J_z^T W r - Lambda (z - zbar)`` (joint), or
        theta's block alone (c held); the K frames' pixels together."""
        n, nx, nb = len(e), self.nx, self.nb
        Jm = np.moveaxis(J, 2, 1).reshape(n, nx, -1)
        Jw = Jm * w.reshape(n, 1, -1)
        Hxx = Jw @ np.swapaxes(Jm, 1, 2)
        gx = np.einsum("bip,bp->bi", Jw, r.reshape(n, -1))
        if nb and joint:
            both = self.bg.project(np.concatenate([(J * w[:, :, None]).sum(axis=1), (w * r).sum(axis=1)[:, None]],
                                                  axis=1))  # (n, nx + 1, nb)
            Hxc, gc = both[:, :nx], both[:, nx]
            Hcc = self._gram(w.sum(axis=1))
            H = np.concatenate([np.concatenate([Hxx, Hxc], axis=2),
                                np.concatenate([np.swapaxes(Hxc, 1, 2), Hcc], axis=2)], axis=1)
            g = np.concatenate([gx, gc], axis=1)
        else:
            H, g = Hxx, gx
        k = g.shape[1]
        info = self.info[e]
        H = H + info[:, :k, :k]
        dz = np.concatenate([theta, c], axis=1) - self.zbar[e]
        g = g - np.einsum("bij,bj->bi", info, dz)[:, :k]
        return H, g

    def _gram(self, w) -> np.ndarray:
        """``Phi^T diag(w) Phi`` per env (n, nb, nb) for weights (n, H, W)."""
        bg = self.bg
        if bg.nby == 1:
            return bg.row_grams(w.sum(axis=1) if w.shape[1] > 1 else w[:, 0])
        return np.stack([bg.gram(wi) for wi in w])

    def _step(self, H, g, k: int):
        """Steps of the first k unknowns (zero padded to nz) and ``m^2 = d^T H d``."""
        n, nz = len(g), self.nx + self.nb
        Hk, gk = H[:, :k, :k], g[:, :k]
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            D = np.sqrt(np.einsum("bii->bi", Hk))
            D = np.where(D == 0, 1.0, D)
            Hs = Hk / (D[:, :, None] * D[:, None, :])
            step = np.linalg.solve(Hs, (gk / D)[..., None])[..., 0] / D
            m2 = np.einsum("bi,bij,bj->b", step, Hk, step)
        bad = ~(np.isfinite(step).all(axis=1) & np.isfinite(m2))
        step[bad], m2[bad] = 0.0, 0.0
        out = np.zeros((n, nz))
        out[:, :k] = step
        return out, m2

    # the descent ---------------------------------------------------------------------------
    def run(self) -> list[_Fit | None]:
        """Descend every env; returns its fit (None: left to the per-env solver)."""
        B, nx, nb = self.B, self.nx, self.nb
        nz = nx + nb
        every = np.arange(B)
        r, pred, J = self.evaluate(every, self.theta, self.c, True)
        wb = self.base_weights(every, pred)
        w = self.irls_weights(r, wb)
        dcost = self.data_cost(r, wb)
        cost = dcost + self.prior_cost(every, self.theta, self.c)
        theta, c = self.theta.copy(), self.c.copy()
        hessian = np.zeros((B, nz, nz))
        prev = np.zeros((B, nz))
        has_prev = np.zeros(B, dtype=bool)
        joint = np.zeros(B, dtype=bool)
        done = np.zeros(B, dtype=bool)
        converged = np.zeros(B, dtype=bool)
        iterations = np.zeros(B, dtype=int)
        for _ in range(self.max_iter):
            e = np.flatnonzero(~done)
            if not len(e):
                break
            iterations[e] += 1
            # the direction (from the joint system: its theta block is the state's system): the
            # state's step until it is within _NEAR, then the joint step
            H, g = self.normal_equations(e, r[e], w[e], J[e], theta[e], c[e], True)
            je = joint[e] | (nb == 0)
            step, m2 = self._step(H, g, nx)
            if nb and je.any():
                step[je], m2[je] = self._step(H[je], g[je], nz)
            near = m2 <= _NEAR**2
            if nb:
                now = ~je & near & (not self.coarse)  # a coarse solve stops there instead
                if now.any():
                    step[now], m2[now] = self._step(H[now], g[now], nz)
                je = je | now
            joint[e] = je
            hessian[e] = H
            if self.coarse and near.any():  # near the minimum: enough to rank and seed from
                a = e[near]
                done[a] = converged[a] = True
            keep = ~near if self.coarse else np.ones(len(e), dtype=bool)
            # steps taken as they are: below stat_tol, or (joint) trusted
            shift = np.abs(self.outputs(e, step[:, :nx]) - self.c_out[e]).max(axis=(1, 2, 3))
            trusted = (m2 <= _TRUSTED**2) | ((m2 <= _NEAR**2) & (shift <= self.shift_ok))
            as_is = keep & ((m2 <= self.stat_tol**2) | (je & trusted))
            if as_is.any():
                a = e[as_is]
                theta[a] += step[as_is, :nx]
                c[a] += step[as_is, nx:]
                done[a] = converged[a] = True
            s = keep & ~as_is
            if not s.any():
                continue
            es, step_s, m2_s = e[s], step[s], m2[s]
            alpha = self._first_alpha(step_s, prev[es], has_prev[es], H[s])
            prev[es], has_prev[es] = step_s, True
            found, trial = self._line_search(es, theta[es], c[es], step_s, m2_s, alpha, cost[es], wb[es])
            # no descent along the direction: a minimum
            done[es[~found]] = converged[es[~found]] = True
            if not found.any():
                continue
            ef = es[found]
            t_theta, t_c, t_r, t_pred, t_J, t_has_j, t_wb, t_dcost, t_cost, t_alpha = (x[found] for x in trial)
            taken = t_alpha[:, None] * step_s[found]
            small = np.linalg.norm(taken[:, :nx], axis=1) <= self.xtol * (np.linalg.norm(theta[ef], axis=1) + 1e-300)
            flat = cost[ef] - t_cost <= np.maximum(self.ftol * cost[ef], 0.5 * self.stat_tol**2)
            theta[ef], c[ef], cost[ef], dcost[ef] = t_theta, t_c, t_cost, t_dcost
            stop = small | flat | (t_cost == 0.0)
            done[ef[stop]] = converged[ef[stop]] = True
            go = ~stop
            with_j = go & t_has_j
            if with_j.any():  # a long step's trial had its Jacobian: the linearization moves there
                g_ = ef[with_j]
                r[g_], pred[g_], J[g_], wb[g_] = t_r[with_j], t_pred[with_j], t_J[with_j], t_wb[with_j]
                w[g_] = self.irls_weights(t_r[with_j], t_wb[with_j])
            chord = go & ~with_j
            if chord.any():
                self._chord(ef[chord], t_r[chord], t_wb[chord], theta, c, J, r, pred, wb, w, joint, done, converged)
        # the covariance: the joint Hessian at the linearization (the per-env solver builds it
        # anew where its last system was the state's alone)
        redo = np.flatnonzero(~self.tracked & ~joint) if nb else np.zeros(0, dtype=int)
        if len(redo):
            hessian[redo] = self.normal_equations(redo, r[redo], w[redo], J[redo], theta[redo], c[redo], True)[0]
        fits: list[_Fit | None] = []
        gross_limit = HUBER_REJECT * self.delta
        for b in range(B):
            if self.loss == "huber" and converged[b]:
                gross = (np.abs(r[b]) * np.sqrt(wb[b]) > gross_limit) & self.valid[b]
                count = int(gross.sum())
                if count and count <= HUBER_REJECT_MAX * self.n_valid[b]:
                    fits.append(None)  # gross outliers: the per-env solver drops and polishes
                    continue
            fits.append(_Fit(
                theta=theta[b].copy(), c=c[b].copy(), hessian=hessian[b].copy(), data_cost=float(dcost[b]),
                cost=float(cost[b]), expected=float(self.expected[b]), iterations=int(iterations[b]),
                converged=bool(converged[b]), last_path=self.M[b, -1] @ theta[b] + self.c_out[b, -1], outliers=0,
            ))
        return fits

    def _first_alpha(self, step, prev, has_prev, H) -> np.ndarray:
        """1, or ``_TURN_BACK_ALPHA`` for a step turning back on the last one."""
        alpha = np.ones(len(step))
        if has_prev.any():
            ss = np.einsum("bi,bij,bj->b", step, H, step)
            pp = np.einsum("bi,bij,bj->b", prev, H, prev)
            sp = np.einsum("bi,bij,bj->b", step, H, prev)
            norms = ss * pp
            with np.errstate(invalid="ignore"):
                back = has_prev & (norms >= 0.0) & (sp < -_TURN_BACK_COS * np.sqrt(np.maximum(norms, 0.0)))
            alpha[back] = _TURN_BACK_ALPHA
        return alpha

    def _line_search(self, e, theta, c, step, m2, alpha, cost, wb_old):
        """Backtracking in rounds over the envs still searching; per env the first trial
        whose cost does not rise (``found``), with its pieces (``has_j``: its Jacobian rendered)."""
        n, nx = len(e), self.nx
        shape = self.Y.shape[1:]
        found = np.zeros(n, dtype=bool)
        alpha = alpha.copy()
        # filled where found (the rest is never read)
        out_theta, out_c = np.empty_like(theta), np.empty_like(c)
        out_r, out_pred, out_wb = np.empty((n,) + shape), np.empty((n,) + shape), np.empty((n,) + shape)
        out_J = np.empty((n, shape[0], nx) + shape[1:])
        out_has_j = np.zeros(n, dtype=bool)
        out_dcost, out_cost, out_alpha = np.empty(n), np.empty(n), np.empty(n)
        searching = np.ones(n, dtype=bool)
        for _ in range(_BACKTRACKS):
            s = np.flatnonzero(searching)
            if not len(s):
                break
            t_theta = theta[s] + alpha[s, None] * step[s, :nx]
            t_c = c[s] + alpha[s, None] * step[s, nx:]
            # a trial that overflows, or takes the spot beyond where it images to zero, is shortened
            with np.errstate(over="ignore", invalid="ignore"):
                y = self.outputs(e[s], np.where(np.isfinite(t_theta), t_theta, 0.0))
                ok = np.isfinite(t_theta).all(axis=1) & np.isfinite(t_c).all(axis=1) & (
                    np.abs(y).max(axis=(1, 2, 3)) < FAR_OFF_SENSOR)
            alpha[s[~ok]] *= 0.5
            s, t_theta, t_c = s[ok], t_theta[ok], t_c[ok]
            if not len(s):
                continue
            want_j = (alpha[s] >= _TRIAL_JACOBIAN) & (m2[s] > _NEAR**2)
            for with_j in (True, False):
                sel = want_j if with_j else ~want_j
                if not sel.any():
                    continue
                q = s[sel]
                r, pred, J = self.evaluate(e[q], t_theta[sel], t_c[sel], with_j)
                wb = self.base_weights(e[q], pred) if self.weighting == "camera" else wb_old[q]
                dcost = self.data_cost(r, wb)
                tcost = dcost + self.prior_cost(e[q], t_theta[sel], t_c[sel])
                good = tcost <= cost[q]
                g = q[good]
                found[g] = True
                out_theta[g], out_c[g] = t_theta[sel][good], t_c[sel][good]
                out_r[g], out_pred[g], out_wb[g] = r[good], pred[good], wb[good]
                if with_j:
                    out_J[g] = J[good]
                    out_has_j[g] = True
                out_dcost[g], out_cost[g], out_alpha[g] = dcost[good], tcost[good], alpha[g]
                searching[g] = False
                alpha[q[~good]] *= 0.5
        return found, (out_theta, out_c, out_r, out_pred, out_J, out_has_j, out_wb, out_dcost, out_cost, out_alpha)

    def _chord(self, e, t_r, t_wb, theta, c, J, r, pred, wb, w, joint, done, converged) -> None:
        """Near the minimum: the old Jacobian with the trial's residual; a step below
        ``stat_tol`` is taken and ends the solve, else the iterate is linearized afresh."""
        nx, nb = self.nx, self.nb
        nz = nx + nb
        je = joint[e]
        step = np.zeros((len(e), nz))
        m2 = np.zeros(len(e))
        for jflag in (True, False):
            sel = je == jflag
            if not sel.any():
                continue
            q = e[sel]
            H, g = self.normal_equations(q, t_r[sel], self.irls_weights(t_r[sel], t_wb[sel]), J[q], theta[q], c[q],
                                         jflag)
            step[sel], m2[sel] = self._step(H, g, nz if (jflag or not nb) else nx)
        end = m2 <= self.stat_tol**2
        if end.any():
            q = e[end]
            theta[q] += step[end, :nx]
            c[q] += step[end, nx:]
            done[q] = converged[q] = True
        q = e[~end]
        if len(q):
            r_, pred_, J_ = self.evaluate(q, theta[q], c[q], True)
            r[q], pred[q], J[q] = r_, pred_, J_
            wb[q] = t_wb[~end]
            w[q] = self.irls_weights(r_, t_wb[~end])
