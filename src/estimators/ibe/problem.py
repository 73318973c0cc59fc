"""The IBE's MAP cost over a window of frames, and its Gauss-Newton pieces, for one fit or many.

Over a window of K frames the cost of ``z = [theta, c, nu]`` (the state at the window's
first frame start, the background's coefficients and the kernel's free nuisance, its log
brightness and log width scales) is::

    1/2 (z - zbar)^T Lambda (z - zbar) + sum_m sum_eta rho( (Y_m - C_hat_m(theta; nu) - b(c)) / sigma_m )

``C_hat_m(theta; nu)`` renders the streak with the camera's kernel scaled by
``exp(nu)`` (:func:`nuisance_kernel`); its Jacobian's nuisance columns ``d C_hat / d nu``
come from the renderer (:func:`nuisance_frames`). The solver sees ``z = [theta, c]`` with
``c`` the secondary unknowns, the background's and the nuisance's together (``nb`` of them):
far from the minimum the state moves alone, near it they all move.

(:mod:`estimators.ibe.estimator`). :class:`MapModel` holds what the cost needs of an
estimator (its camera, lifted plant, background basis, weights and loss); a problem holds
one solve's data: the frames, their valid pixels, the affine exposed outputs of the window
and the prior. Two problems serve one protocol, the arithmetic the solver
(:class:`~estimators.ibe.solver.GaussNewton`) calls with a leading env axis (``e``: the
rows of the envs at hand):

- :class:`WindowProblem`: one window (one env): its shortcuts (one frame, every pixel valid,
  one weight for all) make a single fit fast;
- :class:`BatchProblem`: B windows of one model and one length, stacked: the streaks and
  Jacobians of all envs rendered together, the normal equations formed and solved as stacked
  arrays.

Every decision of a solve (which step, how far, when to stop) is the solver's, made once for
both; the problems only compute. The rules the two share are written once, as vectorized
functions both call with their env axis (one env: a row of one): the pixels' weights
(:meth:`MapModel.weights`), the loss's cost (:meth:`_Problem.data_cost`), the expected cost
(:func:`expected_cost`), a degenerate system's step (:func:`settled_steps`, after the Jacobi
scaling of :func:`jacobi_scaled`), a trial's range (:func:`trials_in_range`) and what makes a
prior one on the state (:func:`on_state`). The arithmetic around them keeps each problem's
own order of operations, so that a fit is the same to the last bit whichever way it ran
before (the batched sums round differently from the single ones: a batched fit is the
single fit up to rounding).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from blur_env.camera import Camera
from blur_env.noise import pixel_variance
from blur_env.rendering import render

from ..core.lifting import Lifted
from ..core.streak import FAR_OFF_SENSOR, position_tangents, predict_frames, window_affine
from .background import SplineBackground
from .settings import GaussNewtonSettings

__all__ = ["Entry", "MapModel", "nuisance_kernel", "nuisance_frames", "scaled_kernel", "assemble_system",
           "WindowProblem", "BatchProblem", "scaled_solve", "jacobi_scaled", "settled_steps", "trials_in_range",
           "expected_cost", "on_state", "huber_weights", "huber_rho"]

#: Frames rendered per call of a batch: a few share a call's overhead; more make temporaries
#: of over a megabyte, which the allocator maps afresh (page faults) and which spill out of
#: the cache (measured at 256 envs: 4 gives about 1.2x the wrapper's rate of 8).
RENDER_CHUNK = 4
#: The nuisance's log scales are held within +-NUISANCE_LIMIT (a factor 3 of brightness or
#: width): a trial beyond is out of range (its step shortened), and the kernel is never
#: rendered beyond (a wild width would make every render cost the whole sensor).
NUISANCE_LIMIT = float(np.log(3.0))


#: Per thread, the last one-frame window's affine map, the last nuisance kernel and the last
#: prediction rendered without its Jacobian (:func:`_one_frame_affine`, :meth:`_Problem.kernel`,
#: :meth:`WindowProblem.residual`): an update with the unknown background builds several
#: problems of its one frame (the fit's, the light test's, the static map's), which would
#: otherwise make each anew (without a background there is one: nothing is kept). Per
#: thread: estimators updated on threads of their own share nothing.
_LAST = threading.local()


def _one_frame_affine(lifted: Lifted, us: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``window_affine(lifted, us[None])`` and its position tangents (read only), the last
    ones kept per thread and given again for the same plant (the same object) and equal
    inputs: the same arrays, bit for bit, as made anew."""
    us = np.asarray(us, dtype=float)
    last = getattr(_LAST, "affine", None)
    if last is not None and last[0] is lifted and last[1].shape == us.shape and np.array_equal(last[1], us):
        return last[2], last[3], last[4]
    M, c_out = window_affine(lifted, us[None])
    T = position_tangents(M)
    for v in (M, c_out, T):
        v.setflags(write=False)
    _LAST.affine = (lifted, us.copy(), M, c_out, T)
    return M, c_out, T


