"""Image-blur-based estimator (IBE, eq. 32): fit the whole predicted streak to the frame.

::

    theta_opt = argmin_theta  sum_m || W_m^(1/2) (Y_m - C_hat_m(theta) - Phi_b c) ||^2

over the last ``horizon`` frames (the moving-horizon IBE that the paper names as
future work; ``horizon=1`` is the paper's single-frame IBE), ``theta = x(j-K+1, 0)``.
Gauss-Newton with a backtracking line search (Sec. IX-A), analytic Jacobian through
the renderer, warm start from the prior. Options:

- ``weighting="poisson"``: weights ``1 / (read_noise^2 + C_hat / gain (+ 1/12 with an ADC))``
  for shot noise;
- ``loss="huber"``: a robust loss (iteratively reweighted), threshold in noise sigmas;
- ``background_degree=d``: a smooth additive background ``Phi_b c`` (Legendre polynomials
  up to degree d over the sensor), solved jointly, for stray light over the streak.

Saturated pixels (at the ADC's full scale) and NaN pixels are left out of the cost.
After each update ``P`` (and ``diagnostics.extra["covariance"]``) is the inverse Fisher
information ``(J^T W J)^-1`` at the solution, carried to x_post: the Cramer-Rao
covariance under the weighting's noise model (exact for read noise with ``"uniform"``,
for shot noise with ``"poisson"``).
A cold start (no prior) scores candidate states by the streak's path moments, refines
the best few with Gauss-Newton and keeps them as hypotheses until the next frame's
dynamics choose one (a single frame cannot tell a path from the same path reversed).
"""

from __future__ import annotations

from math import comb

import numpy as np
from numpy.polynomial import legendre

from blur_env.camera import Camera
from blur_env.plant import Plant
from blur_env.timing import Timing
from blur_env.validation import integer, number

from .base import Diagnostics, Estimator
from .streak import position_tangents, predict_frames, window_affine

__all__ = ["IBE"]


