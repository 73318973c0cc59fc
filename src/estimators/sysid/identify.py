"""System identification from blur: maximum likelihood of the plant and kernel from whole streaks.

The unknowns are every frame's start ``x_j = x(j, 0)`` (``j < J``) and the parameters
``theta``: per axis the natural frequency, damping ratio and DC gain (with ``lag=True`` also
an actuator lag's rate; with ``plant="canonical"`` instead the observable canonical form's
``2 n`` coefficients of a plant of any order: :mod:`estimators.sysid.model`, whose
:class:`~estimators.sysid.model.Parametrization` is all this module uses), and the kernel's
log brightness ``log f`` and log width ``log s`` (one isotropic width on a one-row sensor,
``log sx, log sy`` on a 2-D one) of ``kernel.scaled(f, s)``. The cost is the negative
log-likelihood of the IBE's own model::

    L = 1/2 sum_j sum_pix (Y_j - C_hat(x_j, u_j; theta))^2 / var_j
      + 1/2 sum_{j<J-1} e_j^T Q^-1 e_j          e_j = x_{j+1} - As(theta) x_j - Bs(theta) u_j

``C_hat`` is eq. 10 of the frame period's exposure (:func:`blur_env.rendering.render`, the
camera's background and stray light added), ``var_j`` the camera's noise variance at the
predicted frame (:func:`blur_env.noise.pixel_variance`, recomputed after every accepted
step), and the second sum ties consecutive frames together as the IBE does: the plant's
deterministic propagation with the recorded inputs, and a Gaussian process noise of
covariance ``Q = q Q_ibe`` per frame period, ``Q_ibe`` the IBE's own ``Q`` of the nominal
model (whose shape is that of a white input through ``Bw``). Missing pixels (NaN) and
saturated ones (at the ADC's full scale, which eq. 10 does not model) carry no weight.

The process noise's factor ``q``. A tie too tight for the recording (``q = 1e-4`` under a
white disturbance) puts the disturbance down to the plant (z-scores of 6-22); one too loose
leaves the natural frequency to each frame's short exposure, where a disturbance within the
exposure biases it. Unless it is given, ``q`` is chosen from the data by the marginal
likelihood (the evidence) of the frames, the states and parameters integrated out by
Laplace's approximation at each fit::

    -log p(Y | q) ~ L(q) + 1/2 sum log var + (J - 1)/2 log det Q(q) + 1/2 log det H(q)

(``H`` the Gauss-Newton normal matrix of the states and parameters), over the grid
``q = 1, 0.1, ..., 1e-4`` (:data:`PROCESS_NOISE_GRID`; beyond 1 by 10 while the evidence
falls there), refined by a parabola in ``log q``
through the best point and its neighbours. A recording without disturbance has an evidence
that flattens as ``q`` falls: its best point is the grid's tightest, ``1e-4``.

A tight tie makes the cost as rugged as one shooting over the whole recording (a 5 % error
in frequency is a cycle of phase over 20 frames), so it is reached by continuation from the
IBE's ``Q``: the grid's fits run from loose to tight, each starting from the last (a given
``q`` below 1: stages divided by 100).

Checks. At the optimum the weighted residual per degree of freedom, ``chi2 / dof`` with
``chi2 = 2 L`` and ``dof`` the valid pixels plus the continuity residuals less the unknowns,
is near 1 when the model fits the frames. :func:`identify` warns
(:class:`IdentificationWarning`) when it is above :data:`CHI2_LIMIT`, when the continuity
residuals alone are far beyond their process noise (their chi-square's probability below
:data:`TIE_P_VALUE`: a given ``q`` too small for a disturbed recording), when a natural
frequency, damping ratio or lag rate ran to its bound 0 (below :data:`BOUND_FRACTION` of the
nominal's), when a parameter is not determined (a standard deviation above :data:`UNDETERMINED`
times its magnitude, the damping ratio's above its value, a canonical coefficient's magnitude
:meth:`~estimators.sysid.model.CanonicalModel.scales`), when an axis's identified plant is
unstable while its nominal is stable, and when the fit did not converge; it
raises :class:`IdentificationError` when the Fisher information is singular or degenerate
(the condition number of the parameters' correlation matrix above :data:`MAX_CONDITION`:
a spot that never moves).

Levenberg-Marquardt on the Gauss-Newton normal equations, with analytic sensitivities (the
Van Loan derivatives of the lifted matrices, the renderer's tangents for the path and its
kernel Jacobian for the kernel). The normal matrix is block-arrow: the states' block is
block tridiagonal (each frame's image touches its own ``x_j``, each ``e_j`` two neighbours),
the parameters couple to all. The states are eliminated by the Schur complement through a
banded Cholesky factorization (``O(J nx^3)``)::

    S = H_tt - H_tx H_xx^-1 H_xt       S dtheta = g_t - H_tx H_xx^-1 g_x
    dx = H_xx^-1 (g_x - H_xt dtheta)

and ``S^-1`` at the optimum is the parameters' covariance from the Fisher information, the
states marginalized. Every frame is rendered in one batched call per evaluation.

The start is the recording's nominal model, and the states of the default IBE run on it.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import warnings

import numpy as np
from scipy.linalg import cho_factor, cho_solve, cho_solve_banded, cholesky_banded
from scipy.stats import chi2 as chi2_distribution

from blur_env.camera import Camera
from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.noise import pixel_variance
from blur_env.rendering import render
from blur_env.validation import ModelWarning, integer, number

from ..core.streak import FAR_OFF_SENSOR
from ..recording.archive import Recording
from .model import PARAMETRIZATIONS, Parametrization, axis_sensitivity, parametrization
from .result import Identification

__all__ = ["identify", "IdentificationError", "IdentificationWarning", "PLANTS", "KERNELS", "PROCESS_NOISE_GRID",
           "CHI2_LIMIT", "BOUND_FRACTION", "UNDETERMINED", "MAX_CONDITION", "TIE_P_VALUE"]

#: The plant parametrizations :func:`identify` knows (:mod:`estimators.sysid.model`).
PLANTS = PARAMETRIZATIONS
#: The kernel parametrizations: the recording's kernel scaled in brightness and width, a
#: sampled PSF from the streaks (:mod:`estimators.sysid.psf`), or fixed.
KERNELS = ("scale", "sampled", None)
#: The process noise's factors (times the IBE's ``Q``) whose evidence is compared when
#: ``process_noise`` is not given, loose to tight (the continuation's order).
PROCESS_NOISE_GRID = tuple(10.0**k for k in range(0, -5, -1))
#: ``chi2 / dof`` above which the model is said not to fit the frames (1 when it does; a
#: correct model on the paper's camera gives 0.99-1.01, a white disturbance within the
#: exposures about 1.0-1.1).
CHI2_LIMIT = 1.5
#: A natural frequency or damping ratio below this fraction of the nominal's sits at the
#: bound 0 (the fit ran to the edge of the admissible parameters).
BOUND_FRACTION = 1e-3
#: A relative standard deviation above this leaves a parameter undetermined (the damping
#: ratio: above 1, its value within one standard deviation of 0).
UNDETERMINED = 0.1
#: A condition number of the parameters' correlation matrix above this is a degenerate
#: Fisher information: some combination of parameters the frames do not show at all.
MAX_CONDITION = 1e12
#: The continuity residuals' chi-square beyond its ``1 - TIE_P_VALUE`` quantile (as many
#: degrees of freedom as residuals): the process noise is too small for the recording.
TIE_P_VALUE = 1e-6

_MAX_LAMBDA = 1e12
#: The words of the problems that say the frames do not show a parameter (an online
#: adaptation refuses such a window).
NOT_SHOWN = ("is not determined by the frames", "sits at its bound 0")


class IdentificationWarning(ModelWarning):
    """:func:`identify`'s fit is poor: the model does not fit the frames (``chi2 / dof``
    far above 1), a parameter ran to its bound, one is not determined, or the fit did not
    converge. The message says which and why; the field is ``"identify"``. The same
    problems are kept in :attr:`~estimators.sysid.result.Identification.problems` and the
    TOML header. Silence them with ``warnings.simplefilter("ignore", IdentificationWarning)``.
    """


class IdentificationError(ValueError):
    """:func:`identify` cannot give a model: the Fisher information of the parameters is
    singular or degenerate (the frames do not show them: a spot that never moves, a
    sensor it never reaches)."""


def _kernel_names(camera: Camera) -> tuple[str, ...]:
    """The kernel parameters' names: one isotropic width on a one-row sensor (the row
    cannot tell the spot's height), a width per axis on a 2-D one."""
    return ("kernel.brightness", "kernel.width") if camera.shape[0] == 1 else (
        "kernel.brightness", "kernel.width_x", "kernel.width_y")