@dataclass
class Entry:
    """A frame of an IBE's window, with the prior the filter had when it arrived (its
    arrival cost).

    Attributes:
        Y: the frame (H, W), masked pixels NaN.
        us: the inputs of its period (N, axes).
        zbar: the prior mean of ``z = [x, c, nu]`` at its start, or None (no prior at all).
        info: the prior information (nz, nz), or None.
        cold: its prior is the start-up's (the cold prior of the background, the
            disturbance model's, slow tones held, the nuisance held), not a propagated one.
        held: its prior holds the nuisance at its carried estimate (a cold start's, or the
            first frame's after a reset): the fit's covariance is the consider covariance
            (the nuisance's carried uncertainty in the state's).
        explained: a cold entry whose frame's light is the model's (no stray light that
            would trade with the spot's brightness and width): a contest's two-frame fit
            frees the nuisance on it.
        extra: the covariance its prior took on beyond the propagation ``F P_post F^T + Q``
            of the last fit (a tone's phase diffusion), or None: the arrival prior the
            window's smoothing gives the frame keeps it (``IBE._passed``).
        carried: its background's prior mean was carried on the light's motion (a
            forecast no propagation of an earlier frame's holds): it keeps its own prior.
    """

    Y: np.ndarray
    us: np.ndarray
    zbar: np.ndarray | None
    info: np.ndarray | None
    cold: bool = False
    held: bool = False
    explained: bool = True
    extra: np.ndarray | None = None
    carried: bool = False


@dataclass(frozen=True, eq=False)
class MapModel:
    """What the MAP cost needs of an IBE: fixed at its construction, shared by its solves.

    Attributes:
        camera: the estimator's camera (its geometry, kernel, noise and known light).
        lifted: the lifted plant (the exposed outputs of a window).
        background: the unknown background's spline basis, or None.
        weighting: ``"camera"`` (each pixel's variance at the prediction) or ``"uniform"``.
        loss: ``"l2"`` or ``"huber"``; huber_delta: Huber's threshold in noise sigmas.
        noise_std: the noise sigma at the background level (the uniform weight's).
        var_floor: the pixel variance's floor (a noise-free camera's weights).
        solver: the Gauss-Newton settings of every solve of this model.
        nuisance: the kernel's free nuisance components ``nn``: 0 (none: the camera's
            kernel as it is), 2 (``[log f, log s]``, one isotropic width scale) or 3
            (``[log f, log sx, log sy]``).
    """

    camera: Camera
    lifted: Lifted
    background: SplineBackground | None
    weighting: str
    loss: str
    huber_delta: float
    noise_std: float
    var_floor: float
    solver: GaussNewtonSettings
    nuisance: int = 0

    # derived once (every solve reads them)
    @cached_property
    def nx(self) -> int:
        """The state's dimension."""
        return self.lifted.nx

    @cached_property
    def nbg(self) -> int:
        """The background's coefficients (0 without one)."""
        return 0 if self.background is None else self.background.nb

    @cached_property
    def nn(self) -> int:
        """The nuisance's components (0 without one)."""
        return int(self.nuisance)

    @cached_property
    def nb(self) -> int:
        """The secondary unknowns ``c``: the background's coefficients and the nuisance."""
        return self.nbg + self.nn

    @cached_property
    def tf(self) -> float:
        """The fast step (s)."""
        return self.lifted.timing.tf

    @cached_property
    def spot_width(self) -> float:
        """The smallest kernel sigma (px): the spot's width, the unit of a path's move."""
        return float(np.min(self.camera.kernel.std))

    @cached_property
    def uniform_weight(self) -> float:
        """The one pixel weight of ``weighting="uniform"``: the noise's at the background."""
        return 1.0 / max(self.noise_std**2, self.var_floor)

    def batch_key(self) -> tuple:
        """What the solves of a batch share (:class:`BatchProblem` takes it from the first
        request's model): the camera (the same object), the fast step, the shapes, the
        background basis (its shape and functions per axis, which fix it), the weights, the
        loss, the solver's settings and the nuisance's components."""
        bg = self.background
        return (id(self.camera), self.tf, self.nx, self.nb, self.weighting, self.loss, self.huber_delta,
                self.var_floor, self.solver, None if bg is None else (bg.shape, bg.nbx, bg.nby), self.nn)

    def valid(self, frames: np.ndarray) -> np.ndarray:
        """Pixels in the cost: finite and below the ADC's full scale (NaN compares False)."""
        if self.camera.bits is not None:
            return frames < self.camera.saturation
        return np.isfinite(frames)

    def variance(self, expected) -> np.ndarray:
        """The camera's pixel variance at ``expected`` counts, floored."""
        cam = self.camera
        return pixel_variance(expected, read_noise=cam.read_noise, gain=cam.gain, bits=cam.bits,
                              floor=self.var_floor)

    def weights(self, pred, valid=None) -> np.ndarray:
        """The pixels' inverse variances ``W0 = 1 / sigma^2`` at the prediction ``pred`` (any
        shape): the camera's noise there (``weighting="camera"``) or one for all
        (``"uniform"``); zero where ``valid`` (``pred``'s shape) is False (None: every pixel
        is valid)."""
        if self.weighting == "uniform":
            w = np.full(np.shape(pred), self.uniform_weight)
        else:
            w = 1.0 / self.variance(pred)
        return w if valid is None else np.where(valid, w, 0.0)


