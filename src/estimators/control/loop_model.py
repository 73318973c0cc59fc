"""The loop's linear pieces as python-control discrete systems, and the loop over a frame period.

One axis of the env at a time (the axes are decoupled). Units: the action ``a`` is the env's
normalized action (``u = action_scale a`` enters the plant), outputs are pixels.

**The mirror at the fast rate** (:func:`fast_plant`): the zero-order hold of the env's
continuous plant at ``Tf``, ``x(k+1) = A x(k) + B action_scale a(k)``, ``y(k) = C x(k) + D
action_scale a(k)``.

**The camera at the frame rate** (:func:`frame_plant`): frame ``j`` exposes the fast steps
``s0 + jN + i``, ``i < Ne``; its centroid ``m(j) = (1/Ne) sum_{i<Ne} y(s0 + jN + i)`` (the
first moment of the blurred image, exact for a spot on the sensor) reaches the controller in
the observation of step ``s0 + jN + Ne - 1 + r``; the command ``c(j)`` computed from it is held
from step ``s0 + jN + Ne + r`` on, that is from offset ``p`` of period ``j + q`` with
``(q, p) = divmod(Ne + r, N)``. Over period ``j`` the input is then ``c(j-q-1)`` on the
offsets ``i < p`` and ``c(j-q)`` on ``i >= p``, so with ``x(j) = x(s0 + jN)``::

    x(j+1) = As x(j) + B1 c(j-q-1) + B2 c(j-q),     As = A^N
    m(j)   = Cs x(j) + D1 c(j-q-1) + D2 c(j-q)
    B1 = sum_{i<p} A^(N-1-i) B,  B2 = sum_{i>=p} A^(N-1-i) B   (times action_scale)

(``Cs``, ``Ds`` of :func:`~estimators.core.lifting.lift`, ``D1``, ``D2`` the sums of ``Ds`` over
the same offsets). The delayed commands are states of the frame-rate system: a lifted
(multirate) model from the held command to the frame centroid, strictly proper for every
read-out delay.

**The loop over a frame period** (:func:`periodic_loop`): at the fast rate a loop through the
camera is periodic with period ``N``, not time-invariant. :class:`PeriodicLoop` holds its ``N``
step maps ``z(k+1) = Phi_i z(k) + Gw_i w(k)`` (``w`` the disturbance input through ``Bw``) for
a frame-rate controller on the centroid or a fast-rate controller on an estimator's state;
lifted over a period it is an LTI system at the frame rate (:mod:`~estimators.control.analysis`
reads its margins and sensitivities from it).

**An estimator in the loop** (:class:`LinearEstimator`): linear over a frame period once its
gain is fixed. Between frames it predicts ``x_hat(k+1) = Am x_hat(k) + Bm u(k)`` with its own
model (the plant, and a disturbance model's states); when frame ``j`` arrives its a priori
start ``x_hat(j, 0)`` is corrected by ``Lpost (m(j) - m_hat(j))`` (``m_hat`` the centroid the
a priori path predicts) and the fast estimate re-propagated: ``x_hat += Am^(Ne+r)
Lpost (m - m_hat)``. For MBE1 ``Lpost`` is its own fixed gain (exact). For the moment EKF and
the IBE it is the steady-state Kalman gain of their model with their process noise ``Q`` at
the spot at rest (:func:`linear_estimator`), an approximation: linearized at rest, a blurred
frame's image depends on the state only through the exposure's mean output (the image of a
spot moved by ``delta`` is ``K(eta) - K'(eta) mean_i y_i`` to first order), so each update is a
scalar measurement of the centroid with the noise variance of its Cramer-Rao bound (IBE) or of
the first moment (the EKF); their covariances, start-ups, gates and nonlinear fits are not.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import control
import gymnasium as gym
import numpy as np
from scipy.linalg import LinAlgWarning, solve_discrete_are, solve_discrete_lyapunov

from blur_env.disturbance import BandLimited, Drift, Vibration, White
from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.plant import discretize, matrix_powers
from blur_env.validation import integer

from ..core.base import Estimator
from ..core.lifting import lift

__all__ = [
    "MEASUREMENTS",
    "DisturbanceStates",
    "FrameEpisodeCost",
    "LinearEstimator",
    "PathFeatures",
    "PeriodicLoop",
    "command_delay",
    "disturbance_states",
    "episode_mean_square",
    "fast_plant",
    "frame_plant",
    "linear_estimator",
    "path_features",
    "periodic_loop",
    "steady_kalman_gain",
]


_DISCRETE: dict = {}


def _discrete(plant, tf: float):
    """``discretize(plant, tf)``, kept per model: the tuning of a design builds its loop
    thousands of times, and ``expm`` would be most of the cost."""
    key = (float(tf), tuple(np.asarray(m, float).tobytes() for m in (plant.A, plant.B, plant.C, plant.D, plant.Bw)))
    out = _DISCRETE.get(key)
    if out is None:
        if len(_DISCRETE) >= 64:
            _DISCRETE.pop(next(iter(_DISCRETE)))
        out = _DISCRETE[key] = discretize(plant, tf)
    return out


def _axis(env: gym.Env, axis: int) -> int:
    base = env.unwrapped
    return integer("axis", axis, 0, base.axes - 1)


def _scale(env: gym.Env, axis: int) -> float:
    return float(np.broadcast_to(np.asarray(env.unwrapped.action_scale, float), (env.unwrapped.axes,))[axis])


def fast_plant(env: gym.Env, axis: int = 0) -> control.StateSpace:
    """The mirror of one axis at the fast rate, from the normalized action to the output (px).

    ``x(k+1) = A x(k) + B s a(k)``, ``y(k) = C x(k) + D s a(k)`` with ``(A, B)`` the zero-order
    hold of the env's continuous plant at ``Tf`` and ``s`` the axis's ``action_scale``.

    Args:
        env: a ``TipTiltMirror-v0`` env (or a wrapper of one).
        axis: which axis (0 or 1).

    Returns:
        A discrete ``control.StateSpace`` with ``dt = Tf``.

    Raises:
        InvalidInputError, ValueError: ``axis`` not an axis of the env (field ``axis``).
    """
    a = _axis(env, axis)
    base = env.unwrapped
    d = _discrete(base.plants[a], base.timing.tf)
    s = _scale(env, a)
    return control.ss(np.asarray(d.A), np.asarray(d.B) * s, np.asarray(d.C), np.asarray(d.D) * s, base.timing.tf)


def disturbance_plant(env: gym.Env, axis: int = 0) -> control.StateSpace:
    """The mirror of one axis at the fast rate from the disturbance input ``w`` (through
    ``Bw``, the env's units) to the output (px): the open-loop response a loop rejects."""
    a = _axis(env, axis)
    base = env.unwrapped
    d = _discrete(base.plants[a], base.timing.tf)
    return control.ss(np.asarray(d.A), np.asarray(d.Bw), np.asarray(d.C), np.zeros((1, 1)), base.timing.tf)


def command_delay(timing) -> tuple[int, int]:
    """``(q, p) = divmod(Ne + r, N)``: a command computed from frame ``j`` is held from
    offset ``p`` of frame period ``j + q`` on (the module docstring)."""
    return divmod(timing.exposure_steps + timing.readout_steps, timing.frame_steps)


def frame_plant(env: gym.Env, axis: int = 0) -> control.StateSpace:
    """The lifted frame-rate system from the held command to the frame centroid (module docstring).

    The state is ``[x(j), c(j-1), ..., c(j-q-1)]``; the input ``c(j)`` (normalized action,
    held), the output ``m(j)``, the centroid of frame ``j`` in px from the rest position. It
    holds the exposure's averaging, the read-out delay and the hold between commands.

    Args:
        env: the env.
        axis: which axis.

    Returns:
        A discrete ``control.StateSpace`` with ``dt = N Tf`` (the frame period), strictly proper.

    Raises:
        InvalidInputError, ValueError: ``axis`` not an axis of the env.
    """
    a = _axis(env, axis)
    base = env.unwrapped
    tm = base.timing
    lf = lift(base.plants[a], tm, 1)
    s = _scale(env, a)
    q, p = command_delay(tm)
    n = lf.n
    Bs, Ds = np.asarray(lf.Bs) * s, np.asarray(lf.Ds) * s
    B1, B2 = Bs[:, :p].sum(axis=1), Bs[:, p:].sum(axis=1)
    D1, D2 = Ds[0, :p].sum(), Ds[0, p:].sum()
    nr = q + 1  # registers c(j-1) .. c(j-q-1)
    A = np.zeros((n + nr, n + nr))
    B = np.zeros((n + nr, 1))
    C = np.zeros((1, n + nr))
    D = np.zeros((1, 1))
    A[:n, :n] = lf.As
    C[0, :n] = lf.Cs[0]
    # c(j - q - 1) is register nr - 1 (index n + q); c(j - q) the input (q = 0) or register q - 1
    A[:n, n + q] += B1
    C[0, n + q] += D1
    if q == 0:
        B[:n, 0] += B2
        D[0, 0] += D2
    else:
        A[:n, n + q - 1] += B2
        C[0, n + q - 1] += D2
    # the shift register: c(j) -> register 0, register l -> register l + 1
    B[n, 0] = 1.0
    for lag in range(1, nr):
        A[n + lag, n + lag - 1] = 1.0
    return control.ss(A, B, C, D, tm.frame_period)


def steady_kalman_gain(As: np.ndarray, Cs: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The a posteriori gain of the steady-state Kalman filter of ``x(j+1) = As x(j) + w``,
    ``m(j) = Cs x(j) + v`` (``cov w = Q``, ``cov v = R``)::

        P = As P As^T - As P Cs^T (Cs P Cs^T + R)^-1 Cs P As^T + Q     (P the a priori covariance)
        Lpost = P Cs^T (Cs P Cs^T + R)^-1

    Raises:
        ValueError: no stabilizing solution (``(As, Cs)`` not detectable: the error dynamics
            ``As (I - Lpost Cs)`` keep a mode on or outside the unit circle).
    """
    try:
        with np.errstate(all="ignore"):
            P = solve_discrete_are(As.T, Cs.T, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ValueError(f"steady_kalman_gain: the Riccati equation has no stabilizing solution: {exc}") from None
    S = Cs @ P @ Cs.T + R
    Lpost = np.linalg.solve(S.T, (P @ Cs.T).T).T
    radius = float(np.max(np.abs(np.linalg.eigvals(As @ (np.eye(len(As)) - Lpost @ Cs)))))
    if not radius < 1.0 - 1e-9:
        raise ValueError(
            f"steady_kalman_gain: the model is not detectable from the frame centroid (the error dynamics' "
            f"spectral radius is {radius:.6f}): a mode the centroid of a frame at rest does not see, such as a tone "
            "at a multiple of the frame rate, whose two states look alike in every frame")
    return Lpost


@dataclass(frozen=True, eq=False)
class LinearEstimator:
    """An estimator of one axis, linear over a frame period (module docstring).

    Attributes:
        A, B, C, D: its fast model (the plant and a disturbance model's states), physical input.
        Lpost: (nm,) the a posteriori gain on the frame's centroid.
        plant_states: how many leading states are the plant's.
        exact: True where ``Lpost`` is the estimator's own (MBE1), False for a linearization.
        name: the estimator's class name.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: float
    Lpost: np.ndarray
    plant_states: int
    exact: bool
    name: str
    #: what the update reads: None, the frame's centroid (``Lpost`` (n,)); else the exposure's
    #: path as :class:`PathFeatures` (``Lpost`` (n, K))
    path: PathFeatures | None = None

    @property
    def n(self) -> int:
        return self.A.shape[0]


#: the exposure path's features: its mean and its first PATH_HARMONICS harmonics over the exposure
PATH_HARMONICS = 2


@dataclass(frozen=True, eq=False)
class PathFeatures:
    """The exposure's path ``y(j, i)``, ``i < Ne``, as the least-squares coefficients
    ``z = Sinv s`` of ``K = 1 + 2 h`` basis functions (the mean and ``h`` harmonics of the
    exposure), ``s = sum_i G^(Ne-1-i) c y(j, i)`` accumulated by a time-invariant map during
    the exposure (``s <- G s + c y``: a constant and ``h`` rotations by ``2 pi k / Ne``), so a
    period's step maps stay equal over runs. ``basis`` (Ne, K): ``Psi(i) = (G^(Ne-1-i) c)^T``,
    ``Sinv = (Psi^T Psi)^-1``; the first coefficient is the path's mean, the centroid.

    Attributes:
        G: (K, K); c: (K,); Sinv: (K, K); basis: (Ne, K).
    """

    G: np.ndarray
    c: np.ndarray
    Sinv: np.ndarray
    basis: np.ndarray

    @property
    def k(self) -> int:
        return self.G.shape[0]


def path_features(exposure_steps: int, harmonics: int = PATH_HARMONICS) -> PathFeatures:
    """:class:`PathFeatures` of an exposure of ``exposure_steps`` fast steps.

    Raises:
        InvalidValueError: more harmonics than the exposure resolves (``2 h + 1 > Ne``).
    """
    ne = integer("exposure_steps", exposure_steps, 1)
    h = integer("harmonics", harmonics, 0)
    if 2 * h + 1 > ne:
        raise InvalidValueError(f"harmonics: an exposure of {ne} steps resolves at most {(ne - 1) // 2}, got {h}",
                                "harmonics")
    K = 1 + 2 * h
    G, c = np.zeros((K, K)), np.zeros(K)
    G[0, 0], c[0] = 1.0, 1.0
    for k in range(1, h + 1):
        t = 2 * np.pi * k / ne
        G[2 * k - 1:2 * k + 1, 2 * k - 1:2 * k + 1] = [[np.cos(t), np.sin(t)], [-np.sin(t), np.cos(t)]]
        c[2 * k - 1] = 1.0
    rows, v = np.empty((ne, K)), c.copy()
    for i in range(ne - 1, -1, -1):  # Psi(i) = (G^(Ne-1-i) c)^T
        rows[i] = v
        v = G @ v
    return PathFeatures(G=G, c=c, Sinv=np.linalg.inv(rows.T @ rows), basis=rows)


def _centroid_variance(estimator: Estimator, axis: int) -> float:
    """The noise variance (px^2) of the centroid a frame of the spot at rest carries: the
    inverse of the frame's Fisher information on the exposure's mean output (the IBE's
    linearization) or the first moment's variance (the moment estimators)."""
    from ..moments.mbe import MBE1

    if isinstance(estimator, MBE1):
        return float(estimator.nominal_noise_cov()[axis, axis])
    plain = MBE1(estimator._plain_plants, estimator.timing, estimator.camera, estimator.axes)
    var = float(plain.nominal_noise_cov()[axis, axis])
    if type(estimator).__name__ == "IBE":
        from blur_env.noise import pixel_variance

        from ..core.streak import window_model

        lf = plain.lifted
        img, J = window_model(lf, estimator.camera, np.zeros(lf.nx), np.zeros((1, lf.timing.frame_steps, lf.axes)))
        pv = pixel_variance(img, read_noise=estimator.camera.read_noise, gain=estimator.camera.gain,
                            bits=estimator.camera.bits)
        Jf = np.moveaxis(J, 1, -1).reshape(-1, lf.nx)
        F = Jf.T @ (Jf / pv.reshape(-1, 1))
        c = np.asarray(lf.Cs[axis])
        info = float(c @ F @ c) / float(c @ c) ** 2  # F = f Cs^T Cs: the centroid's information f
        if info > 0 and np.isfinite(info):
            var = 1.0 / info
    return var


#: what :func:`linear_estimator`'s update reads (``measurement=``), the default first
MEASUREMENTS = ("centroid", "path")


def linear_estimator(estimator: Estimator, axis: int = 0, measurement: str = "centroid") -> LinearEstimator:
    """The estimator of one axis as a :class:`LinearEstimator` (module docstring).

    With ``measurement="path"`` the update reads the exposure's path (:class:`PathFeatures`:
    its mean and first harmonics over the exposure, ``z = H x(j, 0) + v``, ``H = Sinv Psi^T
    O`` with ``O`` the estimator's own lifted exposure outputs), each exposure step's position
    seen with white noise of variance ``Ne var_c`` (``var_c`` the centroid's: the path's mean
    has the centroid's noise), ``cov v = Ne var_c Sinv``: the streak's shape, which the IBE
    fits and the centroid averages away, so a model with a tone at a multiple of the frame
    rate (two states every frame's centroid sees alike) has a steady-state gain. An
    assumption, and not a good one: linearized at the spot at rest the image sees only the
    path's mean (module docstring), the shape's information grows with the streak, and
    against the env the disturbance-aware loops it models miss by 2x to 40x (a tone off
    their model: the moment EKF's at 8 Hz 1.37 predicted against 2.82 measured, the IBE's 4.1
    against 174; ``docs/control.md``), so :func:`~estimators.control.analysis.loop_analysis`
    does not use it.

    Args:
        estimator: an :class:`~estimators.core.base.Estimator` (MBE1: its own gain; any other
            the steady-state Kalman gain of its lifted model with its ``Q``).
        axis: which axis.
        measurement: ``"centroid"`` (the default) or ``"path"`` (MBE1 reads the centroid
            whatever it is).

    Raises:
        InvalidInputError: ``estimator`` is not an Estimator.
        InvalidValueError: ``measurement`` not one of :data:`MEASUREMENTS`.
        ValueError: no steady-state gain (the model not detectable from what it reads).
    """
    from ..moments.mbe import MBE1

    if not isinstance(estimator, Estimator):
        raise InvalidInputError(f"linear_estimator: estimator must be an Estimator, got {estimator!r}", "estimator")
    if measurement not in MEASUREMENTS:
        raise InvalidValueError(f"measurement must be one of {MEASUREMENTS}, got {measurement!r}", "measurement")
    a = integer("axis", axis, 0, estimator.axes - 1)
    lf = estimator.lifted
    n = lf.n
    blk = slice(a * n, (a + 1) * n)
    path = None
    if isinstance(estimator, MBE1):
        Lpost, exact = np.asarray(estimator.Lpost)[blk, a], True
    else:
        Q = np.asarray(estimator.Q if estimator.Q is not None else estimator.default_Q(estimator.P0))[blk, blk]
        var = _centroid_variance(estimator, a)
        As = np.asarray(lf.As)[blk, blk]
        exact = False
        if measurement == "centroid":
            Lpost = steady_kalman_gain(As, np.asarray(lf.Cs)[a:a + 1, blk], Q, np.array([[var]]))[:, 0]
        else:
            path = path_features(lf.timing.exposure_steps)
            H = path.Sinv @ path.basis.T @ np.asarray(lf.O)[a][:, blk]
            Lpost = steady_kalman_gain(As, H, Q, lf.timing.exposure_steps * var * path.Sinv)
    d = estimator._discrete[a]
    return LinearEstimator(A=np.asarray(d.A), B=np.asarray(d.B)[:, 0], C=np.asarray(d.C)[0], D=float(d.D[0, 0]),
                           Lpost=np.asarray(Lpost, float), plant_states=estimator.plant_order, exact=exact,
                           name=type(estimator).__name__, path=path)


@dataclass(frozen=True, eq=False)
class PeriodicLoop:
    """A closed loop through the camera over one frame period, ``N`` fast step maps.

    ``z(k+1) = Phi[i] z(k) + Gw[i] w(k)`` at offset ``i = (k - s0) mod N``, ``y(k) = Hy[i]
    z(k)`` the output (px), ``w`` the disturbance input (through ``Bw``). Broken at the
    camera (``Phi_open``: the controller or estimator reads an external ``v`` in place of the
    centroid at the update ``event``, ``Gv`` where it enters, ``Hm`` reads the centroid it
    would have read), it is the loop :mod:`~estimators.control.analysis` takes margins of.

    The maps are equal over runs of offsets (the period's first step, the exposure, the
    update, the rest): ``runs`` holds ``(start, stop)`` and ``run_Phi``, ``run_Phi_open``,
    ``run_Gw``, ``run_Hy`` one map per run; ``Phi``, ``Gw``, ... are the per-offset arrays.

    Attributes:
        runs: the runs' ``(start, stop)`` offsets, covering ``0 .. N``.
        run_Phi, run_Phi_open: (R, nz, nz); run_Gw, run_Hy: (R, nz).
        Gv: (nz,) where ``v`` enters at the event; Hm: (nz,).
        event: the offset whose step ends with the controller's (or estimator's) update.
        dt: the fast period; N: the steps of a frame period.
    """

    runs: tuple
    run_Phi: np.ndarray
    run_Phi_open: np.ndarray
    run_Gw: np.ndarray
    run_Hy: np.ndarray
    Gv: np.ndarray
    Hm: np.ndarray
    event: int
    dt: float
    N: int
    #: the event's step map before the update (``Phi[event] = E_closed @ event_step``)
    event_step: np.ndarray | None = None

    def _dense(self, arr: np.ndarray) -> np.ndarray:
        return np.repeat(arr, [b - a for a, b in self.runs], axis=0)

    @property
    def Phi(self) -> np.ndarray:
        """(N, nz, nz) the closed loop's step maps."""
        return self._dense(self.run_Phi)

    @property
    def Phi_open(self) -> np.ndarray:
        """(N, nz, nz) the step maps with the loop broken at the camera."""
        return self._dense(self.run_Phi_open)

    @property
    def Gw(self) -> np.ndarray:
        """(N, nz)."""
        return self._dense(self.run_Gw)

    @property
    def Hy(self) -> np.ndarray:
        """(N, nz)."""
        return self._dense(self.run_Hy)

    def lifted(self, open_loop: bool = False, start: int = 0, stop: int | None = None) -> np.ndarray:
        """``Phi[stop-1] ... Phi[start]`` (default: over the whole period; ``Phi_open``'s with
        ``open_loop``), a matrix power per run."""
        stop = self.N if stop is None else stop
        maps = self.run_Phi_open if open_loop else self.run_Phi
        out = np.eye(maps.shape[1])
        for (a, b), M in zip(self.runs, maps):
            n = min(b, stop) - max(a, start)
            if n > 0:
                out = np.linalg.matrix_power(M, n) @ out
        return out


def _blocks(sizes: dict[str, int]) -> tuple[dict[str, slice], int]:
    out, at = {}, 0
    for k, v in sizes.items():
        out[k] = slice(at, at + v)
        at += v
    return out, at


def _check_controller(name: str, sys: control.StateSpace, dt: float) -> control.StateSpace:
    if not isinstance(sys, control.StateSpace):
        sys = control.ss(sys)
    if sys.ninputs != 1 or sys.noutputs != 1:
        raise InvalidValueError(f"{name} must be SISO, got {sys.ninputs} inputs and {sys.noutputs} outputs", name)
    if not np.isclose(float(sys.dt), dt, rtol=1e-9):
        raise InvalidValueError(f"{name} must be discrete with dt = {dt!r}, got dt = {sys.dt!r}", name)
    return sys


def _accumulate(M: np.ndarray, rows: slice, h: np.ndarray, Ne: int, path: PathFeatures | None) -> None:
    """An exposed step's accumulation of the output ``h z`` into the block ``rows`` of ``M``:
    the mean (``m += y / Ne``) or the path's features (``s <- G s + c y``)."""
    if path is None:
        M[rows.start, :] += h / Ne
    else:
        M[rows, rows] = path.G
        M[rows, :] += np.outer(path.c, h)


def _estimator_update(E: np.ndarray, v_row: np.ndarray, sl: dict, gain: np.ndarray, path: PathFeatures | None):
    """The estimator's correction at the event, ``x_hat += gain (z - z_hat)``, broken at the
    centroid (the features' mean, read from ``v``) in ``E`` and ``v_row``."""
    xh = sl["xh"]
    if path is None:
        E[xh, sl["mh"].start] -= gain
        v_row[xh] = gain
        return
    others = np.eye(path.k)
    others[0, 0] = 0.0
    E[xh, sl["m"]] += gain @ others @ path.Sinv
    E[xh, sl["mh"]] -= gain @ path.Sinv
    v_row[xh] = gain[:, 0]


def _period_start(nz: int, sl: dict, q: int, path: PathFeatures | None, estimated: bool):
    """The period's first map (shift the centroid registers, clear the accumulators) and
    ``Hm``, what the update reads of them: the centroid of frame ``j - q``, or (an estimator
    reading the path, ``q = 0``) the mean of this period's features."""
    start = np.eye(nz)
    Hm = np.zeros(nz)
    regs = list(range(sl["m"].start, sl["m"].stop))
    if path is None:
        start[regs[0], regs[0]] = 0.0
        for lag in range(1, len(regs)):
            start[regs[lag], :] = 0.0
            start[regs[lag], regs[lag - 1]] = 1.0
        Hm[regs[q]] = 1.0
    else:
        start[sl["m"], sl["m"]] = 0.0
        Hm[sl["m"]] = path.Sinv[0]
    if estimated:
        start[sl["mh"], sl["mh"]] = 0.0
    return start, Hm


def periodic_loop(env: gym.Env, *, axis: int = 0, frame_controller: control.StateSpace | None = None,
                  estimator: LinearEstimator | None = None, gain: np.ndarray | None = None,
                  fast_controller: control.StateSpace | None = None) -> PeriodicLoop:
    """The closed loop of one axis over a frame period (:class:`PeriodicLoop`).

    Exactly one controller:

    - ``frame_controller``: a discrete system at the frame period from the centroid ``m(j)``
      (px) to the held command ``c`` (normalized action), updated on each frame's delivery;
    - ``estimator`` with ``gain``: the fast-rate ``a(k) = -gain . x_hat(k)`` (normalized) on
      the estimator's state every fast step (an LQR, with its disturbance cancellation in
      ``gain``'s disturbance columns);
    - ``estimator`` with ``fast_controller``: a discrete system at ``Tf`` from the estimated
      output ``C x_hat(k)`` (px) to the action, every fast step.

    Args:
        env: the env (its plant, timing, action scale).
        axis: which axis.

    Raises:
        InvalidValueError: not exactly one controller, a controller of the wrong rate or
            shape, or (with an estimator) a read-out delay that delivers a frame after the
            next frame's exposure starts (``readout_steps > N - Ne``: the estimator's
            prediction of that frame then changes mid-exposure, which this model leaves out).
    """
    a = _axis(env, axis)
    base = env.unwrapped
    tm = base.timing
    N, Ne = tm.frame_steps, tm.exposure_steps
    q, p = command_delay(tm)
    event = (Ne - 1 + tm.readout_steps) % N
    s = _scale(env, a)
    d = _discrete(base.plants[a], tm.tf)
    Ap, Bp, Cp, Dp, Bw = (np.asarray(m, float) for m in (d.A, d.B, d.C, d.D, d.Bw))
    n = Ap.shape[0]
    if (frame_controller is not None) + (estimator is not None) != 1 or (
            estimator is not None and (gain is None) == (fast_controller is None)):
        raise InvalidValueError("periodic_loop needs exactly one of frame_controller, estimator with gain, "
                                "estimator with fast_controller", "controller")
    if frame_controller is not None:
        ctl = _check_controller("frame_controller", frame_controller, tm.frame_period)
        nc = ctl.nstates
        sl, nz = _blocks({"x": n, "m": q + 1, "xc": nc, "c": 1})
        Hu = np.zeros(nz)
        Hu[sl["c"]] = s
        nm = 0
    else:
        if q != 0:
            raise InvalidValueError(
                f"readout_steps: an estimator's loop is modelled for frames delivered before the next exposure "
                f"(readout_steps <= N - Ne = {N - Ne}), got {tm.readout_steps}", "readout_steps")
        est = estimator
        nm = est.n
        ctl = None if fast_controller is None else _check_controller("fast_controller", fast_controller, tm.tf)
        nc = 0 if ctl is None else ctl.nstates
        K = 1 if est.path is None else est.path.k  # what the update reads: the centroid or the path's features
        sl, nz = _blocks({"x": n, "m": K, "xh": nm, "mh": K, "xc": nc})
        Hu = np.zeros(nz)
        if ctl is None:
            g = np.asarray(gain, float).reshape(-1)
            if g.shape != (nm,):
                raise InvalidValueError(f"gain must have {nm} entries (the estimator's states), got {g.shape}", "gain")
            Hu[sl["xh"]] = -s * g
        else:
            Dc = float(np.asarray(ctl.D)[0, 0])
            Hu[sl["xh"]] = s * Dc * est.C
            Hu[sl["xc"]] = s * np.asarray(ctl.C)[0]
    I = np.eye(nz)
    # one fast step: u = Hu z, y = C x + D u (accumulated into the frame's mean when exposed)
    Hy = np.zeros(nz)
    Hy[sl["x"]] = Cp[0]
    Hy = Hy + Dp[0, 0] * Hu
    step = I.copy()
    step[sl["x"], :] = 0.0
    step[sl["x"], sl["x"]] = Ap
    step[sl["x"], :] += np.outer(Bp[:, 0], Hu)
    if estimator is not None:
        xh, Ad = sl["xh"], estimator.A
        step[xh, :] = 0.0
        step[xh, xh] = Ad
        step[xh, :] += np.outer(estimator.B, Hu)
        if ctl is not None:  # the fast controller reads C x_hat(k)
            e_row = np.zeros(nz)
            e_row[xh] = estimator.C
            xc = sl["xc"]
            step[xc, :] = 0.0
            step[xc, xc] = np.asarray(ctl.A)
            step[xc, :] += np.outer(np.asarray(ctl.B)[:, 0], e_row)
    gw = np.zeros(nz)
    gw[sl["x"]] = Bw[:, 0]
    exposed = step.copy()
    path = None if estimator is None else estimator.path
    _accumulate(exposed, sl["m"], Hy, Ne, path)
    if estimator is not None:
        yhat = np.zeros(nz)
        yhat[sl["xh"]] = estimator.C
        yhat = yhat + estimator.D * Hu
        _accumulate(exposed, sl["mh"], yhat, Ne, path)
    # the period's start: shift the centroid registers, clear the accumulators
    start, Hm = _period_start(nz, sl, q, path, estimator is not None)
    # the update at the event, as z -> E z + v_row v (v the centroid it reads)
    E = I.copy()
    v_row = np.zeros(nz)
    if estimator is None:
        A_c, B_c, C_c, D_c = (np.asarray(m, float) for m in (ctl.A, ctl.B, ctl.C, ctl.D))
        xc, c = sl["xc"], sl["c"].start
        E[xc, :] = 0.0
        E[xc, xc] = A_c
        E[c, :] = 0.0
        E[c, xc] = C_c[0]
        v_row[xc] = B_c[:, 0]
        v_row[c] = D_c[0, 0]
    else:
        gain = matrix_powers(estimator.A, event + 2)[event + 1] @ estimator.Lpost
        _estimator_update(E, v_row, sl, gain, path)
    closed_E = E + np.outer(v_row, Hm)
    cuts = sorted({c for c in (0, 1, Ne, event, event + 1, N) if 0 <= c <= N})
    runs = tuple((a, b) for a, b in zip(cuts[:-1], cuts[1:]) if b > a)
    maps, opens, gws, hys = [], [], [], []
    for a, _b in runs:
        M = exposed if a < Ne else step
        h = Hy
        if a == 0:  # the period's first step: the registers shift before it
            M, h = M @ start, Hy @ start
        Mo = M
        g = gw
        if a == event:
            event_step = M
            M, Mo, g = closed_E @ M, E @ M, closed_E @ gw
        maps.append(M)
        opens.append(Mo)
        gws.append(g)
        hys.append(h)
    return PeriodicLoop(runs=runs, run_Phi=np.array(maps), run_Phi_open=np.array(opens), run_Gw=np.array(gws),
                        run_Hy=np.array(hys), Gv=v_row, Hm=Hm, event=event, dt=tm.tf, N=N, event_step=event_step)


def _compose(first: tuple, then: tuple) -> tuple:
    """Two stretches of the covariance recursion, one after the other.

    A stretch maps ``P`` at its start to ``Phi P Phi^T + S`` at its end and adds
    ``<W, P> + c`` to the summed output variance (``<W, P> = trace(W P)``)."""
    Pa, Sa, Wa, ca = first
    Pb, Sb, Wb, cb = then
    return Pb @ Pa, Pb @ Sa @ Pb.T + Sb, Wa + Pa.T @ Wb @ Pa, ca + cb + float(np.sum(Wb * Sa))


def _power(unit: tuple, n: int) -> tuple:
    """``n`` equal stretches in a row, by repeated squaring (log2 n compositions)."""
    nz = unit[0].shape[0]
    out = (np.eye(nz), np.zeros((nz, nz)), np.zeros((nz, nz)), 0.0)
    while n:
        if n & 1:
            out = _compose(out, unit)
        n >>= 1
        if n:
            unit = _compose(unit, unit)
    return out


def white_noise_rms(loop: PeriodicLoop) -> float:
    """The closed loop's RMS output (px) under unit white noise at the plant's disturbance
    input, ``sqrt(mean_i E y_i^2)`` over a period in the periodic steady state.

    The covariance obeys ``P(k+1) = Phi_i P(k) Phi_i^T + Gw_i Gw_i^T`` and each step adds
    ``Hy_i P(k) Hy_i^T`` to the summed output variance. A stretch of steps is the tuple
    ``(Phi, S, W, c)``: ``P -> Phi P Phi^T + S`` and the sum ``trace(W P) + c``; stretches
    compose (:func:`_compose`), so a run of equal steps is a power by repeated squaring and a
    period a few dozen small products whatever ``N``. The periodic ``P(0)`` solves the
    discrete Lyapunov equation of the period's ``(Phi, S)``.

    Returns:
        The RMS in px (inf for a loop that is not stable over a period).
    """
    total = None
    for (a, b), Phi, g, h in zip(loop.runs, loop.run_Phi, loop.run_Gw, loop.run_Hy):
        unit = (Phi, np.outer(g, g), np.outer(h, h), 0.0)
        run = _power(unit, b - a)
        total = run if total is None else _compose(total, run)
    Phi, S, W, c = total
    if not np.max(np.abs(np.linalg.eigvals(Phi))) < 1.0:
        return float("inf")
    with warnings.catch_warnings():  # a slow mode near the unit circle is ill-conditioned, not wrong
        warnings.simplefilter("ignore", LinAlgWarning)
        P0 = solve_discrete_lyapunov(Phi, S)
    var = (float(np.sum(W * P0)) + c) / loop.N
    # rounding on a mode near the unit circle can leave a tiny negative or no number at all:
    # no variance the loop can be trusted with
    return float(np.sqrt(var)) if np.isfinite(var) and var > 0 else float("inf")


@dataclass(frozen=True, eq=False)
class DisturbanceStates:
    """A disturbance of the env as a linear system at the fast rate driven by white noise.

    ``d(k+1) = A d(k) + B e(k)``, ``w(k) = C d(k) + white e'(k)`` (``e``, ``e'`` unit white
    noise), ``d(0)`` of second moment ``P0``: its second-order statistics, all a linear
    loop's mean-square error depends on (:func:`disturbance_states`).

    Attributes:
        A: (nd, nd); B: (nd,); C: (nd,); P0: (nd, nd); white: the white part's standard deviation.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    P0: np.ndarray
    white: float = 0.0

    @property
    def n(self) -> int:
        return self.A.shape[0]


def disturbance_states(disturbance, tf: float) -> DisturbanceStates:
    """The env's disturbance (``blur_env``'s ``White``, ``Vibration``, ``BandLimited``, ``Drift``
    or None) as :class:`DisturbanceStates` at the fast period ``tf``.

    - ``White(std)``: no state, ``white = std``;
    - ``BandLimited(std, f_c)``: ``d(k+1) = alpha d(k) + sqrt(1 - alpha^2) std e(k)``,
      ``alpha = exp(-2 pi f_c tf)``, ``P0 = std^2`` (stationary, as the env starts it);
    - a tone ``a sin(omega k + phi)`` (``Vibration``'s, ``Drift``'s swing), ``phi`` uniform:
      ``d = a (sin, cos)`` turned by ``omega = 2 pi f tf`` each step, ``P0 = a^2 / 2 I``;
    - ``Drift``'s offset: a constant state of second moment ``offset^2``.

    Raises:
        InvalidInputError: not one of those.
    """
    blocks: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

    def tone(f: float, a: float) -> None:
        c, s = np.cos(2 * np.pi * f * tf), np.sin(2 * np.pi * f * tf)
        blocks.append((np.array([[c, s], [-s, c]]), np.zeros(2), np.array([1.0, 0.0]), 0.5 * a * a * np.eye(2)))

    white = 0.0
    if disturbance is None:
        pass
    elif isinstance(disturbance, White):
        white = float(disturbance.std)
    elif isinstance(disturbance, BandLimited):
        alpha = float(np.exp(-2 * np.pi * disturbance.cutoff * tf))
        std = float(disturbance.std)
        blocks.append((np.array([[alpha]]), np.array([np.sqrt(1 - alpha * alpha) * std]), np.ones(1),
                       np.array([[std * std]])))
    elif isinstance(disturbance, Vibration):
        for f, a in zip(disturbance.frequencies, disturbance.amplitudes):
            tone(float(f), float(a))
    elif isinstance(disturbance, Drift):
        blocks.append((np.ones((1, 1)), np.zeros(1), np.ones(1), np.array([[float(disturbance.offset) ** 2]])))
        tone(float(disturbance.frequency), float(disturbance.amplitude))
    else:
        raise InvalidInputError(f"disturbance must be a blur_env White, Vibration, BandLimited, Drift or None, "
                                f"got {disturbance!r}", "disturbance")
    nd = sum(b[0].shape[0] for b in blocks)
    A, P0 = np.zeros((nd, nd)), np.zeros((nd, nd))
    B, C = np.zeros(nd), np.zeros(nd)
    at = 0
    for Ab, Bb, Cb, Pb in blocks:
        k = Ab.shape[0]
        A[at:at + k, at:at + k], P0[at:at + k, at:at + k] = Ab, Pb
        B[at:at + k], C[at:at + k] = Bb, Cb
        at += k
    return DisturbanceStates(A, B, C, P0, white)


def _with_disturbance(Phi: np.ndarray, g: np.ndarray, h: np.ndarray,
                      dist: DisturbanceStates) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One fast step of the loop ``z <- Phi z + g w``, ``y = h z`` with the disturbance's
    states ``d`` appended (``w = C d + white e``, ``d <- A d + B e'``): the step map
    ``M = [[Phi, g C], [0, A]]``, the noise's second moment ``S`` (``g white`` on ``z``'s
    rows, ``B B^T`` on ``d``'s) and the output's weight ``W = H H^T``, ``H = [h, 0]``
    (the unit of :func:`_power`)."""
    nz, nd = Phi.shape[0], dist.n
    M = np.zeros((nz + nd, nz + nd))
    M[:nz, :nz], M[:nz, nz:], M[nz:, nz:] = Phi, np.outer(g, dist.C), dist.A
    noise = np.concatenate([g * dist.white, np.zeros(nd)])
    S = np.outer(noise, noise)
    S[nz:, nz:] += np.outer(dist.B, dist.B)
    H = np.concatenate([h, np.zeros(nd)])
    return M, S, np.outer(H, H)


def _period_stretch(loop: PeriodicLoop, dist: DisturbanceStates) -> tuple:
    """The loop with the disturbance's states appended, over one period, as a stretch
    ``(Phi, S, W, c)`` of :func:`_compose` (from the period's start)."""
    total = None
    for (a, b), Phi, g, h in zip(loop.runs, loop.run_Phi, loop.run_Gw, loop.run_Hy):
        run = _power((*_with_disturbance(Phi, g, h, dist), 0.0), b - a)
        total = run if total is None else _compose(total, run)
    return total


def _window(stretch: tuple, P0: np.ndarray, frames: int, from_frame: int, N: int) -> float:
    """The mean-square output over periods ``from_frame .. frames - 1`` of the period's stretch
    from the second moment ``P0`` (:func:`episode_mean_square`)."""
    Phi, S, W, c = stretch
    P, summed = P0, np.zeros_like(P0)
    PhiT = Phi.T
    for j in range(frames):
        if j >= from_frame:
            summed += P
        if j + 1 < frames:
            P = Phi @ P @ PhiT + S
    with np.errstate(all="ignore"):  # an unstable loop's moments overflow: inf, not a warning
        J = (float(np.sum(W * summed)) + (frames - from_frame) * c) / ((frames - from_frame) * N)
    return J if np.isfinite(J) else float("inf")


class FrameEpisodeCost:
    """:func:`episode_mean_square` of the camera loop as a function of its frame controller,
    for a tuning that evaluates it thousands of times.

    Only the update at the frame's delivery depends on the controller ``(Ac, Bc, Cc, Dc)``
    (from the centroid to the held command): the rest of the period, the plant, the
    exposure's accumulator, the held command and the disturbance's states, is computed once
    as two stretches (before and after the update); a controller adds its states, the update
    ``xc <- Ac xc + Bc m``, ``c = Cc xc + Dc m`` between them and the episode's recursion.

    Args:
        env: the env.
        axis: which axis.
        disturbance: :class:`DisturbanceStates`.
        x0_cov: the start's second moment (n, n).
        frames: the window's last frame (:func:`episode_mean_square`).
        from_frame: the window's first frame.
    """

    def __init__(self, env: gym.Env, axis: int, disturbance: DisturbanceStates, x0_cov: np.ndarray, frames: int,
                 from_frame: int):
        self.frames = integer("frames", frames, 1)
        self.from_frame = integer("from_frame", from_frame, 0, frames - 1)
        base = env.unwrapped
        Ts = base.timing.frame_period
        loop = periodic_loop(env, axis=axis, frame_controller=control.ss([[0.0]], [[0.0]], [[0.0]], [[0.0]], Ts))
        n = np.asarray(x0_cov).shape[0]
        q, _ = command_delay(base.timing)
        nz, nd = loop.run_Phi.shape[1], disturbance.n
        xc = n + q + 1  # periodic_loop's blocks: x, the centroid registers, xc (one state here), c
        keep = np.array([i for i in range(nz + nd) if i != xc])
        pre = post = None
        gw = loop.run_Gw[-1] if loop.runs[-1][0] != loop.event else loop.run_Gw[0]
        for (a, b), Phi, h in zip(loop.runs, loop.run_Phi, loop.run_Hy):
            if a == loop.event:
                Phi = loop.event_step
            unit = tuple(m[np.ix_(keep, keep)] for m in _with_disturbance(Phi, gw, h, disturbance)) + (0.0,)
            run = _power(unit, b - a)
            if a <= loop.event:
                pre = run if pre is None else _compose(pre, run)
            else:
                post = run if post is None else _compose(post, run)
        self._pre, self._post = pre, post
        self._nv = len(keep)
        self._m = n + q  # the register the update reads: frame j - q's centroid
        self._c = n + q + 1  # the held command, after xc's removal
        self._P0 = np.zeros((self._nv, self._nv))
        self._P0[:n, :n] = x0_cov
        self._P0[nz - 1:, nz - 1:] = disturbance.P0
        self.N = loop.N

    def __call__(self, Ac: np.ndarray, Bc: np.ndarray, Cc: np.ndarray, Dc: np.ndarray) -> float:
        """``J`` for the controller (its state-space matrices at the frame period)."""
        Ac = np.atleast_2d(Ac)
        nv, nc = self._nv, Ac.shape[0]
        nt = nv + nc

        def embed(stretch):
            Phi, S, W, c = stretch
            P2, S2, W2 = np.eye(nt), np.zeros((nt, nt)), np.zeros((nt, nt))
            P2[:nv, :nv], S2[:nv, :nv], W2[:nv, :nv] = Phi, S, W
            return P2, S2, W2, c

        E = np.eye(nt)
        E[nv:, :] = 0.0
        E[nv:, nv:] = Ac
        E[nv:, self._m] = np.asarray(Bc, float).reshape(-1)
        E[self._c, :] = 0.0
        E[self._c, nv:] = np.asarray(Cc, float).reshape(-1)
        E[self._c, self._m] = float(np.asarray(Dc).reshape(-1)[0])
        zero = np.zeros((nt, nt))
        period = embed(self._pre)
        period = _compose(period, (E, zero, zero, 0.0))
        if self._post is not None:
            period = _compose(period, embed(self._post))
        P0 = np.zeros((nt, nt))
        P0[:nv, :nv] = self._P0
        return _window(period, P0, self.frames, self.from_frame, self.N)


def episode_mean_square(loop: PeriodicLoop, x0_cov: np.ndarray, disturbance: DisturbanceStates, frames: int,
                        from_frame: int = 0) -> float:
    """The expected mean-square output (px^2) of the loop over the fast steps of frame
    periods ``from_frame .. frames - 1`` of an episode, from ``x(0)`` of second moment
    ``x0_cov`` (the env's random start), the loop's other states at zero and the
    disturbance's (:func:`disturbance_states`) at their own ``P0``.

    With ``z`` the loop's state and ``d`` the disturbance's, ``[z; d]`` follows the periodic
    maps ``[[Phi_i, Gw_i C], [0, A]]`` with noise ``[Gw_i white; B]``; the second moment
    ``P(j)`` at the period starts obeys ``P(j+1) = Phi P(j) Phi^T + S`` over a period (a
    stretch of :func:`_compose`), and period ``j`` adds ``trace(W P(j)) + c`` to the summed
    output variance::

        J = sum_{j = from_frame}^{frames - 1} (trace(W P(j)) + c) / ((frames - from_frame) N)

    Exact in expectation for the linear loop (the centroid linear in the path: a spot on
    the sensor, the actuator unclipped). The steps before the first frame period's start
    (``start_step``) are left out.

    Returns:
        ``J`` (inf where it is not finite).
    """
    frames = integer("frames", frames, 1)
    from_frame = integer("from_frame", from_frame, 0, frames - 1)
    stretch = _period_stretch(loop, disturbance)
    nz = loop.run_Phi.shape[1]
    n = x0_cov.shape[0]
    P = np.zeros_like(stretch[0])
    P[:n, :n] = x0_cov
    P[nz:, nz:] = disturbance.P0
    return _window(stretch, P, frames, from_frame, loop.N)