class _Problem:
    """The cost, residuals and normal equations of one recording (the module's equations)."""

    def __init__(self, rec: Recording, J: int, models: list[Parametrization], kernel: str | None, Q: np.ndarray):
        self.timing, self.camera, self.axes = rec.timing, rec.camera, rec.axes
        self.models = models
        self.n = models[0].nominal.n
        self.nx = self.axes * self.n
        self.Y = np.asarray(rec.frames[:J], dtype=float)
        self.U = np.asarray(rec.inputs[:J], dtype=float)
        self.J = J
        valid = np.isfinite(self.Y)
        if self.camera.bits is not None:  # eq. 10 does not clip: a saturated pixel says only "at least"
            valid &= ~(np.nan_to_num(self.Y) >= self.camera.saturation)
        self.valid = valid
        self.n_valid = int(np.count_nonzero(valid))
        self.Y0 = np.where(valid, self.Y, 0.0)
        self.kernel_names = _kernel_names(self.camera) if kernel is not None else ()
        self.p = models[0].size  # every axis's parametrization is of one kind and order
        self.kind = models[0].kind
        self.n_plant = self.p * self.axes
        self.n_theta = self.n_plant + len(self.kernel_names)
        L = np.linalg.cholesky(Q)
        self.Q = Q
        self.Qi = np.linalg.inv(Q)
        self.logdet_Q = 2.0 * float(np.sum(np.log(np.diag(L))))

    # the model --------------------------------------------------------------------------
    def plant_theta(self, theta: np.ndarray) -> list[np.ndarray]:
        p = self.p
        return [theta[a * p : (a + 1) * p] for a in range(self.axes)]

    def kernel_of(self, theta: np.ndarray):
        base = self.camera.kernel
        if not self.kernel_names:
            return base
        logs = theta[self.n_plant :]
        width = math.exp(logs[1]) if len(logs) == 2 else np.exp(logs[1:])
        return base.scaled(math.exp(logs[0]), width)

    def admissible(self, theta: np.ndarray) -> bool:
        """Parameters the model can use: every axis's as its parametrization admits them
        (positive natural frequencies, damping ratios and lag rates; a canonical plant that
        stays finite over a frame), a kernel within the camera's limits (a step beyond is
        refused like a cost increase)."""
        for model, t in zip(self.models, self.plant_theta(theta)):
            if not model.admissible(t):
                return False
        if self.kernel_names:
            try:
                dataclasses.replace(self.camera, kernel=self.kernel_of(theta))
            except ValueError:
                return False
        return True

    def evaluate(self, theta: np.ndarray, X: np.ndarray, jacobian: bool):
        """Predicted frames, continuity residuals and (``jacobian``) their derivatives."""
        n, J, Ne = self.n, self.J, self.timing.exposure_steps
        y = np.empty((J, Ne, self.axes))
        e = np.empty((max(J - 1, 0), self.nx))
        T = np.zeros((J, Ne, 2, self.nx + self.n_plant)) if jacobian else None
        D = np.zeros((max(J - 1, 0), self.nx, self.n_plant)) if jacobian else None
        F = np.zeros((self.nx, self.nx))
        p = self.p
        for a, (model, t) in enumerate(zip(self.models, self.plant_theta(theta))):  # axes, not steps
            sens = axis_sensitivity(model, t, self.timing)
            lf = sens.lifted
            blk = slice(a * n, (a + 1) * n)
            xa, ua = X[:, blk], self.U[:, :, a]
            y[:, :, a] = xa @ lf.O[0].T + ua[:, :Ne] @ lf.Gc[0].T
            e[:, blk] = xa[1:] - (xa[:-1] @ lf.As.T + ua[:-1] @ lf.Bs.T)
            F[blk, blk] = lf.As
            if jacobian:
                T[:, :, a, blk] = lf.O[0]
                cols = slice(self.nx + a * p, self.nx + (a + 1) * p)
                T[:, :, a, cols] = (np.einsum("pin,jn->jip", sens.dO, xa)
                                    + np.einsum("pim,jm->jip", sens.dGc, ua[:, :Ne]))
                D[:, blk, a * p : (a + 1) * p] = (np.einsum("pmn,jn->jmp", sens.dAs, xa[:-1])
                                                  + np.einsum("pmk,jk->jmp", sens.dBs, ua[:-1]))
        H, W = self.camera.shape
        pos = np.clip(self.camera.positions(y), -FAR_OFF_SENSOR, max(H, W) + FAR_OFF_SENSOR)
        kernel = self.kernel_of(theta)
        mode, tf = self.camera.mode, self.timing.tf
        if not jacobian:
            img = render(pos, kernel, (H, W), tf, mode=mode) + self.camera.baseline
            return img, e, None, None, F
        if not self.kernel_names:
            img, Jimg = render(pos, kernel, (H, W), tf, tangents=T, mode=mode)
        else:  # K: d image / d (log f, log sx, log sy) of kernel.scaled(f, (sx, sy)), exact
            img, Jimg, K = render(pos, kernel, (H, W), tf, tangents=T, mode=mode, kernel_jacobian=True)
            if len(self.kernel_names) == 2:  # one isotropic width: d/d log s = d/d log sx + d/d log sy
                K = np.stack([K[:, 0], K[:, 1] + K[:, 2]], axis=1)
            Jimg = np.concatenate([Jimg, K], axis=1)
        return img + self.camera.baseline, e, Jimg, D, F

    def weights(self, img: np.ndarray) -> np.ndarray:
        cam = self.camera
        var = pixel_variance(img, read_noise=cam.read_noise, gain=cam.gain, bits=cam.bits, floor=1e-12)
        return np.where(self.valid, 1.0 / var, 0.0)

    def cost(self, img: np.ndarray, e: np.ndarray, w: np.ndarray) -> float:
        r = self.Y0 - img
        return 0.5 * float(np.sum(w * r * r)) + 0.5 * float(np.einsum("jm,mn,jn->", e, self.Qi, e))

    # the normal equations ----------------------------------------------------------------
    def normal(self, img, e, Jimg, D, F, w):
        """``(Hd, Ho, Hxt, Htt, gx, gt)``: the state blocks (diagonal (J, nx, nx), upper
        off-diagonal (J-1, nx, nx)), the coupling (J, nx, P), the parameters' block and the
        gradients (of minus the cost) of the Gauss-Newton normal equations."""
        nx, J = self.nx, self.J
        G = Jimg.reshape(J, Jimg.shape[1], -1)  # (J, nx + P, pixels)
        r = (self.Y0 - img).reshape(J, -1)
        wf = w.reshape(J, -1)
        Hj = np.einsum("jap,jbp->jab", G * wf[:, None, :], G)
        gj = np.einsum("jap,jp->ja", G, wf * r)
        Hd = Hj[:, :nx, :nx].copy()
        Hxt = Hj[:, :nx, nx:].copy()
        Htt = Hj[:, nx:, nx:].sum(axis=0)
        gx = gj[:, :nx].copy()
        gt = gj[:, nx:].sum(axis=0)
        Ho = np.zeros((max(J - 1, 0), nx, nx))
        if J > 1:  # the continuity terms: e_j depends on x_j (-F), x_{j+1} (I) and theta (-D_j)
            Qi, P = self.Qi, self.n_plant
            FtQi = F.T @ Qi
            Hd[:-1] += FtQi @ F
            Hd[1:] += Qi
            Ho[:] = -FtQi
            QD = np.einsum("mn,jnp->jmp", Qi, D)
            Hxt[:-1, :, :P] += np.einsum("mn,jnp->jmp", F.T, QD)
            Hxt[1:, :, :P] -= QD
            Htt[:P, :P] += np.einsum("jnp,jnq->pq", D, QD)
            Qe = e @ Qi
            gx[:-1] += Qe @ F
            gx[1:] -= Qe
            gt[:P] += np.einsum("jnp,jn->p", D, Qe)
        return Hd, Ho, Hxt, Htt, gx, gt


