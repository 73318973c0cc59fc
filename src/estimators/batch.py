"""Batched updates: many estimators' frames at once, the IBE's Gauss-Newton across envs.

``update_many(estimators, images, inputs)`` is ``[e.update(Y, u) for ...]`` with the same
results, but the IBE's tracked fits (a window of one frame under a prior: every frame of
a track but its start-up and contests) of estimators that share a model run as one
vectorized Gauss-Newton solve, :class:`BatchGaussNewton`: the streaks and Jacobians of all
envs rendered in one call, the normal equations ``H = J^T W J + Lambda``,
``g = J^T W r - Lambda (z - zbar)`` formed and solved as stacked arrays, the line search
run in rounds over the envs still searching. It makes the per-env solver's decisions
(:class:`estimators.ibe._GaussNewton`: the state-only step far from the minimum, steps
taken as they are, backtracking, chord steps, the stopping rules) env by env with masks,
so each env's fit is the per-env fit up to rounding. A fit the batch does not cover (gross
outliers to drop under Huber's loss, a singular system) is solved by the per-env solver.

Everything else an update does (frame checks, start-ups, contests, covariances) is each
estimator's own code: :meth:`~estimators.base.Estimator._update_steps` yields the solves
it needs and this module serves them.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from blur_env.noise import pixel_variance
from blur_env.rendering import render

from .base import Estimator
from .ibe import (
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
from .streak import FAR_OFF_SENSOR, position_tangents, window_affine

__all__ = ["update_many", "BatchGaussNewton"]

#: Envs rendered per call: larger batches spill the renderer's temporaries out of the cache.
RENDER_CHUNK = 8
#: The fewest tracked fits of one model worth a batch (one alone takes the per-env solver),
#: and the most in one (more only add memory traffic: the arrays outgrow the cache).
MIN_BATCH = 2
MAX_BATCH = 32


def update_many(estimators: Sequence[Estimator], images, inputs) -> list[np.ndarray]:
    """Update every estimator with its frame: ``[e.update(Y, u) for e, Y, u in ...]``.

    The IBEs' tracked fits are solved together (module docstring); other estimators and
    the other solves run as in :meth:`~estimators.base.Estimator.update`.

    Args:
        estimators: the estimators (distinct objects).
        images: one frame per estimator, (H, W) each.
        inputs: one period's inputs per estimator, (N, axes) each.

    Returns:
        Each estimator's a posteriori x(j, 0), as ``update`` returns it.

    Raises:
        ValueError, InvalidInputError: as ``update``, for the first estimator whose frame or
            inputs are bad; the others are updated all the same.
    """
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
            error = error or bad
        else:
            pending[i] = request

    for i in range(n):
        advance(i)
    while pending:
        requests, pending = pending, {}
        fits = _solve_batched(requests)
        for i, request in requests.items():
            fit = fits.get(i)
            if fit is None:
                try:
                    fit = request.solve()
                except BaseException as exc:  # noqa: BLE001 (raised inside its update)
                    advance(i, exc=exc)
                    continue
            advance(i, fit)
    if error is not None:
        raise error
    return results


def _batch_key(request) -> tuple | None:
    """Requests with equal keys share a model and can be solved as one batch (None: never)."""
    if not isinstance(request, _SolveRequest) or len(request.window) != 1:
        return None
    est = request.est
    info = request.info
    if info is None or not np.any(info[: est.nx, : est.nx]):  # a tracked fit: a prior on the state
        return None
    bg = est._bg
    return (id(est.camera), est.timing.tf, est.nx, est.nb, est.weighting, est.loss, est.huber_delta,
            est.max_iter, est.xtol, est.ftol, est.stat_tol, est._var_floor,
            None if bg is None else (bg.shape, bg.nbx, bg.nby))


def _solve_batched(requests: dict) -> dict[int, _Fit]:
    """Fits of the batchable requests, by index (the others are left to the caller)."""
    groups: dict[tuple, list[int]] = {}
    for i, request in requests.items():
        key = _batch_key(request)
        if key is not None:
            groups.setdefault(key, []).append(i)
    fits: dict[int, _Fit] = {}
    for group in groups.values():
        for lo in range(0, len(group), MAX_BATCH):
            idx = group[lo : lo + MAX_BATCH]
            if len(idx) < MIN_BATCH:
                continue
            try:
                solved = BatchGaussNewton([requests[i] for i in idx]).run()
            except (ValueError, ArithmeticError, np.linalg.LinAlgError):
                continue  # the per-env solver takes them, and reports what failed
            for i, fit in zip(idx, solved):
                if fit is not None:
                    fits[i] = fit
    return fits


class BatchGaussNewton:
    """The per-env Gauss-Newton (:class:`estimators.ibe._GaussNewton`) of B tracked fits of
    one frame each, vectorized over the envs (module docstring).

    Arrays carry a leading env axis: frames ``Y`` (B, H, W), the affine exposed outputs
    ``M`` (B, Ne, axes, nx) and ``c_out`` (B, Ne, axes), the iterate ``z = [theta, c]``,
    residuals, weights and Jacobians ``J`` (B, nx, H, W), systems ``H`` (B, nz, nz).
    """

    def __init__(self, requests: Sequence[_SolveRequest]):
        est = requests[0].est
        self.est = est
        self.camera, self.tf = est.camera, est.timing.tf
        self.nx, self.nb, self.bg = est.nx, est.nb, est._bg
        self.loss, self.delta, self.weighting = est.loss, est.huber_delta, est.weighting
        self.max_iter, self.xtol, self.ftol, self.stat_tol = est.max_iter, est.xtol, est.ftol, est.stat_tol
        self.shift_ok = _TRUSTED_SHIFT * float(np.min(self.camera.kernel.std))
        self.B = B = len(requests)
        frames = np.stack([r.window[0].Y for r in requests])
        self.valid = est._valid(frames)
        self.Y = np.where(self.valid, frames, 0.0)
        affine = [window_affine(r.est.lifted, r.window[0].us[None]) for r in requests]
        self.M = np.stack([m[0] for m, _ in affine])  # (B, Ne, axes, nx)
        self.c_out = np.stack([c[0] for _, c in affine])
        self.T = position_tangents(self.M)
        self.zbar = np.stack([r.zbar for r in requests])
        self.info = np.stack([r.info for r in requests])
        self.theta = np.stack([np.asarray(r.theta0, dtype=float) for r in requests])
        self.c = np.stack([np.asarray(r.c0, dtype=float) for r in requests]) if self.nb else np.zeros((B, 0))
        n_valid = self.valid.reshape(B, -1).sum(axis=1)
        self.expected = 0.5 * np.maximum(n_valid, 1.0)
        self.n_valid = n_valid
        self.w_uniform = 1.0 / max(est.noise_std() ** 2, est._var_floor)
        self._variance = lambda pred: pixel_variance(
            pred, read_noise=self.camera.read_noise, gain=self.camera.gain, bits=self.camera.bits,
            floor=est._var_floor)

    # the problem's pieces, for envs ``e`` ------------------------------------------------------
    def evaluate(self, e, theta, c, jacobian: bool):
        """Residuals (n, H, W), predictions and, with ``jacobian``, J (n, nx, H, W)."""
        y = np.einsum("bian,bn->bia", self.M[e], theta) + self.c_out[e]
        H, W = self.camera.shape
        pos = np.clip(self.camera.positions(y), -FAR_OFF_SENSOR, max(H, W) + FAR_OFF_SENSOR)
        cam = self.camera
        n = len(e)
        pred = np.empty((n, H, W))
        J = np.empty((n, self.nx, H, W)) if jacobian else None
        for lo in range(0, n, RENDER_CHUNK):  # chunks whose temporaries stay in the cache
            sl = slice(lo, lo + RENDER_CHUNK)
            if jacobian:
                pred[sl], J[sl] = render(pos[sl], cam.kernel, cam.shape, self.tf, tangents=self.T[e[sl]],
                                         mode=cam.mode, tol=1e-9)
            else:
                pred[sl] = render(pos[sl], cam.kernel, cam.shape, self.tf, mode=cam.mode, tol=1e-9)
        pred += cam.baseline
        if self.nb:
            C = c.reshape(len(c), self.bg.nby, self.bg.nbx)
            pred = pred + self.bg.By @ C @ self.bg._BxT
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
        if self.loss == "huber":
            z = np.abs(r) * np.sqrt(wb)
            d = self.delta
            return np.sum(np.where(z <= d, 0.5 * z * z, d * z - 0.5 * d * d), axis=(-2, -1))
        return 0.5 * np.sum(wb * r * r, axis=(-2, -1))

    def prior_cost(self, e, theta, c) -> np.ndarray:
        d = np.concatenate([theta, c], axis=1) - self.zbar[e]
        return 0.5 * np.einsum("bi,bij,bj->b", d, self.info[e], d)

    def normal_equations(self, e, r, w, J, theta, c, joint: bool):
        """``H = J_z^T W J_z + Lambda``, ``g = J_z^T W r - Lambda (z - zbar)`` (joint), or
        theta's block alone (c held)."""
        n, nx, nb = len(e), self.nx, self.nb
        Jm = J.reshape(n, nx, -1)
        Jw = Jm * w.reshape(n, 1, -1)
        Hxx = Jw @ np.swapaxes(Jm, 1, 2)
        gx = np.einsum("bip,bp->bi", Jw, r.reshape(n, -1))
        if nb and joint:
            both = self.bg.project(np.concatenate([J * w[:, None], (w * r)[:, None]], axis=1))  # (n, nx+1, nb)
            Hxc, gc = both[:, :nx], both[:, nx]
            Hcc = self._gram(w)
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
        """``Phi^T diag(w) Phi`` per env (n, nb, nb)."""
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
            # the direction: the joint system (a tracked fit builds it at once), the state's
            # step until it is within _NEAR, then the joint step
            H, g = self.normal_equations(e, r[e], w[e], J[e], theta[e], c[e], True)
            je = joint[e] | (nb == 0)
            step, m2 = self._step(H, g, nx)
            if nb:
                if je.any():
                    sj, mj = self._step(H[je], g[je], nz)
                    step[je], m2[je] = sj, mj
                near = m2 <= _NEAR**2
                now = ~je & near
                if now.any():
                    sj, mj = self._step(H[now], g[now], nz)
                    step[now], m2[now] = sj, mj
                je = je | near
            joint[e] = je
            hessian[e] = H
            # steps taken as they are: below stat_tol, or (joint) trusted
            shift = np.abs(np.einsum("bian,bn->bia", self.M[e], step[:, :nx])).max(axis=(1, 2))
            trusted = (m2 <= _TRUSTED**2) | ((m2 <= _NEAR**2) & (shift <= self.shift_ok))
            as_is = (m2 <= self.stat_tol**2) | (je & trusted)
            if as_is.any():
                a = e[as_is]
                theta[a] += step[as_is, :nx]
                c[a] += step[as_is, nx:]
                done[a] = converged[a] = True
            s = ~as_is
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
        # the covariance: the joint Hessian of the last system solved (a tracked fit's always is)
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
                converged=bool(converged[b]), last_path=self.M[b] @ theta[b] + self.c_out[b], outliers=0,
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
        H, W = self.camera.shape
        found = np.zeros(n, dtype=bool)
        alpha = alpha.copy()
        out_theta, out_c = np.zeros_like(theta), np.zeros_like(c)
        out_r = np.zeros((n, H, W))
        out_pred = np.zeros((n, H, W))
        out_J = np.zeros((n, nx, H, W))
        out_has_j = np.zeros(n, dtype=bool)
        out_wb = np.zeros((n, H, W))
        out_dcost, out_cost, out_alpha = np.zeros(n), np.zeros(n), np.zeros(n)
        searching = np.ones(n, dtype=bool)
        for _ in range(_BACKTRACKS):
            s = np.flatnonzero(searching)
            if not len(s):
                break
            t_theta = theta[s] + alpha[s, None] * step[s, :nx]
            t_c = c[s] + alpha[s, None] * step[s, nx:]
            with np.errstate(over="ignore", invalid="ignore"):
                y = np.einsum("bian,bn->bia", self.M[e[s]], np.where(np.isfinite(t_theta), t_theta, 0.0)) + \
                    self.c_out[e[s]]
                ok = np.isfinite(t_theta).all(axis=1) & np.isfinite(t_c).all(axis=1) & (
                    np.abs(y).max(axis=(1, 2)) < FAR_OFF_SENSOR)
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
            st, mm = self._step(H, g, nz if (jflag or not nb) else nx)
            step[sel], m2[sel] = st, mm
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