class IBE(Estimator):
    """Image-blur-based estimator.

    Args:
        plant, timing, camera, axes: the model (see :class:`~estimators.base.Estimator`).
        horizon: K >= 1 frames in the cost (default 1, the paper's single-frame IBE; the
            start-up always fits two frames to choose between its hypotheses).
        weighting: ``"uniform"`` (read-noise ML) or ``"poisson"`` (shot noise).
        loss: ``"l2"`` or ``"huber"``; ``huber_delta`` in noise standard deviations.
        background_degree: None, or the degree of the background polynomial.
        max_iter: Gauss-Newton iterations per update; stop when the step is below ``stat_tol``
            standard deviations of the estimate, below ``xtol`` relative, or the relative
            cost decrease below ``ftol``.
        hypotheses: start-up hypotheses kept for the second frame.
        candidates: states scored in a cold start.
        reacquire: start up again when a tracked fit loses the streak: when its estimate
            leaves the sensor or its cost exceeds this many times the cost the noise model
            expects (half a unit per pixel); None: never.
    """

    def __init__(
        self,
        plant: Plant | list | None = None,
        timing: Timing | None = None,
        camera: Camera | None = None,
        axes: int = 1,
        *,
        horizon: int = 1,
        weighting: str = "uniform",
        loss: str = "l2",
        huber_delta: float = 3.0,
        background_degree: int | None = None,
        max_iter: int = 30,
        xtol: float = 1e-10,
        ftol: float = 1e-9,
        stat_tol: float = 0.1,
        hypotheses: int = 4,
        candidates: int = 3000,
        reacquire: float | None = 10.0,
    ):
        super().__init__(plant, timing, camera, axes)
        horizon = integer("horizon", horizon, 1)
        if weighting not in ("uniform", "poisson"):
            raise ValueError(f"weighting must be 'uniform' or 'poisson', got {weighting!r}")
        if weighting == "poisson" and not self.camera.gain:
            raise ValueError("weighting='poisson' needs a camera with gain (shot noise)")
        if loss not in ("l2", "huber"):
            raise ValueError(f"loss must be 'l2' or 'huber', got {loss!r}")
        huber_delta = number("huber_delta", huber_delta, positive=True)
        if background_degree is not None:
            background_degree = integer("background_degree", background_degree, 0)
        max_iter = integer("max_iter", max_iter, 1)
        xtol = number("xtol", xtol, nonnegative=True)
        ftol = number("ftol", ftol, nonnegative=True)
        stat_tol = number("stat_tol", stat_tol, nonnegative=True)
        hypotheses = integer("hypotheses", hypotheses, 1)
        self.reacquire = None if reacquire is None else number("reacquire", reacquire, positive=True)
        candidates = integer("candidates", candidates, 1)
        self.horizon = horizon
        self.weighting = weighting
        self.loss = loss
        self.huber_delta = float(huber_delta)
        self.background_degree = background_degree
        self.max_iter = max_iter
        self.xtol = float(xtol)
        self.ftol = float(ftol)
        self.stat_tol = float(stat_tol)
        self.n_hypotheses = hypotheses
        self.n_candidates = candidates
        self._basis = None if background_degree is None else _background_basis(
            self.camera.shape, background_degree
        )
        self.reset()

    def reset(self, x0=None, P0=None) -> None:
        super().reset(x0, P0)
        self._frames: list[np.ndarray] = []
        self._window_inputs: list[np.ndarray] = []
        self._theta: np.ndarray | None = None  # estimate of the window's first frame start
        self._hyps: list[np.ndarray] = []
        self._c: np.ndarray | None = None
        self._just_started = False  # this frame's prior came from the start-up

    # the solve -----------------------------------------------------------------------------
    def _correct(self, Y, us):
        self._frames.append(Y)
        self._window_inputs.append(us)
        horizon = max(self.horizon, 2) if self._hyps else self.horizon
        while len(self._frames) > horizon:
            # slide: the new first frame starts where the old one's estimate propagates to
            self._theta = self.lifted.next_start(self._theta, self._window_inputs[0])
            self._frames.pop(0)
            self._window_inputs.pop(0)
        if self._theta is None:
            self._theta = self.x_prior.copy()
        if len(self._frames) == 1:
            frames, inputs = self._frames[0][None], self._window_inputs[0][None]
        else:
            frames, inputs = np.stack(self._frames), np.stack(self._window_inputs)
        starts = self._hyps if self._hyps else [self._theta]
        results = [self._solve(frames, inputs, t0, self._c) for t0 in starts]
        results.sort(key=lambda res: res[2].cost)
        theta, c, diag = results[0]
        # start-up: one frame cannot tell a path from its reversal; the next frame decides
        self._hyps = [res[0] for res in results] if self._hyps and len(frames) == 1 else []
        self._theta, self._c = theta, c
        diag.extra["horizon"] = len(self._frames)
        diag.extra["hypotheses"] = len(starts)
        x, Phi = theta, np.eye(self.nx)
        for m in range(len(self._frames) - 1):
            x = self.lifted.next_start(x, inputs[m])
            Phi = self.lifted.As @ Phi
        lost = not self._path_on_sensor(diag.extra.pop("last_path"))
        just_started, self._just_started = self._just_started, False
        high = diag.cost > (self.reacquire or np.inf) * diag.extra["expected_cost"]
        if self.reacquire and not just_started and (lost or high):
            why = "off the sensor" if lost else f"cost {diag.cost:.3g} far above the noise's"
            fresh = self._reacquire(Y, us, x)
            if fresh is not None:
                x, diag, Phi = fresh[0], fresh[1], np.eye(self.nx)
                diag.reason = f"re-acquired: the tracked fit was {why}"
            else:
                diag.converged = False
                diag.reason = f"fit lost ({why}); a new start-up fitted no better"
        elif lost:
            diag.converged = False
            diag.reason = "the estimate puts the spot off the sensor (no light to fit there)"
        diag.extra.setdefault("on_sensor", (x, not lost))
        self.P = self._covariance(diag.extra.pop("fisher"), Phi)
        if self.P is not None:
            diag.extra["covariance"] = self.P.copy()
        return x, diag

    def _reacquire(self, Y, us, x_tracked):
        """The tracked fit has lost the streak: start up again on this frame.

        The start-up's best state competes with the tracked one, each refined on this frame
        alone; a new start wins only if it fits better. Then the window restarts here, with
        the start-up's hypotheses for the next frame to choose from (as after a cold start).
        Returns ``(x, diagnostics)`` or None.
        """
        hyps_before = self._hyps
        x_new = self._start(Y, us)
        hyps_new, self._hyps = self._hyps, hyps_before
        self._just_started = False
        frame, inputs = Y[None], us[None]
        theta, c, fresh = self._solve(frame, inputs, x_new, None)
        _, _, tracked = self._solve(frame, inputs, x_tracked, None)
        if not fresh.cost < tracked.cost:
            return None
        self._frames, self._window_inputs = [Y], [us]
        self._theta, self._c, self._hyps = theta, c, hyps_new
        fresh.extra["on_sensor"] = (theta, self._path_on_sensor(fresh.extra.pop("last_path")))
        fresh.extra.update(horizon=1, hypotheses=len(hyps_new), reacquired=True)
        return theta, fresh

    def _covariance(self, fisher, Phi) -> np.ndarray | None:
        """Covariance of x_post: the inverse Fisher information of the window's start
        (background coefficients marginalized, a Schur complement), carried to its end."""
        if fisher is None:
            return None
        nx = self.nx
        Hxx, Hxc, Hcc = fisher[:nx, :nx], fisher[:nx, nx:], fisher[nx:, nx:]
        try:
            info = Hxx - Hxc @ np.linalg.solve(Hcc, Hxc.T) if Hcc.size else Hxx
            P = np.linalg.inv(info)
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(P)):
            return None
        P = Phi @ P @ Phi.T
        return 0.5 * (P + P.T)

    def _skip(self, us) -> None:
        # a frame without a spot breaks the window: it restarts at the propagated prior
        self._frames, self._window_inputs, self._theta, self._hyps = [], [], None, []

    def _commit(self, us) -> None:
        if self._window_inputs:
            self._window_inputs[-1] = us

    def _valid(self, frames: np.ndarray) -> np.ndarray:
        """Pixels in the cost: finite and below the ADC's full scale (NaN compares False)."""
        if self.camera.bits is not None:
            return frames < self.camera.saturation
        return np.isfinite(frames)

    def _solve(self, frames, inputs, theta0, c0):
        """Gauss-Newton with backtracking over the window; returns (theta, c, Diagnostics).

        Normal equations ``(J^T W J) d = J^T W r`` with Jacobi scaling. Stops when the step
        is below ``stat_tol`` standard deviations of the estimate (its Mahalanobis length in
        the Fisher metric ``J^T W J``: further steps would move it by less than the noise
        can tell), when it is below ``xtol`` relative, when the cost stops falling by
        ``ftol`` relative, or when no step along the Gauss-Newton direction lowers it.
        """
        valid = self._valid(frames)
        all_valid = bool(valid.all())
        Y = frames if all_valid else np.where(valid, frames, 0.0)
        nb = 0 if self._basis is None else self._basis.shape[0]
        nx = self.nx
        theta = np.asarray(theta0, dtype=float).copy()
        c = np.zeros(nb) if (c0 is None or nb == 0) else c0.copy()
        inv_var = 1.0 / self.noise_std() ** 2
        # uniform read-noise weights need no per-pixel array at all
        scalar_w = self.weighting == "uniform" and self.loss == "l2" and all_valid
        K = len(Y)
        basis = None if not nb else np.tile(self._basis.reshape(nb, -1), (1, K))
        M, c_out = window_affine(self.lifted, inputs)  # outputs y = M theta + c_out, fixed here
        T = position_tangents(M)
        tf = self.timing.tf

        def evaluate(th, cc, jac):
            out = predict_frames(self.camera, tf, M, c_out, th, jacobian=jac, T=T)
            pred, J = out if jac else (out, None)
            if nb:
                pred = pred + np.tensordot(cc, self._basis, axes=1)[None]
            r = Y - pred
            if not all_valid:
                r[~valid] = 0.0
            return r, pred, J

        def base_weights(pred):
            """Inverse noise variance per pixel (the noise model), zero off the valid pixels."""
            if scalar_w:
                return inv_var
            if self.weighting == "poisson":
                var = self.camera.read_noise**2 + np.maximum(pred, 0.0) / self.camera.gain
                if self.camera.bits is not None:
                    var = var + 1.0 / 12.0  # quantization
                w = 1.0 / var
            else:
                w = np.full(pred.shape, inv_var)
            return np.where(valid, w, 0.0)

        def irls(r, wb):
            """Huber's reweighting of the base weights (the l2 loss keeps them)."""
            if self.loss != "huber":
                return wb
            z = np.abs(r) * np.sqrt(wb)
            return wb * np.where(z > self.huber_delta, self.huber_delta / np.maximum(z, 1e-300), 1.0)

        def cost_of(r, wb):
            if self.loss == "huber":
                z = np.abs(r) * np.sqrt(wb)
                d = self.huber_delta
                return float(np.sum(np.where(z <= d, 0.5 * z * z, d * z - 0.5 * d * d)))
            if scalar_w:
                rf = r.reshape(-1)
                return 0.5 * wb * float(rf @ rf)
            return float(0.5 * np.sum(wb * r * r))

        def gauss_newton_step(r, w, J):
            Jm = J[0].reshape(nx, -1) if K == 1 else np.moveaxis(J, 1, 0).reshape(nx, -1)
            if nb:
                Jm = np.vstack([Jm, basis])
            rf = r.reshape(-1)
            if scalar_w:
                H, g = (Jm @ Jm.T) * w, (Jm @ rf) * w
            else:
                Jw = Jm * w.reshape(-1)
                H, g = Jw @ Jm.T, Jw @ rf
            # Jacobi scaling: states differ by orders of magnitude in their image effect
            D = np.sqrt(np.diag(H))
            D[D == 0] = 1.0
            Hs = H / np.outer(D, D)
            try:
                step = np.linalg.solve(Hs, g / D) / D
            except np.linalg.LinAlgError:
                step = np.linalg.lstsq(Hs, g / D, rcond=None)[0] / D
            fisher[0] = H
            return step, float(step @ H @ step)

        fisher = [None]  # J^T W J at the last linearization: the estimate's information
        r, pred, J = evaluate(theta, c, True)
        wb = base_weights(pred)
        w = irls(r, wb)
        cost = cost_of(r, wb)
        converged = False
        it = 0
        prev_step = None
        for it in range(1, self.max_iter + 1):  # noqa: B007 (the count is reported)
            step, mahalanobis2 = gauss_newton_step(r, w, J)
            if mahalanobis2 <= self.stat_tol**2:
                theta, c = theta + step[:nx], c + step[nx:]  # below the noise: take it and stop
                converged = True
                break
            # a step that turns back on the last one (a curved valley): start the search at half
            alpha = 1.0
            if prev_step is not None and fisher[0] is not None:
                H = fisher[0]
                back = float(step @ H @ prev_step)
                if back < -0.5 * np.sqrt(mahalanobis2 * float(prev_step @ H @ prev_step)):
                    alpha = 0.5
            prev_step = step
            accepted = False
            for _ in range(12):
                th_new = theta + alpha * step[:nx]
                c_new = c + alpha * step[nx:]
                # far from the minimum the Jacobian comes with the trial (a full step is accepted
                # almost always and another one follows); near it, the next step is checked
                # with the old Jacobian first and is usually below the noise
                with_jac = alpha >= 0.5 and mahalanobis2 > _NEAR**2
                r_new, pred_new, J_new = evaluate(th_new, c_new, with_jac)
                wb_new = base_weights(pred_new) if self.weighting == "poisson" else wb
                cost_new = cost_of(r_new, wb_new)
                if cost_new <= cost:
                    accepted = True
                    break
                alpha *= 0.5
            if not accepted:
                converged = True  # no descent along the Gauss-Newton direction: a minimum
                break
            small = np.linalg.norm(alpha * step[:nx]) <= self.xtol * (np.linalg.norm(theta) + 1e-300)
            # the cost falls by less than ftol relative, or by less than the noise can tell
            # (half of stat_tol^2 in chi-square units: a likelihood change below 0.1 sigma's)
            flat = cost - cost_new <= max(self.ftol * cost, 0.5 * self.stat_tol**2)
            theta, c, cost = th_new, c_new, cost_new
            if small or flat or cost == 0.0:
                converged = True
                break
            if J_new is None:
                # chord step: the old Jacobian with the new residual (Gauss-Newton to first order)
                step_q, m2q = gauss_newton_step(r_new, irls(r_new, wb_new), J)
                if m2q <= self.stat_tol**2:
                    theta, c = theta + step_q[:nx], c + step_q[nx:]
                    converged = True
                    break
                r_new, pred_new, J_new = evaluate(theta, c, True)
            r, pred, J, wb = r_new, pred_new, J_new, wb_new
            w = irls(r, wb)
        diag = Diagnostics(iterations=it, cost=cost, converged=converged)
        diag.extra["fisher"] = fisher[0]
        diag.extra["last_path"] = M[-1] @ theta + c_out[-1]  # exposed outputs of the newest frame
        # what the cost is at the truth, on average, if the noise model holds (one half per pixel
        # for the l2 loss; a bound for Huber's)
        diag.extra["expected_cost"] = 0.5 * (float(valid.sum()) if not all_valid else valid.size)
        if nb:
            diag.extra["background"] = c.copy()
        return theta, c, diag

    # cold start ----------------------------------------------------------------------------
    def _start(self, Y, us):
        """Candidates from path moments, refined on the frame; hypotheses kept for frame 1."""
        S = self.signal(Y)
        per_axis = []
        H, W = S.shape
        for a in range(self.axes):
            # the marginal profile along the axis is the 1-D streak of that axis's path
            profile, summed = (S.sum(axis=0), H) if a == 0 else (S.sum(axis=1), W)
            per_axis.append(self._axis_candidates(a, profile, summed, us))
        # joint candidates: every combination of the axes' few best
        if self.axes == 1:
            joint = [c for c in per_axis[0]]
        else:
            n = self.lifted.n
            joint = []
            for ca in per_axis[0][:3]:
                for cb in per_axis[1][:3]:
                    x = ca.copy()
                    x[n:] = cb[n:]
                    joint.append(x)
        frames = Y[None]
        inputs = us[None]
        refined = []
        for x in joint:
            theta, _, diag = self._solve(frames, inputs, x, None)
            if self._stays_on_sensor(theta, us):
                refined.append((diag.cost, theta))
        if not refined:
            refined = [(np.inf, joint[0])]
        refined.sort(key=lambda t: t[0])
        # distinct minima: exposure paths apart by more than a twentieth of the spot size (runs
        # from different candidates stop a noise-level distance from the same minimum)
        sep = 0.05 * float(np.min(self.camera.kernel.std))
        keep: list[np.ndarray] = []
        paths: list[np.ndarray] = []
        for _, th in refined:
            y = self.lifted.exposure_outputs(th, us)
            if all(np.sqrt(np.mean((y - q) ** 2)) > sep for q in paths):
                keep.append(th)
                paths.append(y)
            if len(keep) >= self.n_hypotheses:
                break
        self._hyps = keep if len(keep) > 1 else []
        self._just_started = True
        return keep[0]

    def _axis_candidates(self, a: int, profile: np.ndarray, summed: int, us) -> list[np.ndarray]:
        """States of axis ``a`` whose exposure path matches the profile's moments (best first).

        ``profile`` is the frame summed over ``summed`` pixels across the axis.
        """
        L = self.lifted
        n = L.n
        sl = slice(a * n, (a + 1) * n)
        O = L.O[a][:, sl]  # (Ne, n)
        c = L.input_outputs(us)[:, a]  # the inputs' part of the path
        eta0 = self.camera.kernel.center[a]
        coords = np.arange(profile.size, dtype=float) - eta0
        # keep the pixels near the light: noise far out swamps the higher moments
        sigma_k = float(self.camera.kernel.std[a])
        thresh = 5.0 * self.noise_std() * np.sqrt(summed)  # five noise sigmas of a profile pixel
        bright = profile > max(thresh, 0.05 * profile.max())
        if not bright.any():
            bright = profile >= profile.max()
        idx = np.flatnonzero(bright)
        lo, hi = idx.min() - 4 * sigma_k, idx.max() + 4 * sigma_k
        wprof = np.where((coords + eta0 >= lo) & (coords + eta0 <= hi), np.maximum(profile, 0), 0.0)
        total = wprof.sum()
        mC = np.array([np.sum(wprof * coords**p) / total for p in range(5)])
        var_k = sigma_k**2 + (1.0 / 12.0 if self.camera.mode == "integrated" else 0.0)
        kc = [1.0, 0.0, var_k, 0.0, 3.0 * var_k**2]  # central moments of the 1-D kernel
        # invert eq. 14 (1-D): m^d_p = m^C_p - sum_{r<p} C(p, r) k_{p-r} m^d_r
        md = np.zeros(5)
        md[0] = 1.0
        for p in range(1, 5):
            md[p] = mC[p] - sum(comb(p, r) * kc[p - r] * md[r] for r in range(p))
        mean = md[1]
        var = max(md[2] - mean**2, 0.0)
        # candidates: x with the right mean path (one linear constraint), spread by a path metric
        gram = O.T @ O / len(O)
        Rm = np.linalg.cholesky(gram + 1e-12 * np.trace(gram) * np.eye(n))
        rng = np.random.default_rng(12345)  # a fixed design of candidates, not a random draw
        z = rng.normal(size=(self.n_candidates, n))
        z /= np.linalg.norm(z, axis=1, keepdims=True)
        radius = np.sqrt(var + mean**2) * np.sqrt(rng.uniform(0.0, 4.0, size=(self.n_candidates, 1)))
        X = np.linalg.solve(Rm, (z * radius).T).T
        cs = O.mean(axis=0)
        X += np.outer((mean - c.mean() - X @ cs) / (cs @ cs), cs)
        paths = X @ O.T + c  # (M, Ne)
        mu = paths.mean(axis=1, keepdims=True)
        d = paths - mu
        s2 = (d**2).mean(axis=1)
        obs_c = [var, md[3] - 3 * mean * md[2] + 2 * mean**3,
                 md[4] - 4 * mean * md[3] + 6 * mean**2 * md[2] - 3 * mean**4]
        scale = max(var, sigma_k**2)
        score = ((s2 - obs_c[0]) / scale) ** 2
        score += (((d**3).mean(axis=1) - obs_c[1]) / scale**1.5) ** 2
        score += (((d**4).mean(axis=1) - obs_c[2]) / scale**2) ** 2
        # the best few whose paths differ by more than a twentieth of the streak's spread
        picked: list[int] = []
        min_sep = 0.05 * np.sqrt(scale)
        for i in np.argsort(score):
            if all(np.sqrt(np.mean((paths[i] - paths[k]) ** 2)) > min_sep for k in picked):
                picked.append(i)
                if len(picked) >= 6:
                    break
        picked = [X[i] for i in picked]
        out = []
        for p in picked:
            x = np.zeros(self.nx)
            x[sl] = p
            out.append(x)
        return out


def _background_basis(shape: tuple[int, int], degree: int) -> np.ndarray:
    """Legendre polynomials over the sensor up to total ``degree``: (nb, H, W)."""
    H, W = shape
    u = np.linspace(-1.0, 1.0, W)
    v = np.linspace(-1.0, 1.0, H) if H > 1 else np.zeros(1)
    basis = []
    for dx in range(degree + 1):
        for dy in range(degree + 1 - dx):
            if H == 1 and dy > 0:
                continue
            px = legendre.legval(u, [0] * dx + [1])
            py = legendre.legval(v, [0] * dy + [1])
            basis.append(np.outer(py, px))
    return np.stack(basis)


_NEAR = 10.0  # steps shorter than this many standard deviations end near the minimum