def _banded(Hd: np.ndarray, Ho: np.ndarray) -> np.ndarray:
    """The block-tridiagonal symmetric matrix of diagonal blocks ``Hd`` (J, m, m) and upper
    off-diagonal blocks ``Ho`` (J-1, m, m) in LAPACK's upper banded storage
    (``ab[u + i - k, k] = H[i, k]``, ``u = 2 m - 1``)."""
    J, m, _ = Hd.shape
    u = 2 * m - 1
    ab = np.zeros((u + 1, J * m))
    i, k = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
    up = i <= k
    base = (np.arange(J) * m)[:, None]
    rows, cols = base + i[up], base + k[up]
    ab[u + rows - cols, cols] = Hd[:, i[up], k[up]]
    if J > 1:
        rows, cols = base[:-1] + i.ravel(), base[:-1] + m + k.ravel()
        ab[u + rows - cols, cols] = Ho.reshape(J - 1, -1)
    return ab


def _solve(Hd, Ho, Hxt, Htt, gx, gt, lam: float):
    """The damped step ``(dx (J, nx), dtheta (P,))``, the Schur complement ``S`` and
    ``log det H`` of the (damped) normal matrix, ``log det H_xx + log det S``, by banded
    Cholesky and the Schur complement (the module's equations)."""
    J, nx, _ = Hd.shape
    Hd = Hd + lam * np.einsum("jii->ji", Hd)[:, :, None] * np.eye(nx)
    Htt = Htt + lam * np.diag(np.diag(Htt))
    ab = _banded(Hd, Ho)
    chol = cholesky_banded(ab)
    rhs = np.concatenate([Hxt.reshape(J * nx, -1), gx.reshape(-1, 1)], axis=1)
    Z = cho_solve_banded((chol, False), rhs)
    Hx = Hxt.reshape(J * nx, -1)
    S = Htt - Hx.T @ Z[:, :-1]
    factor = cho_factor(S)
    dt = cho_solve(factor, gt - Hx.T @ Z[:, -1])
    dx = Z[:, -1] - Z[:, :-1] @ dt
    logdet = 2.0 * float(np.sum(np.log(chol[-1])) + np.sum(np.log(np.abs(np.diag(factor[0])))))
    return dx.reshape(J, nx), dt, S, logdet