def huber_weights(r, wb, delta: float):
    """Iteratively reweighted least squares under Huber's loss: ``W0 rho'(s) / s`` at the
    standardized residual ``s = |r| sqrt(W0)``: ``W0`` within ``delta``, ``W0 delta / s``
    beyond (an outlier's pull is bounded)."""
    z = np.abs(r) * np.sqrt(wb)
    return wb * np.where(z > delta, delta / np.maximum(z, 1e-300), 1.0)


def huber_rho(r, wb, delta: float):
    """Huber's ``rho(s)`` per pixel: ``s^2 / 2`` within ``delta``, ``delta s - delta^2 / 2``
    beyond; ``s = |r| sqrt(W0)``."""
    z = np.abs(r) * np.sqrt(wb)
    return np.where(z <= delta, 0.5 * z * z, delta * z - 0.5 * delta * delta)


def scaled_kernel(kernel, flux: float, width):
    """``kernel.scaled(flux, width)`` (:meth:`blur_env.kernel.Kernel.scaled`: the brightness
    times ``flux``, the PSF stretched by ``width``, a scalar or a pair (sx, sy))."""
    return kernel.scaled(flux, width)


def nuisance_kernel(kernel, nu):
    """The kernel of the nuisance ``nu`` (nn,): ``kernel`` scaled by brightness ``exp(nu[0])``
    and width ``exp(nu[1])`` (nn = 2, isotropic) or ``(exp(nu[1]), exp(nu[2]))`` (nn = 3),
    each log scale clipped to +-:data:`NUISANCE_LIMIT`; ``kernel`` itself at ``nu = 0``."""
    nu = np.clip(np.asarray(nu, dtype=float), -NUISANCE_LIMIT, NUISANCE_LIMIT)
    if not nu.any():
        return kernel
    e = np.exp(nu)
    return scaled_kernel(kernel, float(e[0]), float(e[1]) if len(nu) == 2 else (float(e[1]), float(e[2])))


def nuisance_frames(camera: Camera, kernel, tf: float, pos, T, nn: int, jacobian: bool):
    """Frames of ``kernel`` (the nuisance's: :func:`nuisance_kernel`) along the spot
    positions ``pos`` (..., Ne, 2), the camera's known background added, and with
    ``jacobian`` their derivative ``J`` (..., nx + nn, H, W): the state's columns through
    the position tangents ``T`` (..., Ne, 2, nx), then the nuisance's ``d C_hat / d nu``.

    The nuisance's columns: ``d/d log f`` is the streak itself (the image is linear in the
    brightness) and ``d/d log s`` the renderer's kernel Jacobian ``K`` (the sum of its
    ``log sx`` and ``log sy`` columns for one isotropic scale).

    Returns:
        ``(frames, J)``; ``J`` is None without ``jacobian``.
    """
    shape, mode = camera.shape, camera.mode
    if not jacobian:
        return render(pos, kernel, shape, tf, mode=mode, tol=1e-9) + camera.baseline, None
    img, Jx, Kk = render(pos, kernel, shape, tf, tangents=T, mode=mode, tol=1e-9, kernel_jacobian=True)
    # one copy into J: the state's columns, then the nuisance's (one isotropic width: the sum)
    J = np.concatenate([Jx, Kk] if nn == 3 else [Jx, Kk[..., :1, :, :], Kk[..., 1:2, :, :] + Kk[..., 2:3, :, :]],
                       axis=-3)
    img += camera.baseline
    return img, J


def assemble_system(Haa, ga, Hac=None, gc=None, Hcc=None, *, nx: int):
    """The Gauss-Newton system over ``z = [theta, c, nu]`` from its blocks: ``Haa`` (..., na,
    na) and ``ga`` (..., na) over the image's own unknowns ``a = [theta, nu]`` (na = nx + nn),
    ``Hac`` (..., na, nbg) and ``gc`` (..., nbg) their coupling to the background's ``c``,
    ``Hcc`` (..., nbg, nbg) its Gram. Without the background blocks: ``(Haa, ga)``
    (``a`` is ``z`` then)."""
    if Hac is None:
        return Haa, ga
    na, nbg = ga.shape[-1], gc.shape[-1]
    nz = na + nbg
    H = np.empty(Haa.shape[:-2] + (nz, nz))
    g = np.empty(ga.shape[:-1] + (nz,))
    HacT = np.swapaxes(Hac, -1, -2)
    if na == nx:  # no nuisance: [theta, c]
        H[..., :nx, :nx], H[..., :nx, nx:], H[..., nx:, :nx], H[..., nx:, nx:] = Haa, Hac, HacT, Hcc
        g[..., :nx], g[..., nx:] = ga, gc
        return H, g
    # z = [theta, c, nu]: a's two parts (theta, nu) around c, block by block (slices, no
    # fancy index: these systems are small and assembled every iteration)
    t, n, c = slice(0, nx), slice(nx + nbg, nz), slice(nx, nx + nbg)
    at, an = slice(0, nx), slice(nx, na)
    for rows, ar in ((t, at), (n, an)):
        H[..., rows, t], H[..., rows, n] = Haa[..., ar, at], Haa[..., ar, an]
        H[..., rows, c], H[..., c, rows] = Hac[..., ar, :], HacT[..., :, ar]
        g[..., rows] = ga[..., ar]
    H[..., c, c] = Hcc
    g[..., c] = gc
    return H, g