def _process_noise(value, nominal_Q: np.ndarray) -> np.ndarray | None:
    """``Q`` of ``process_noise``: None (chosen from the data: returns None), a positive
    factor of the IBE's ``Q``, or an (nx, nx) positive definite covariance."""
    nx = nominal_Q.shape[0]
    if value is None:
        return None
    if isinstance(value, numbers.Real) and not isinstance(value, bool):
        return number("identify: process_noise", value, positive=True) * nominal_Q
    Q = np.asarray(value, dtype=float) if isinstance(value, (np.ndarray, list, tuple)) else None
    if Q is None or Q.dtype.kind != "f":
        raise InvalidInputError(
            f"identify: process_noise must be None, a positive factor or an (nx, nx) covariance, got {value!r}",
            "identify: process_noise",
        )
    if Q.shape != (nx, nx) or not np.all(np.isfinite(Q)) or not np.allclose(Q, Q.T):
        raise InvalidValueError(
            f"identify: process_noise must be a finite symmetric ({nx}, {nx}) covariance, got shape {Q.shape}",
            "identify: process_noise",
        )
    if np.any(np.linalg.eigvalsh(Q) <= 0):
        raise InvalidValueError("identify: process_noise must be positive definite", "identify: process_noise")
    return 0.5 * (Q + Q.T)


def _start(rec: Recording, J: int, x0):
    """The IBE of the nominal model (its ``Q``) and the starting states: ``x0`` or its run."""
    from ..ibe import IBE  # the estimator sysid checks and starts from

    est = IBE(**rec.model_kwargs())
    if x0 is None:
        X = np.array(est.run(rec.frames[:J], rec.inputs[:J]).x_post, dtype=float)
    else:
        X = np.asarray(x0, dtype=float)
        if X.shape != (J, est.nx) or not np.all(np.isfinite(X)):
            raise InvalidValueError(
                f"identify: x0 must be finite of shape (frames, nx) = {(J, est.nx)}, got {X.shape}", "identify: x0"
            )
    return est.Q, X


def _check(recording, frames, plant, kernel, lag, max_iter) -> tuple[int, int]:
    if not isinstance(recording, Recording):
        raise InvalidInputError(f"identify: recording must be an estimators.Recording, got {recording!r}",
                                "identify: recording")
    J = recording.n_frames if frames is None else integer("identify: frames", frames, 2, recording.n_frames)
    if plant not in PLANTS:
        raise InvalidValueError(f"identify: plant must be one of {', '.join(PLANTS)}, got {plant!r}",
                                "identify: plant")
    if kernel not in KERNELS:
        raise InvalidValueError(f"identify: kernel must be 'scale', 'sampled' or None, got {kernel!r}",
                                "identify: kernel")
    if not isinstance(lag, (bool, np.bool_)):
        raise InvalidInputError(f"identify: lag must be True or False, got {lag!r}", "identify: lag")
    if lag and plant != "second_order":
        raise InvalidValueError(f"identify: lag=True identifies the mirror behind a lag (plant='second_order'), "
                                f"got plant={plant!r} (a canonical plant of order 3 holds a lag already)",
                                "identify: lag")
    return J, integer("identify: max_iter", max_iter, 1, 10_000)


def identify(
    recording: Recording,
    *,
    frames: int | None = None,
    plant: str = "second_order",
    kernel: str | None = "scale",
    lag: bool = False,
    process_noise=None,
    x0=None,
    max_iter: int = 100,
    tol: float = 1e-10,
) -> Identification:
    """Maximum-likelihood plant and kernel parameters from a recording's streaks.

    Args:
        recording: the frames, inputs and the nominal model to start from
            (:class:`~estimators.recording.archive.Recording`).
        frames: use the first ``frames`` frames (at least 2; None: all).
        plant: ``"second_order"``: per axis the natural frequency, damping ratio and DC gain
            in the nominal's coordinates (:mod:`estimators.sysid.model`); ``"canonical"``:
            per axis the observable canonical form's ``2 n`` coefficients ``a_0 .. a_{n-1}``,
            ``b_0 .. b_{n-1}`` of a nominal of any order ``n`` (observable from its output),
            with the physical figures derived from them
            (:attr:`~estimators.sysid.result.Identification.derived`).
        kernel: ``"scale"``: the recording's kernel scaled in brightness and width
            (``kernel.scaled(f, s)``; one width on a one-row sensor, two on a 2-D one);
            ``"sampled"``: the scale fit, then a :class:`~blur_env.kernel.SampledKernel`
            from the streaks at its paths and the plant and states refitted with it held,
            once or twice (:func:`~estimators.sysid.psf.identify_sampled`; the result's
            ``psf`` its uncertainty); None: the kernel is held as recorded.
        lag: the mirror behind a first-order actuator lag ``k p / (s + p)``: per axis the
            mirror's natural frequency, damping ratio, the DC gain and the lag's rate ``p``
            (rad/s, ``axis{a}.lag_rate``). The nominal must be third order, a mirror behind a
            lag (:class:`~estimators.sysid.model.LagModel`); a second-order nominal is
            refused (a lag state would change the state count, and with it every frame's
            ``x(j, 0)`` and the recording's states). Only with ``plant="second_order"``.
        process_noise: the covariance ``Q`` per frame period that ties consecutive frames.
            None (default): ``q`` times the IBE's default ``Q`` of the nominal model, ``q``
            chosen from the data by the evidence over :data:`PROCESS_NOISE_GRID` (the
            module's equations: about ``1e-4`` for a calibration without disturbance, the
            disturbance's own size under one). A positive number: that ``q`` (1 is the
            IBE's own tie). An (nx, nx) matrix: ``Q`` itself. A tie tighter than the IBE's
            is reached by continuation: fits with the IBE's ``Q`` divided by 100 a stage
            (by 10 on the grid), each starting from the last.
        x0: (frames, nx) starting states x(j, 0) (None: the default IBE's a posteriori
            states on the nominal model).
        max_iter: the most Levenberg-Marquardt iterations of each stage.
        tol: a stage stops when an accepted step's predicted decrease of the cost is below
            ``tol`` times the cost plus 1e-9 (absolute), or when no step lowers the cost.

    Returns:
        The :class:`~estimators.sysid.result.Identification`: the identified plants and
        camera, the parameters with their covariance from the Fisher information (the
        states marginalized), every frame's x(j, 0), the process noise used, the fit's
        ``chi2 / dof`` and the problems found.

    Warns:
        IdentificationWarning: a poor fit (``chi2 / dof`` above :data:`CHI2_LIMIT`, a
            parameter at its bound or undetermined, no convergence, an identified plant
            unstable while its nominal is stable, derived figures of repeated poles without a
            standard deviation), one warning per problem. An unstable identified plant is
            said once, by this warning (not also by the
            :class:`~blur_env.validation.ModelWarning` of its
            :class:`~blur_env.plant.Plant`).

    Raises:
        InvalidInputError: an argument of the wrong kind.
        InvalidValueError: an argument out of range, or a nominal plant the parametrization
            cannot take (:func:`~estimators.sysid.model.parametrization`: the field
            ``recording.plants[a]``).
        IdentificationError: (a ValueError) the Fisher information is singular or
            degenerate (the frames do not determine the parameters: a spot that never
            moves, a sensor it never reaches).
        ValueError: with ``kernel="sampled"``, the streaks at the identified paths do not
            determine the table or show no spot
            (:func:`~estimators.sysid.psf.psf_from_streaks`).
    """
    J, max_iter = _check(recording, frames, plant, kernel, lag, max_iter)
    tol = number("identify: tol", tol, positive=True)
    if kernel == "sampled":  # the scale fit and the table from the streaks, alternated (sysid.psf)
        from .psf import identify_sampled

        result = identify_sampled(identify, recording, frames=J, plant=plant, lag=lag, process_noise=process_noise,
                                  x0=x0, max_iter=max_iter, tol=tol)
        for problem in result.problems:
            warnings.warn(IdentificationWarning(f"identify: {problem}", "identify"), stacklevel=2)
        return result
    period = recording.timing.frame_steps * recording.timing.tf
    models = [parametrization(p, plant, bool(lag), f"recording.plants[{a}]", period)
              for a, p in enumerate(recording.plants)]
    nominal_Q, X = _start(recording, J, x0)
    Q = _process_noise(process_noise, nominal_Q)
    theta = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ModelWarning)  # a trial step may pass an unstable plant
        if Q is None:
            fit = _fit_process_noise(recording, J, models, kernel, nominal_Q, X, max_iter, tol)
        else:
            iterations = 0
            for stage in _stages(nominal_Q, Q):
                prob = _Problem(recording, J, models, kernel, stage)
                if theta is None:
                    theta = _theta0(models, prob)
                theta, X, record = _levenberg_marquardt(prob, theta, X, max_iter, tol)
                iterations += record["iterations"]
            fit = (prob, theta, X, dict(record, iterations=iterations))
        result = _result(recording, *fit, nominal_Q)  # its plants' ModelWarning: said among the problems
    for problem in result.problems:
        warnings.warn(IdentificationWarning(f"identify: {problem}", "identify"), stacklevel=2)
    return result