def jacobi_scaled(H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Systems ``H`` (..., k, k) scaled to a unit diagonal, ``D^-1 H D^-1`` with
    ``D = sqrt(diag H)`` (1 where the diagonal is zero: an unknown nothing constrains):
    returns ``(Hs, D)``."""
    D = np.sqrt(np.einsum("...ii->...i", H))
    D = np.where(D == 0, 1.0, D)
    return H / (D[..., :, None] * D[..., None, :]), D


def scaled_solve(H: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``H^-1 g`` for one system with Jacobi scaling (:func:`jacobi_scaled`; least squares
    if singular)."""
    Hs, D = jacobi_scaled(H)
    try:
        return np.linalg.solve(Hs, g / D) / D
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(Hs, g / D, rcond=None)[0] / D


def settled_steps(step: np.ndarray, m2: np.ndarray, nz: int) -> tuple[np.ndarray, np.ndarray]:
    """The steps (n, k) of n systems in their first k unknowns, zero padded to (n, nz) (the
    rest held), and their squared lengths ``m2`` (n,); a degenerate system's (a step or a
    length that is not finite) is zero: the iterate stays put."""
    bad = ~(np.isfinite(step).all(axis=1) & np.isfinite(m2))
    if bad.any():
        step, m2 = np.where(bad[:, None], 0.0, step), np.where(bad, 0.0, m2)
    if step.shape[1] == nz:
        return step, m2
    out = np.zeros((len(step), nz))
    out[:, : step.shape[1]] = step
    return out, m2


def trials_in_range(theta: np.ndarray, c: np.ndarray, outputs, nn: int = 0) -> np.ndarray:
    """Whether each trial ``(theta, c)`` (n, nx), (n, nb) is finite and its spot within the
    rendered range, every exposed output (``outputs(theta)``, (n, ...)) below
    :data:`~estimators.core.streak.FAR_OFF_SENSOR` (beyond it the cost is flat: "no rise"
    means nothing), and its nuisance (the last ``nn`` of ``c``) within
    +-:data:`NUISANCE_LIMIT`: (n,). A non-finite state's outputs are not computed (zero in
    its place)."""
    finite_theta = np.isfinite(theta)
    finite = finite_theta.all(axis=1) & np.isfinite(c).all(axis=1)
    if nn:
        with np.errstate(invalid="ignore"):
            finite &= (np.abs(c[:, c.shape[1] - nn :]) <= NUISANCE_LIMIT).all(axis=1)
    with np.errstate(over="ignore", invalid="ignore"):
        y = outputs(theta if finite_theta.all() else np.where(finite_theta, theta, 0.0))
        return finite & (np.abs(y).max(axis=tuple(range(1, y.ndim))) < FAR_OFF_SENSOR)


def expected_cost(n_valid) -> np.ndarray:
    """The data cost at the truth on average: half a unit per valid pixel (at least one
    pixel's), for the counts ``n_valid`` (n,)."""
    return 0.5 * np.maximum(n_valid, 1.0)


def on_state(info: np.ndarray, nx: int) -> np.ndarray:
    """Whether each prior information (..., nz, nz) bears on the state (its first ``nx``
    unknowns), not only on the background: a tracked solve, which starts near."""
    return np.any(info[..., :nx, :nx] != 0, axis=(-2, -1))


class _Problem:
    """What both problems share: the model's constants and the rules of the loss (the
    IRLS weights, the data cost), over each problem's per-env sums."""

    def __init__(self, model: MapModel):
        self.model = model
        self.camera, self.tf = model.camera, model.tf
        self.nx, self.nb, self.bg = model.nx, model.nb, model.background
        self.nbg, self.nn = model.nbg, model.nn  # the background's and the nuisance's parts of nb
        self._kernel_of: tuple[bytes, object] | None = None  # the last nuisance's kernel
        self.weighting, self.loss, self.delta = model.weighting, model.loss, model.huber_delta
        self.w_uniform = model.uniform_weight
        self.spot_width = model.spot_width

    def kernel(self, nu):
        """:func:`nuisance_kernel` of the nuisance ``nu`` (nn,), the last one's kept (per
        problem, and per thread across problems of one camera kernel): a solve renders many
        iterates with the nuisance unchanged (the state's steps alone), and the problems of
        one update render the same nuisance again."""
        key = np.asarray(nu, dtype=float).tobytes()
        if self._kernel_of is None or self._kernel_of[0] != key:
            base = self.camera.kernel
            last = getattr(_LAST, "kernel", None)
            if last is not None and last[0] is base and last[1] == key:
                self._kernel_of = (key, last[2])
            else:
                self._kernel_of = (key, nuisance_kernel(base, nu))
                _LAST.kernel = (base, key, self._kernel_of[1])
        return self._kernel_of[1]

    def irls_weights(self, r, wb):
        """``W = W0 rho'(s) / s``: ``W0`` for l2, Huber's weights (:func:`huber_weights`)."""
        if self.loss != "huber":
            return wb
        return huber_weights(r, wb, self.delta)

    def data_cost(self, r, wb) -> np.ndarray:
        """``sum rho(s)`` per env (n,): Huber's (:func:`huber_rho`) or the l2 loss's
        ``s^2 / 2``; ``s = |r| sqrt(W0)``."""
        if self.loss == "huber":
            return self._env_sums(huber_rho(r, wb, self.delta))
        return 0.5 * self._weighted_squares(r, wb)

    def _env_sums(self, x) -> np.ndarray:
        """The sums of ``x`` (n, ...) over each env's pixels (n,)."""
        raise NotImplementedError

    def _weighted_squares(self, r, wb) -> np.ndarray:
        """``sum W0 r^2`` over each env's pixels (n,)."""
        raise NotImplementedError


class WindowProblem(_Problem):
    """The MAP cost of one window (one env, ``e`` is always its one row) and its pieces.

    Fixed over a solve: the window's frames ``Y`` (K, H, W) with their valid pixels (finite,
    below full scale; left-out pixels count zero), the affine map of the exposed outputs
    ``y = M theta + c_out`` (:func:`~estimators.core.streak.window_affine`) and its position
    tangents, the background basis ``b(c)``, and the prior ``(zbar, Lambda)`` on
    ``z = [theta, c]``. Huber's outlier rejection narrows the valid pixels (:meth:`drop`).
    """

    size = 1

    def __init__(self, model: MapModel, window: list[Entry], zbar, info):
        super().__init__(model)
        # one frame (the tracked fit's window): the frame itself, no stacked copy
        self.frames = window[0].Y[None] if len(window) == 1 else np.stack([e.Y for e in window])
        self.valid = model.valid(self.frames)
        self.all_valid = bool(self.valid.all())
        self.Y = self.frames if self.all_valid else np.where(self.valid, self.frames, 0.0)
        self.K = len(self.Y)
        # one weight for every pixel: W is a scalar and the normal equations are plain products
        self.scalar_w = self.weighting == "uniform" and self.loss == "l2" and self.all_valid
        if len(window) == 1 and model.nbg:  # the background's tests build more problems of the frame
            self.M, self.c_out, self.T = _one_frame_affine(model.lifted, window[0].us)
        else:
            self.M, self.c_out = window_affine(model.lifted, np.stack([e.us for e in window]))
            self.T = position_tangents(self.M)
        self.zbar, self.info = zbar, info
        self.has_prior = info is not None and bool(info.any())
        self.tracked = [self.has_prior and bool(on_state(info, self.nx))]

    # the one window's arithmetic ----------------------------------------------------------
    def residual(self, theta, c, jacobian: bool):
        """Residual ``r = Y - C_hat(theta; nu) - b(c)`` (zero on left-out pixels), the
        prediction ``C_hat + b`` and, with ``jacobian``, ``J = d C_hat / d [theta, nu]``
        (K, nx + nn, H, W) (else None). A one-frame prediction with the unknown background,
        without the Jacobian, equal in every input to the last one of this thread (the model,
        the affine map's arrays, the bytes of ``theta`` and ``c``) is that one's copy, not
        rendered again."""
        if not jacobian and self.K == 1 and self.nbg:  # the background's tests render the fit again
            key = (np.asarray(theta, dtype=float).tobytes(), np.asarray(c, dtype=float).tobytes())
            last = getattr(_LAST, "render", None)
            if (last is not None and last[0] is self.model and last[1] is self.M and last[2] is self.c_out
                    and last[3] == key):
                pred = last[4].copy()
                return self.residual_of(pred), pred, None
            pred, _ = self._render(theta, c, False)
            _LAST.render = (self.model, self.M, self.c_out, key, pred.copy())
            return self.residual_of(pred), pred, None
        pred, J = self._render(theta, c, jacobian)
        return self.residual_of(pred), pred, J

    def _render(self, theta, c, jacobian: bool):
        """The prediction ``C_hat + b`` and, with ``jacobian``, ``J`` (else None)."""
        if self.nn:
            cam = self.camera
            H, W = cam.shape
            pos = np.clip(cam.positions(self.M @ theta + self.c_out), -FAR_OFF_SENSOR, max(H, W) + FAR_OFF_SENSOR)
            pred, J = nuisance_frames(cam, self.kernel(c[self.nbg :]), self.tf, pos, self.T, self.nn, jacobian)
        else:
            out = predict_frames(self.camera, self.tf, self.M, self.c_out, theta, jacobian=jacobian, T=self.T)
            pred, J = out if jacobian else (out, None)
        if self.nbg:
            pred = pred + self.bg.image(c[: self.nbg])[None]
        return pred, J

    def residual_of(self, pred) -> np.ndarray:
        """The residual ``Y - pred`` of a prediction ``pred`` (K, H, W) (:meth:`residual`'s),
        zero on left-out pixels."""
        r = self.Y - pred
        if not self.all_valid:
            r[~self.valid] = 0.0
        return r

    def weights(self, pred):
        """The pixels' inverse variances ``W0`` (:meth:`MapModel.weights`; a scalar, the
        uniform one, when every pixel is valid under the l2 loss); zero on left-out pixels."""
        if self.scalar_w:
            return self.w_uniform
        return self.model.weights(pred, None if self.all_valid else self.valid)

    def cost(self, r, wb) -> float:
        """:meth:`data_cost` of the window's residual ``r`` and weights ``wb`` (a scalar
        or r's shape)."""
        return float(self.data_cost(r[None], np.array([wb]) if np.ndim(wb) == 0 else wb[None])[0])

    def prior(self, theta, c) -> float:
        """``(z - zbar)^T Lambda (z - zbar) / 2`` (zero without a prior)."""
        if not self.has_prior:
            return 0.0
        d = np.concatenate([theta, c]) - self.zbar
        return 0.5 * float(d @ self.info @ d)

    def system(self, r, w, J, theta, c, joint: bool = True):
        """The Gauss-Newton system ``H d = g`` over ``z = [theta, c, nu]``::

            H = J_z^T W J_z + Lambda,   g = J_z^T W r - Lambda (z - zbar)

        ``J_z = [J_theta, Phi, J_nu]`` (``Phi`` the background basis, ``d b / d c``; ``J``
        holds ``J_theta`` and ``J_nu``), assembled by :func:`assemble_system`; only theta's
        block (c and nu held) unless ``joint`` or without either.
        """
        nx, nbg, K, bg = self.nx, self.nbg, self.K, self.bg
        na = J.shape[1]  # the image's own unknowns: [theta, nu]
        Jm = J[0].reshape(na, -1) if K == 1 else np.moveaxis(J, 1, 0).reshape(na, -1)
        rf = r.reshape(-1)
        if self.scalar_w:
            Haa, ga = (Jm @ Jm.T) * w, (Jm @ rf) * w
        else:
            Jw = Jm * w.reshape(-1)
            Haa, ga = Jw @ Jm.T, Jw @ rf
        if not self.nb or not joint:
            H, g = (Haa, ga) if na == nx else (Haa[:nx, :nx], ga[:nx])
        elif not nbg:
            H, g = Haa, ga
        else:
            # one projection for the image's columns and the residual: Phi^T [W J; W r], the
            # frames' pixels summed (the background is the same in every frame)
            HW = r[0].size
            both = np.empty((na + 1, K, HW))
            both[:na] = (Jm if self.scalar_w else Jw).reshape(na, K, HW)
            both[na] = r.reshape(K, HW) if self.scalar_w else (w * r).reshape(K, HW)
            summed = both[:, 0] if K == 1 else both.sum(axis=1)
            both = bg.project(summed.reshape((na + 1,) + r.shape[1:]))
            if self.scalar_w:
                both *= w
                Hcc = (w * K) * bg.gram_unit
            else:
                Hcc = bg.gram(w[0] if K == 1 else w.sum(axis=0))
            H, g = assemble_system(Haa, ga, both[:na], both[na], Hcc, nx=nx)
        if self.has_prior:
            k = len(g)
            H = H + self.info[:k, :k]
            g = g - (self.info @ (np.concatenate([theta, c]) - self.zbar))[:k]
        return H, g

    def solve_step(self, H, g, k: int) -> tuple[np.ndarray, float]:
        """The step (nx + nb,) of the first ``k`` unknowns (the rest held, zero padded) and its
        squared length ``d^T H d`` in standard deviations (zero for a degenerate system)."""
        Hk = H[:k, :k]
        with np.errstate(over="ignore", invalid="ignore"):  # a degenerate system: settled_steps
            step = scaled_solve(Hk, g[:k])
            m2 = float(step @ Hk @ step)
        steps, m2s = settled_steps(step[None], np.array([m2]), self.nx + self.nb)
        return steps[0], float(m2s[0])

    # the solver's protocol (a leading axis of one env) --------------------------------------
    def evaluate(self, e, theta, c, jacobian: bool):
        """:meth:`residual` of the env's ``theta`` (1, nx), ``c`` (1, nb): (1, ...) each."""
        r, pred, J = self.residual(theta[0], c[0], jacobian)
        return r[None], pred[None], (None if J is None else J[None])

    def base_weights(self, e, pred):
        """:meth:`weights` (1, ...): (1,) holding the scalar one when it is one."""
        w = self.weights(pred[0])
        return np.array([w]) if self.scalar_w else w[None]

    def _env_sums(self, x) -> np.ndarray:
        """The sum of the one env's ``x`` (1, ...): (1,)."""
        return np.array([float(np.sum(x[0]))])

    def _weighted_squares(self, r, wb) -> np.ndarray:
        """``sum W0 r^2`` (1,): a dot product under one weight for all."""
        if self.scalar_w:
            rf = r[0].reshape(-1)
            return np.array([wb[0] * float(rf @ rf)])
        return self._env_sums(wb * r * r)

    def prior_cost(self, e, theta, c) -> np.ndarray:
        """:meth:`prior` (1,)."""
        return np.array([self.prior(theta[0], c[0])])

    def joint_first(self, joint: list[bool]) -> bool:
        """Whether the direction's system is the joint one: when the step is (the env is
        joint) or the solve is tracked (it is near and will need it); else the state's block
        alone (no background projection far from the minimum)."""
        return bool(joint[0] or self.tracked[0])

    def normal_equations(self, e, r, w, J, theta, c, joint: bool):
        """:meth:`system` (1, k, k), (1, k)."""
        H, g = self.system(r[0], w[0], J[0], theta[0], c[0], joint)
        return H[None], g[None]

    def step(self, H, g, k: int):
        """:meth:`solve_step` (1, nz), (1,)."""
        step, m2 = self.solve_step(H[0], g[0], k)
        return step[None], np.array([m2])

    def steps(self, H, g, joint: list[bool]):
        """The joint step where the env is joint (``joint``), else the state's."""
        return self.step(H, g, len(g[0]) if joint[0] else self.nx)

    def path_shift(self, e, step) -> np.ndarray:
        """The largest move of the exposed path (px) the step of the state makes: (1,)."""
        return np.array([float(np.abs(self.M @ step[0, : self.nx]).max())])

    def images(self, e, theta, c) -> np.ndarray:
        """:func:`trials_in_range` of the env's trial: (1,)."""
        return trials_in_range(theta, c, lambda t: (self.M @ t[0] + self.c_out)[None], self.nn)

    def valid_at(self, e) -> np.ndarray:
        """The valid pixels (1, K, H, W)."""
        return self.valid[None]

    def drop(self, e, pixels) -> None:
        """Leave ``pixels`` (1, K, H, W) out of the cost from now on."""
        self.valid = self.valid & ~pixels[0]
        self.all_valid, self.scalar_w = False, False
        self.Y = np.where(self.valid, self.frames, 0.0)

    def expected(self, e) -> np.ndarray:
        """:func:`expected_cost` of the window's valid pixels (1,)."""
        return expected_cost(np.array([float(self.valid.size if self.all_valid else self.valid.sum())]))

    def last_path(self, b: int, theta) -> np.ndarray:
        """The exposed outputs (Ne, axes) of the window's newest frame."""
        return self.M[-1] @ theta + self.c_out[-1]


class BatchProblem(_Problem):
    """The MAP costs of B windows of one :class:`MapModel` and one length K, stacked.

    Each window has its frames, inputs (its own lifted plant's affine outputs) and prior
    (or none). Arrays carry a leading env axis: frames ``Y`` (B, K, H, W), the affine
    exposed outputs ``M`` (B, K, Ne, axes, nx) and ``c_out`` (B, K, Ne, axes), residuals and
    weights (n, K, H, W), Jacobians ``J`` (n, K, nx, H, W), systems ``H`` (n, k, k).

    Args:
        model: the model of every window (the first request's: :meth:`MapModel.batch_key`).
        windows: ``(window, lifted, zbar, info)`` per env.
    """

    def __init__(self, model: MapModel, windows: list[tuple]):
        super().__init__(model)
        self.size = B = len(windows)
        nz = self.nx + self.nb
        frames = np.stack([np.stack([e.Y for e in w]) for w, _, _, _ in windows])
        self.valid = model.valid(frames)
        self.Y = np.where(self.valid, frames, 0.0)
        affine = [window_affine(lifted, np.stack([e.us for e in w])) for w, lifted, _, _ in windows]
        self.M = np.stack([m for m, _ in affine])  # (B, K, Ne, axes, nx)
        self.c_out = np.stack([c for _, c in affine])
        self.T = self.M if self.M.shape[3] == 2 else np.concatenate([self.M, np.zeros_like(self.M)], axis=3)
        self.zbar = np.stack([np.zeros(nz) if zbar is None else np.asarray(zbar, float) for _, _, zbar, _ in windows])
        self.info = np.stack([np.zeros((nz, nz)) if info is None else np.asarray(info, float)
                              for _, _, _, info in windows])
        self.tracked = on_state(self.info, self.nx)
        self.n_valid = self.valid.reshape(B, -1).sum(axis=1)

    def outputs(self, e, theta) -> np.ndarray:
        """The exposed outputs (n, K, Ne, axes) of ``theta`` (n, nx)."""
        return np.einsum("bkian,bn->bkia", self.M[e], theta) + self.c_out[e]

    def evaluate(self, e, theta, c, jacobian: bool):
        """Residuals (n, K, H, W), predictions and, with ``jacobian``, J (n, K, nx + nn, H, W)."""
        cam = self.camera
        H, W = cam.shape
        pos = np.clip(cam.positions(self.outputs(e, theta)), -FAR_OFF_SENSOR, max(H, W) + FAR_OFF_SENSOR)
        n, K = len(e), self.M.shape[1]
        pred = np.empty((n, K, H, W))
        J = np.empty((n, K, self.nx + self.nn, H, W)) if jacobian else None
        if self.nn:  # each env's own kernel: its frames rendered together
            for i in range(n):
                pred[i], Ji = nuisance_frames(cam, nuisance_kernel(cam.kernel, c[i, self.nbg :]), self.tf, pos[i],
                                              self.T[e[i]], self.nn, jacobian)
                if jacobian:
                    J[i] = Ji
        else:
            chunk = max(1, RENDER_CHUNK // K)  # frames whose temporaries stay in the cache
            for lo in range(0, n, chunk):
                sl = slice(lo, lo + chunk)
                if jacobian:
                    pred[sl], J[sl] = render(pos[sl], cam.kernel, cam.shape, self.tf, tangents=self.T[e[sl]],
                                             mode=cam.mode, tol=1e-9)
                else:
                    pred[sl] = render(pos[sl], cam.kernel, cam.shape, self.tf, mode=cam.mode, tol=1e-9)
            pred += cam.baseline
        if self.nbg:
            C = c[:, : self.nbg].reshape(n, self.bg.nby, self.bg.nbx)
            pred += (self.bg.By @ C @ self.bg.BxT)[:, None]
        r = np.where(self.valid[e], self.Y[e] - pred, 0.0)
        return r, pred, J

    def base_weights(self, e, pred):
        """The pixels' inverse variances (n, K, H, W) (:meth:`MapModel.weights`), zero on
        left-out pixels."""
        return self.model.weights(pred, self.valid[e])

    def _env_sums(self, x) -> np.ndarray:
        """The sums of ``x`` (n, ...) over each env's pixels (n,)."""
        return x.reshape(len(x), -1).sum(axis=1)

    def _weighted_squares(self, r, wb) -> np.ndarray:
        """``sum W0 r^2`` per env (n,)."""
        return self._env_sums(wb * r * r)

    def prior_cost(self, e, theta, c) -> np.ndarray:
        """``(z - zbar)^T Lambda (z - zbar) / 2`` per env (n,)."""
        d = np.concatenate([theta, c], axis=1) - self.zbar[e]
        return 0.5 * np.einsum("bi,bij,bj->b", d, self.info[e], d)

    def joint_first(self, joint: list[bool]) -> bool:
        """The direction's system is the joint one for every env: its theta block is the
        state's system (one system for the envs whether they step jointly or not)."""
        return True

    def normal_equations(self, e, r, w, J, theta, c, joint: bool):
        """``H = J_z^T W J_z + Lambda``, ``g = J_z^T W r - Lambda (z - zbar)`` (joint), or
        theta's block alone (c held); the K frames' pixels together."""
        n, nx, na = len(e), self.nx, J.shape[2]  # na: the image's own unknowns [theta, nu]
        Jm = np.moveaxis(J, 2, 1).reshape(n, na, -1)
        Jw = Jm * w.reshape(n, 1, -1)
        Haa = Jw @ np.swapaxes(Jm, 1, 2)
        ga = np.einsum("bip,bp->bi", Jw, r.reshape(n, -1))
        if not self.nb or not joint:
            H, g = (Haa, ga) if na == nx else (Haa[:, :nx, :nx], ga[:, :nx])
        elif not self.nbg:
            H, g = Haa, ga
        else:
            both = self.bg.project(np.concatenate([(J * w[:, :, None]).sum(axis=1), (w * r).sum(axis=1)[:, None]],
                                                  axis=1))  # (n, na + 1, nbg)
            H, g = assemble_system(Haa, ga, both[:, :na], both[:, na], self._gram(w.sum(axis=1)), nx=nx)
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

    def step(self, H, g, k: int):
        """Steps of the first k unknowns (zero padded to nz) and ``m^2 = d^T H d`` (zero for a
        degenerate system; a singular one raises LinAlgError: the batch is left to the
        single solves, which fall back to least squares)."""
        Hk, gk = H[:, :k, :k], g[:, :k]
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            Hs, D = jacobi_scaled(Hk)
            step = np.linalg.solve(Hs, (gk / D)[..., None])[..., 0] / D
            m2 = np.einsum("bi,bij,bj->b", step, Hk, step)
        return settled_steps(step, m2, self.nx + self.nb)

    def steps(self, H, g, joint: list[bool]):
        """The state's step of every env from the joint system's theta block, then the joint
        step where the env is joint (``joint``)."""
        step, m2 = self.step(H, g, self.nx)
        je = np.asarray(joint, dtype=bool)
        if self.nb and je.any():
            step[je], m2[je] = self.step(H[je], g[je], self.nx + self.nb)
        return step, m2

    def path_shift(self, e, step) -> np.ndarray:
        """The largest move of each exposed path (px) the steps of the state make: (n,)."""
        return np.abs(self.outputs(e, step[:, : self.nx]) - self.c_out[e]).max(axis=(1, 2, 3))

    def images(self, e, theta, c) -> np.ndarray:
        """:func:`trials_in_range` of each env's trial: (n,)."""
        return trials_in_range(theta, c, lambda t: self.outputs(e, t), self.nn)

    def valid_at(self, e) -> np.ndarray:
        """The valid pixels (n, K, H, W)."""
        return self.valid[e]

    def drop(self, e, pixels) -> None:
        """Leave ``pixels`` (n, K, H, W) of envs ``e`` out of the cost from now on."""
        self.valid[e] &= ~pixels
        self.Y[e] = np.where(self.valid[e], self.Y[e], 0.0)
        self.n_valid[e] = self.valid[e].reshape(len(e), -1).sum(axis=1)

    def expected(self, e) -> np.ndarray:
        """:func:`expected_cost` of each env's valid pixels (n,)."""
        return expected_cost(self.n_valid[e])

    def last_path(self, b: int, theta) -> np.ndarray:
        """The exposed outputs (Ne, axes) of env ``b``'s newest frame."""
        return self.M[b, -1] @ theta + self.c_out[b, -1]