def _theta0(models: list[Parametrization], prob: _Problem) -> np.ndarray:
    """The nominal's parameters: every axis's, the kernel's factors 1 (logs 0)."""
    return np.concatenate([m.theta0 for m in models] + [np.zeros(len(prob.kernel_names))])


def _fit_process_noise(rec: Recording, J: int, models, kernel, nominal_Q, X, max_iter: int, tol: float):
    """The fit at the process noise of the largest evidence (module docstring).

    The grid's fits run loose to tight, each from the last, all of them (a loose tie may land
    in a local minimum that a tighter one leaves: the evidence need not rise steadily past
    its best); a best at the grid's loosest point goes on loosening by 10 while the
    evidence falls. Then one fit at the
    vertex of the parabola in ``log q`` through the best point and its neighbours, from
    the best's solution and from the neighbour's on the vertex's side, is kept where its
    evidence is better. Returns ``(problem,
    theta, X, record)`` of the chosen fit, ``record["iterations"]`` the fits' total.
    """
    count = [0]

    def fit(log_q: float, theta, X):
        prob = _Problem(rec, J, models, kernel, 10.0**log_q * nominal_Q)
        theta, X, record = _levenberg_marquardt(prob, _theta0(models, prob) if theta is None else theta, X,
                                                max_iter, tol)
        count[0] += record["iterations"]
        return {"log_q": log_q, "prob": prob, "theta": theta, "X": X, "record": record,
                "evidence": record["evidence"]}

    fits = []
    for q in PROCESS_NOISE_GRID:
        fits.append(fit(math.log10(q), fits[-1]["theta"] if fits else None, fits[-1]["X"] if fits else X))
    while min(fits, key=lambda f: f["evidence"]) is fits[0] and fits[0]["log_q"] < _MAX_LOG_Q:
        fits.insert(0, fit(fits[0]["log_q"] + 1.0, fits[0]["theta"], fits[0]["X"]))
    i = min(range(len(fits)), key=lambda k: fits[k]["evidence"])
    best = fits[i]
    if 0 < i < len(fits) - 1:
        e0, e1, e2 = (fits[k]["evidence"] for k in (i - 1, i, i + 1))
        curvature = e0 - 2.0 * e1 + e2  # the grid is uniform in log q, a step of 1
        if curvature > 0:  # the vertex lies between the neighbours: e1 is the smallest
            vertex = best["log_q"] + 0.5 * (e0 - e2) / curvature * (fits[i - 1]["log_q"] - best["log_q"])
            side = fits[i - 1] if vertex > best["log_q"] else fits[i + 1]
            for start in (best, side):  # two starts: the rugged cost has local minima
                trial = fit(vertex, start["theta"], start["X"])
                if trial["evidence"] < best["evidence"]:
                    best = trial
    return best["prob"], best["theta"], best["X"], dict(best["record"], iterations=count[0])


#: The loosest process noise the evidence search tries, ``log10 q``.
_MAX_LOG_Q = 4.0


#: The continuation's factor between stages of the process noise.
_STAGE_FACTOR = 100.0


def _stages(start: np.ndarray, final: np.ndarray) -> list[np.ndarray]:
    """The process noises of the continuation: from the IBE's ``Q`` down by
    :data:`_STAGE_FACTOR` a stage to the final one (only the final one when it is not
    tighter): a loose tie lets every frame's state settle on its own streak before a tight
    one makes the cost as rugged as a single shooting over the whole recording."""
    ratio = float(np.max(np.linalg.eigvalsh(np.linalg.solve(final, start))))  # how much tighter the final one is
    stages = []
    k = 0
    while ratio / _STAGE_FACTOR**k > _STAGE_FACTOR:
        stages.append(start / _STAGE_FACTOR**k)
        k += 1
    return [*stages, final]


def _levenberg_marquardt(prob: _Problem, theta, X, max_iter: int, tol: float):
    img, e, Jimg, D, F = prob.evaluate(theta, X, True)
    w = prob.weights(img)
    cost = prob.cost(img, e, w)
    lam, converged, it = 1e-3, False, 0
    while it < max_iter:  # iterations, each one batched over every frame
        it += 1
        normal = prob.normal(img, e, Jimg, D, F, w)
        accepted = False
        while lam <= _MAX_LAMBDA:
            try:
                dx, dt, _, _ = _solve(*normal, lam)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            decrease = 0.5 * (float(np.sum(dx * normal[4])) + float(dt @ normal[5]))
            theta_new, X_new = theta + dt, X + dx
            if prob.admissible(theta_new):
                img_n, e_n, _, _, _ = prob.evaluate(theta_new, X_new, False)
                cost_n = prob.cost(img_n, e_n, w)
                if np.isfinite(cost_n) and cost_n < cost:
                    accepted = True
                    break
            lam *= 4.0
        if not accepted:
            converged = True  # no step lowers the cost: a minimum to the solver's precision
            break
        theta, X = theta_new, X_new
        lam = max(lam / 3.0, 1e-9)
        img, e, Jimg, D, F = prob.evaluate(theta, X, True)
        w = prob.weights(img)
        cost = prob.cost(img, e, w)
        if decrease <= tol * cost + 1e-9:
            converged = True
            break
    normal = prob.normal(img, e, Jimg, D, F, w)
    try:
        _, _, S, logdet = _solve(*normal, 0.0)
        cov = np.linalg.inv(S)
    except np.linalg.LinAlgError as exc:
        raise IdentificationError("identify: the Fisher information is singular: the frames do not determine "
                                  "every parameter (does the spot move, and stay on the sensor?)") from exc
    chi2 = 2.0 * cost
    tie = float(np.einsum("jm,mn,jn->", e, prob.Qi, e))  # the continuity residuals' part
    # the evidence (module docstring): the cost, the pixels' and the tie's normalizations and
    # the Laplace volume of the states and parameters
    evidence = (cost - 0.5 * float(np.sum(np.log(w[prob.valid]))) + 0.5 * (prob.J - 1) * prob.logdet_Q
                + 0.5 * logdet)
    return theta, X, {"cost": cost, "iterations": it, "converged": converged, "cov": 0.5 * (cov + cov.T),
                      "chi2": chi2, "tie": tie, "evidence": evidence}


def _result(rec: Recording, prob: _Problem, theta, X, record, nominal_Q) -> Identification:
    names, values, scale = [], [], []
    for a, (model, t) in enumerate(zip(prob.models, prob.plant_theta(theta))):
        for name, v in zip(model.names, t):
            names.append(f"axis{a}.{name}")
            values.append(float(v))
            scale.append(1.0)
    for name, v in zip(prob.kernel_names, theta[prob.n_plant :]):
        names.append(name)  # a factor of the recording's kernel: reported as exp(log), by the delta method
        values.append(math.exp(float(v)))
        scale.append(math.exp(float(v)))
    jac = np.diag(scale)
    cov = jac @ record["cov"] @ jac
    _degenerate(names, cov)
    dof = prob.n_valid + (prob.J - 1) * prob.nx - (prob.J * prob.nx + prob.n_theta)
    chi2_dof = record["chi2"] / dof if dof > 0 else float("nan")
    ties = (prob.J - 1) * prob.nx
    tie_dof = record["tie"] / ties if ties else float("nan")
    ratio = np.linalg.solve(nominal_Q, prob.Q)  # q where Q = q Q_ibe, else None
    q = float(ratio[0, 0]) if np.allclose(ratio, ratio[0, 0] * np.eye(len(ratio)), rtol=1e-9) else None
    plants = tuple(m.plant(t) for m, t in zip(prob.models, prob.plant_theta(theta)))
    camera = dataclasses.replace(rec.camera, kernel=prob.kernel_of(theta))
    checks = _checks(prob, theta, np.array(values))
    problems = _problems(names, np.array(values), cov, checks, chi2_dof, bool(record["converged"]))
    derived = _derived(prob, theta, cov)
    problems += _no_std_problems(derived)
    if ties and record["tie"] > chi2_distribution.isf(TIE_P_VALUE, ties):
        problems.insert(1 if chi2_dof > CHI2_LIMIT else 0,
                        f"the continuity residuals x(j+1, 0) - As x(j, 0) - Bs u(j) are {tie_dof:.3g} times their "
                        f"process noise's variance (chi2 {record['tie']:.4g} over {ties}, probability below "
                        f"{TIE_P_VALUE:g}): the process noise is too small for the recording, which puts a "
                        f"disturbance down to the plant (process_noise=None chooses it from the data)")
    return Identification(
        plants=plants, camera=camera, timing=rec.timing, axes=rec.axes, names=tuple(names),
        values=np.array(values), cov=cov, x0=X, cost=float(record["cost"]),
        iterations=int(record["iterations"]), converged=bool(record["converged"]), frames=prob.J,
        chi2_dof=float(chi2_dof), dof=int(dof), tie_chi2=float(tie_dof), process_noise=q, Q=prob.Q,
        problems=tuple(problems), parametrization=prob.kind, **derived,
    )


def _derived(prob: _Problem, theta: np.ndarray, cov: np.ndarray) -> dict:
    """The physical figures derived from every axis's parameters (``axis{a}.<name>``, the
    parametrization's :meth:`~estimators.sysid.model.Parametrization.derived`) and their
    covariance by the delta method, ``G cov G^T``."""
    names, values, rows = [], [], []
    p = prob.p
    for a, (model, t) in enumerate(zip(prob.models, prob.plant_theta(theta))):
        dn, dv, dj = model.derived(t)
        names += [f"axis{a}.{n}" for n in dn]
        values += [float(v) for v in dv]
        G = np.zeros((len(dn), cov.shape[0]))
        G[:, a * p:(a + 1) * p] = dj
        rows.append(G)
    G = np.vstack(rows)
    return {"derived_names": tuple(names), "derived_values": np.array(values), "derived_cov": G @ cov @ G.T}


def _no_std_problems(derived: dict) -> list[str]:
    """The problem of derived figures without a standard deviation (a repeated pole's: NaN
    rows of :meth:`~estimators.sysid.model.CanonicalModel.derived`), none when every one has it."""
    no_std = [n for n, v in zip(derived["derived_names"], np.diag(derived["derived_cov"])) if not np.isfinite(v)]
    if not no_std:
        return []
    return [f"{', '.join(no_std)}: repeated poles: their figures have no delta-method std (NaN)"]


def _checks(prob: _Problem, theta: np.ndarray, values: np.ndarray) -> dict:
    """Per parameter the nominal value, whether it is bounded below by 0 and the standard
    deviation above which it is undetermined (the parametrization's
    :meth:`~estimators.sysid.model.Parametrization.std_limits`; a kernel factor's
    :data:`UNDETERMINED` times its value), and the axes whose identified plant is unstable."""
    nominal, bounded, limits, reasons, unstable = [], [], [], [], []
    for a, (model, t) in enumerate(zip(prob.models, prob.plant_theta(theta))):
        nominal += list(model.theta0)
        bounded += [i in model.bounded for i in range(model.size)]
        limits += list(model.std_limits(t, UNDETERMINED))
        reasons += [model.limit_reason(i, UNDETERMINED) for i in range(model.size)]
        if model.unstable(t):
            unstable.append((a, np.linalg.eigvals(model.matrices(t)[0])))
    k = len(prob.kernel_names)
    return {"nominal": np.array(nominal + [1.0] * k), "bounded": np.array(bounded + [False] * k, dtype=bool),
            "limits": np.array(limits + list(UNDETERMINED * np.abs(values[prob.n_plant:]))), "unstable": unstable,
            "reasons": reasons + [f"{UNDETERMINED:g} times its value"] * k}


def _degenerate(names: list[str], cov: np.ndarray) -> None:
    """Raise :class:`IdentificationError` when the covariance is not finite and positive, or
    the parameters' correlation matrix has a condition number above :data:`MAX_CONDITION`."""
    var = np.diag(cov)
    if not (np.all(np.isfinite(cov)) and np.all(var > 0)):
        raise IdentificationError("identify: the Fisher information is singular: the frames do not determine "
                                  "every parameter (does the spot move, and stay on the sensor?)")
    d = 1.0 / np.sqrt(var)
    eig = np.linalg.eigvalsh(cov * d[:, None] * d[None, :])
    if not eig[0] > eig[-1] / MAX_CONDITION:
        weakest = np.linalg.eigh(cov * d[:, None] * d[None, :])[1][:, -1]
        parts = ", ".join(names[i] for i in np.argsort(-np.abs(weakest))[:3])
        raise IdentificationError(
            f"identify: the Fisher information is degenerate (condition number {eig[-1] / max(eig[0], 1e-300):.3g} "
            f"of the parameters' correlation, above {MAX_CONDITION:g}): the frames do not show a combination of "
            f"{parts} (does the spot move, and stay on the sensor?)"
        )


def _problems(names, values, cov, checks: dict, chi2_dof: float, converged: bool) -> list[str]:
    """What makes a fit poor (module docstring), one sentence each; ``checks`` is
    :func:`_checks`'s."""
    out = []
    if chi2_dof > CHI2_LIMIT:
        out.append(f"the model does not fit the frames: chi2 per degree of freedom {chi2_dof:.4g}, above "
                   f"{CHI2_LIMIT:g} (1 when it fits; a kernel of another shape, light the camera model does not "
                   f"have, a disturbance the process noise does not cover?)")
    for a, poles in checks["unstable"]:
        worst = poles[int(np.argmax(poles.real))]
        out.append(f"axis {a}'s identified plant is unstable (its pole {worst:.4g} has a positive real part) while "
                   f"the nominal is stable: the frames do not pin its poles down (fewer parameters, more frames?)")
    std = np.sqrt(np.diag(cov))
    nominal = checks["nominal"]
    for i, name in enumerate(names):
        if checks["bounded"][i] and values[i] < BOUND_FRACTION * nominal[i]:
            out.append(f"{name} = {values[i]:.3g} {NOT_SHOWN[1]} ({values[i] / nominal[i]:.2g} times the "
                       f"nominal's {nominal[i]:.4g}): the fit ran to the edge of the admissible plants; the "
                       f"frames do not show this plant")
            continue
        limit = checks["limits"][i]
        if std[i] > limit:
            out.append(f"{name} = {values[i]:.4g} +- {std[i]:.3g} {NOT_SHOWN[0]} (standard deviation above "
                       f"{limit:.3g}: {checks['reasons'][i]})")
    if not converged:
        out.append("the fit did not converge within max_iter iterations per stage")
    return out
